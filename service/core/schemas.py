"""Schema pieces every domain shares: strict JSON numbers, names, event ids, the strict base."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

# Numbers are JSON numbers: strict, so "2", true and "1.5" are refused rather than coerced.
FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]
StrictInt = Annotated[int, Field(strict=True)]
StrictBool = Annotated[bool, Field(strict=True)]
# no NUL, control characters, spaces or slashes, and not dots alone ("." and ".." are path
# segments a browser or proxy rewrites: such a policy could not be addressed in a URL)
NAME_PATTERN = r"^[A-Za-z0-9_.:-]*[A-Za-z0-9_:-][A-Za-z0-9_.:-]*$"
Name = Annotated[str, Field(min_length=1, max_length=100, pattern=NAME_PATTERN)]
EventId = Annotated[str, Field(min_length=1, max_length=128, pattern=NAME_PATTERN)]


def as_utc(moment: datetime) -> datetime:
    """A stored time with its zone: SQLite hands back UTC times without one."""
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)


def iso_utc(moment: datetime | None) -> str | None:
    """A stored time as RFC 3339 text with its zone (``None`` stays ``None``)."""
    return None if moment is None else as_utc(moment).isoformat()


# an answer's time: always with its zone (RFC 3339, what the schema's date-time promises)
UtcDatetime = Annotated[datetime, AfterValidator(as_utc)]


class Strict(BaseModel):
    """A request body: unknown fields are refused (422), never ignored."""

    model_config = ConfigDict(extra="forbid")
