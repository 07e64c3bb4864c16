"""What a domain adds to the app when it starts (``service/app.py`` composes them).

Each domain (``service/<domain>/startup.py``) exposes ``routers(settings)`` and
``start(app, shared)``; ``start`` puts what its routes need on ``app.state`` and returns a
``DomainStart``: the worker's jobs, what to start once the worker runs, and what to stop before
and after the worker stops.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from caldec.service.core.coordination import Coordination
from caldec.service.core.settings import Settings
from caldec.service.core.worker import Job


@dataclass(frozen=True)
class Shared:
    """What every domain starts from: the settings, the requests' engine and sessions, and the
    coordination of the server's processes."""

    settings: Settings
    engine: Engine
    factory: sessionmaker[Session]
    coordination: Coordination


@dataclass
class DomainStart:
    jobs: list[Job] = field(default_factory=list)
    after_start: list[Callable[[], None]] = field(default_factory=list)
    before_stop: list[Callable[[], None]] = field(default_factory=list)
    after_stop: list[Callable[[], None]] = field(default_factory=list)
