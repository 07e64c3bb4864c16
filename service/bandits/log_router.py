"""HTTP endpoints over a policy's log: the export stream (``GET /policies/{name}/log``) and
offline evaluations of candidate settings on it (``/policies/{name}/evaluations``)."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime
from itertools import chain
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse

from caldec.service.bandits import evaluation_jobs, export
from caldec.service.bandits.evaluation import EvaluationRequest
from caldec.service.bandits.router import PolicyName, _known_name
from caldec.service.core.deps import (
    AdminKey,
    ReadKey,
    RowId,
    SessionFactoryDep,
    SettingsDep,
    check_policy,
)
from caldec.service.core.errors import InvalidInput

router = APIRouter()


def _utc(moment: datetime | None) -> datetime | None:
    """The time in UTC (the log's zone; SQLite compares wall-clock times); one without a zone
    is UTC already."""
    if moment is None:
        return None
    if moment.tzinfo is None:
        return moment.replace(tzinfo=UTC)
    try:
        return moment.astimezone(UTC)
    except OverflowError as exc:  # an offset that moves the time past year 1 or 9999
        raise InvalidInput(f"time out of range: {moment.isoformat()}") from exc


@router.get(
    "/policies/{name}/log",
    tags=["policies"],
    response_class=StreamingResponse,
    responses={200: {"content": {"application/x-ndjson": {}}, "description": "One round per line"}},
)
def get_log(
    name: PolicyName,
    factory: SessionFactoryDep,
    key: ReadKey,
    format: Annotated[Literal["dsjson", "obp"], Query()] = "dsjson",  # noqa: A002
    start: Annotated[datetime | None, Query(alias="from")] = None,
    end: Annotated[datetime | None, Query(alias="to")] = None,
) -> StreamingResponse:
    """The policy's rewarded rounds, streamed one JSON line each: ``dsjson`` (Vowpal Wabbit's
    ``--dsjson``) or ``obp`` (Open Bandit Pipeline's fields); ``from <= created_at < to``.
    Memory stays flat however long the log (pages of decisions)."""
    check_policy(key, _known_name(name))
    start, end = _utc(start), _utc(end)
    if start is not None and end is not None and not start < end:
        raise InvalidInput("'from' must be before 'to'")
    shape = export.policy_shape(factory, name)
    body = export.lines(factory, shape, format, start, end)
    first = next(body, None)  # the first page here: an outage is a 503, not a cut stream
    stream: Iterator[bytes] = iter(()) if first is None else chain([first], body)
    filename = f"{name}.{format}.jsonl"
    return StreamingResponse(
        stream,
        media_type="application/x-ndjson",
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


@router.post("/policies/{name}/evaluations", status_code=202, tags=["policies"])
def create_evaluation(
    name: PolicyName,
    body: EvaluationRequest,
    request: Request,
    factory: SessionFactoryDep,
    settings: SettingsDep,
    key: AdminKey,
    start: Annotated[datetime | None, Query(alias="from")] = None,
    end: Annotated[datetime | None, Query(alias="to")] = None,
) -> dict[str, Any]:
    """Evaluate candidate settings on this policy's log, in the background (like
    Personalizer's offline evaluation): DM, IPS, SNIPS and DR per candidate, with bootstrap
    intervals, effective sample sizes and warnings. Answers 202 with the job; ``GET`` it for
    its status and result. The log's end is fixed now (``to``, default the present)."""
    check_policy(key, _known_name(name))
    start, end = _utc(start), _utc(end)
    if start is not None and end is not None and not start < end:
        raise InvalidInput("'from' must be before 'to'")
    job = evaluation_jobs.create(
        factory, name, body, start, end, limit=settings.max_evaluations_per_policy
    )
    request.app.state.evaluations.submit(job["id"])
    return job


@router.get("/policies/{name}/evaluations", tags=["policies"])
def list_evaluations(
    name: PolicyName, factory: SessionFactoryDep, key: ReadKey
) -> list[dict[str, Any]]:
    """The policy's 100 newest evaluations, newest first."""
    check_policy(key, _known_name(name))
    return evaluation_jobs.page(factory, name)


@router.get("/policies/{name}/evaluations/{job_id}", tags=["policies"])
def get_evaluation(
    name: PolicyName,
    job_id: RowId,
    factory: SessionFactoryDep,
    key: ReadKey,
) -> dict[str, Any]:
    """One evaluation: ``queued``, ``running``, ``done`` (with ``result``), ``failed``
    (with ``error``) or ``cancelled``."""
    check_policy(key, _known_name(name))
    return evaluation_jobs.get(factory, name, job_id)


@router.delete("/policies/{name}/evaluations/{job_id}", tags=["policies"])
def cancel_evaluation(
    name: PolicyName,
    job_id: RowId,
    factory: SessionFactoryDep,
    key: AdminKey,
) -> dict[str, Any]:
    """Cancel a queued or running evaluation: it becomes ``cancelled`` (a running one stops at
    its next check; a result that comes after is discarded). 404 for an unknown job or another
    policy's, 409 for a finished one."""
    check_policy(key, _known_name(name))
    return evaluation_jobs.cancel(factory, name, job_id)
