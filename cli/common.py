"""Helpers every command group shares."""

from __future__ import annotations

from pathlib import Path

from caldec.service.settings import Settings


def csv_list(value: str) -> list[str]:
    """``"a, b,,c"`` -> ``["a", "b", "c"]``."""
    return [v.strip() for v in value.split(",") if v.strip()]


def search_dirs(extra: list[Path] | None) -> list[Path]:
    """``--data-dir`` folders, then ``CALDEC_DATA_DIR``."""
    return [*(extra or []), Settings().data_dir]
