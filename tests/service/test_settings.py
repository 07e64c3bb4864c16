"""Every setting is described, and the README's configuration table is generated from them."""

from __future__ import annotations

from pathlib import Path

import pytest

from caldec.service.settings import Settings, settings_table

README = Path(__file__).resolve().parents[2] / "README.md"
START, END = "<!-- settings:start -->", "<!-- settings:end -->"
REGENERATE = (
    "the README's settings table is stale: replace the lines between "
    f"{START} and {END} in README.md with the output of\n"
    '    .venv/bin/python -c "from caldec.service.settings import settings_table; '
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
    monkeypatch.setenv("CALDEC_WEBHOOK_SECRET", "s3cret-value")
    assert Settings().webhook_secret is not None  # set, yet the table shows nothing of it
    table = settings_table()
    (row,) = [line for line in table.splitlines() if line.startswith("| `CALDEC_WEBHOOK_SECRET` |")]
    assert row.split(" | ")[1] == "(secret)"
    assert "s3cret-value" not in table
