"""Logging set-up: one JSON object per line (``CALDEC_LOG_FORMAT=json``) or text (``text``;
``auto``, the default, is text on a terminal and JSON otherwise).

A JSON line holds ``ts`` (UTC, ISO 8601), ``level``, ``logger``, ``message`` and any
``extra={...}`` fields the caller passed, plus ``exc`` with the traceback when there is one.
uvicorn's own loggers (``uvicorn``, ``uvicorn.error``, ``uvicorn.access``) go through the same
handler when ``caldec serve`` starts uvicorn with ``log_config=None``.
"""

from __future__ import annotations

import json
import logging
import sys
from datetime import UTC, datetime
from typing import Any

_STANDARD = set(vars(logging.makeLogRecord({}))) | {"message", "asctime", "taskName"}


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        for key, value in vars(record).items():
            if key not in _STANDARD and not key.startswith("_"):
                out[key] = value
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def configure_logging(level: str, fmt: str = "json") -> None:
    """Route the root logger (and uvicorn's) to one stderr handler in ``fmt`` (``auto``: text
    when stderr is a terminal, a person reading it; JSON otherwise)."""
    handler = logging.StreamHandler()
    if fmt == "auto":
        fmt = "text" if sys.stderr.isatty() else "json"
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.caldec = True  # type: ignore[attr-defined]  # ours, to replace on a later call
    root = logging.getLogger()
    for existing in list(root.handlers):  # keep handlers others installed (pytest's caplog)
        if getattr(existing, "caldec", False):
            root.removeHandler(existing)
    root.addHandler(handler)
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logger = logging.getLogger(name)
        logger.handlers = []
        logger.propagate = True
