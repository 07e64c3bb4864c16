"""A trained demand model on seeded Favorita-shaped files, and a shop serving it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from caldec.models.datasets.favorita import SalesPanel, load_favorita
from caldec.models.datasets.favorita_synth import SynthConfig, write
from caldec.models.inventory.demand_model import DemandModelConfig
from caldec.models.inventory.features import n_features
from caldec.models.inventory.forecaster import save, train_forecaster
from caldec.service.app import create_app
from caldec.service.core.settings import Settings
from tests.service.conftest import make_settings


@pytest.fixture(scope="module")
def artifact(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SalesPanel]:
    data = tmp_path_factory.mktemp("favorita")
    write(SynthConfig(n_items=4, n_stores=1, start="2013-06-01", end="2016-08-31", seed=5), data)
    panel = load_favorita(data, n_items=4)
    forecaster = train_forecaster(
        panel, DemandModelConfig(n_features=n_features(), epochs=2, mc_samples=20)
    )
    return save(forecaster, tmp_path_factory.mktemp("artifacts")), panel


def shop_settings(url: str, model: Path, **overrides: Any) -> Settings:
    """A server on ``url`` that orders with ``model`` and a small planner (300 candidates,
    40 demand samples: fast, not exact)."""
    small = {"inventory_candidates": 300, "inventory_samples": 40}
    return make_settings(url, inventory_model=model, **{**small, **overrides})


@pytest.fixture
def shop(migrated_url: str, artifact: tuple[Path, SalesPanel]) -> Iterator[TestClient]:
    settings = shop_settings(
        migrated_url, artifact[0], inventory_shelf_life=5, inventory_calibration_fraction=0.5
    )
    with TestClient(create_app(settings)) as client:
        yield client
