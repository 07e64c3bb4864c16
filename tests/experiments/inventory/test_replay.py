"""The inventory replay through a real uvicorn process, end to end on a tiny problem."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli.main import app as cli
from models.datasets.favorita import load_favorita
from models.datasets.favorita_synth import SynthConfig, write
from models.inventory.demand_model import DemandModelConfig
from models.inventory.features import n_features
from models.inventory.forecaster import save, train_forecaster
from tests.service.test_durability import _free_port, server

pytestmark = pytest.mark.slow


def test_replay_walks_the_test_period_and_writes_table_2(
    migrated_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = tmp_path / "favorita"
    write(SynthConfig(n_items=2, n_stores=1, start="2013-06-01", end="2016-08-31", seed=4), data)
    artifact = save(
        train_forecaster(
            load_favorita(data, n_items=2),
            DemandModelConfig(n_features=n_features(), epochs=2, mc_samples=10),
        ),
        tmp_path / "art",
    )
    monkeypatch.setenv("CALDEC_INVENTORY_MODEL", str(artifact))
    monkeypatch.setenv("CALDEC_INVENTORY_CANDIDATES", "200")
    monkeypatch.setenv("CALDEC_INVENTORY_SAMPLES", "20")
    port = _free_port()
    out = tmp_path / "out"
    with server(migrated_url, port, tmp_path / "server.log", scheduler=0.0):
        result = CliRunner().invoke(
            cli,
            [
                "replay",
                "inventory",
                "--data",
                str(data),
                "--url",
                f"http://127.0.0.1:{port}",
                "--items",
                "2",
                "--seeds",
                "1",
                "--planner",
                "calibrated,heuristic",
                "--out",
                str(out),
            ],
            env=dict(os.environ),
        )
    assert result.exit_code == 0, result.output
    rows = json.loads((out / "results.json").read_text())
    assert {r["planner"] for r in rows} == {"calibrated", "heuristic"}
    for row in rows:
        m = row["metrics"]
        assert row["days"] == 92 and m["shipped"] > 0
        assert m["reward"] == -(m["wasted"] + m["stockouts"])
    table = (out / "results.md").read_text()
    assert "| Reward |" in table and "Calibrated" in table
    assert (out / "orders.png").stat().st_size > 10_000
