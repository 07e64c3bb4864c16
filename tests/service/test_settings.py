"""Every setting is described, and the README's configuration table is generated from them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from caldec.service.core.settings import Settings, SettingsError, settings_table

README = Path(__file__).resolve().parents[2] / "README.md"
START, END = "<!-- settings:start -->", "<!-- settings:end -->"
REGENERATE = (
    "the README's settings table is stale: replace the lines between "
    f"{START} and {END} in README.md with the output of\n"
    '    .venv/bin/python -c "from caldec.service.core.settings import settings_table; '
    'print(settings_table())"'
)


def readme_block() -> str:
    text = README.read_text(encoding="utf-8")
    assert text.count(START) == 1 and text.count(END) == 1, f"README.md needs one {START}/{END}"
    return text.split(START + "\n", 1)[1].split("\n" + END, 1)[0]


def test_readme_settings_table_is_generated_from_the_settings() -> None:
    assert readme_block() == settings_table(), REGENERATE


@pytest.mark.parametrize("name", list(Settings.model_fields))
def test_every_setting_has_a_description(name: str) -> None:
    description = Settings.model_fields[name].description
    assert description and description.strip(), (
        f"Settings.{name} needs Field(description=...); then regenerate the README: {REGENERATE}"
    )


def test_every_setting_has_a_row() -> None:
    rows = [line for line in settings_table().splitlines() if line.startswith("| `CALDEC_")]
    assert [row.split("`")[1] for row in rows] == [
        f"CALDEC_{name.upper()}" for name in Settings.model_fields
    ]


def test_a_secret_shows_no_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CALDEC_WEBHOOK_SECRET", LONG_SECRET)
    assert Settings().webhook_secret is not None  # set, yet the table shows nothing of it
    table = settings_table()
    (row,) = [line for line in table.splitlines() if line.startswith("| `CALDEC_WEBHOOK_SECRET` |")]
    assert row.split(" | ")[1] == "(secret)"
    assert LONG_SECRET not in table


# Issue 26, item 6: settings that would open the door are refused at start-up, in one line
LONG_SECRET = "s3cret-value-" + "x" * 19  # 32 bytes
REFUSED = [
    ("CALDEC_WEBHOOK_SECRET", ""),  # signing on with an empty key: anyone could sign
    ("CALDEC_WEBHOOK_SECRET", "x"),
    ("CALDEC_WEBHOOK_SECRET", "x" * 31),
    ("CALDEC_WEBHOOK_SECRET", "\u00e9" * 15),  # 30 bytes (15 characters of 2 bytes)
    ("CALDEC_KEY_CACHE_SECONDS", "1e12"),  # a revoked key would never stop working
    ("CALDEC_KEY_CACHE_SECONDS", "3600.5"),
    ("CALDEC_KEY_CACHE_SECONDS", "-1"),
    ("CALDEC_KEY_CACHE_SECONDS", "inf"),
    ("CALDEC_KEY_CACHE_SECONDS", "nan"),
    ("CALDEC_WEBHOOK_TOLERANCE_SECONDS", "1e300"),  # a signature that never goes stale
    ("CALDEC_WEBHOOK_TOLERANCE_SECONDS", "86401"),
    ("CALDEC_WEBHOOK_TOLERANCE_SECONDS", "0.5"),
    ("CALDEC_WEBHOOK_TOLERANCE_SECONDS", "0"),
    ("CALDEC_WEBHOOK_TOLERANCE_SECONDS", "nan"),
]
ACCEPTED = [
    ("CALDEC_WEBHOOK_SECRET", LONG_SECRET),
    ("CALDEC_WEBHOOK_SECRET", "\u00e9" * 16),  # 32 bytes
    ("CALDEC_KEY_CACHE_SECONDS", "0"),  # no cache: every request asks the database
    ("CALDEC_KEY_CACHE_SECONDS", "3600"),
    ("CALDEC_WEBHOOK_TOLERANCE_SECONDS", "1"),
    ("CALDEC_WEBHOOK_TOLERANCE_SECONDS", "86400"),
]


@pytest.mark.parametrize(("name", "value"), REFUSED)
def test_unsafe_settings_are_refused_in_one_line(
    monkeypatch: pytest.MonkeyPatch, name: str, value: str
) -> None:
    monkeypatch.setenv(name, value)
    with pytest.raises(SettingsError) as refused:
        Settings()
    message = str(refused.value)
    assert "\n" not in message and message.startswith(f"invalid settings: {name}: "), message
    if name == "CALDEC_WEBHOOK_SECRET":
        assert "32 bytes" in message and "unset" in message
        assert len(value) < 8 or value not in message  # a secret is never echoed


@pytest.mark.parametrize(("name", "value"), ACCEPTED)
def test_safe_settings_are_accepted(monkeypatch: pytest.MonkeyPatch, name: str, value: str) -> None:
    monkeypatch.setenv(name, value)
    Settings()


def test_an_unset_secret_turns_signing_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CALDEC_WEBHOOK_SECRET", raising=False)
    assert Settings().webhook_secret is None


def test_caldec_serve_refuses_an_empty_secret_in_one_line(tmp_path: Path) -> None:
    env = {
        **os.environ,
        "CALDEC_WEBHOOK_SECRET": "",
        "CALDEC_DATABASE_URL": f"sqlite:///{tmp_path / 'x.db'}",
    }
    done = subprocess.run(
        [sys.executable, "-m", "caldec.cli.main", "serve"],
        env=env, capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 1, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "caldec: error: invalid settings: CALDEC_WEBHOOK_SECRET: "
    ), done.stderr
    assert not (tmp_path / "x.db").exists()  # refused before anything was made


def test_the_optimizer_setting_takes_auto_and_every_planner_optimizer() -> None:
    from typing import get_args

    from caldec.models.inventory.planner import OPTIMIZERS

    allowed = get_args(Settings.model_fields["inventory_optimizer"].annotation)
    assert allowed == ("auto", *OPTIMIZERS)
