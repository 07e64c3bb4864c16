"""The count forecaster's artifact: ``demand-vN.npz`` (both LightGBM models as text, the series,
the variance factors, constant sizes, recalibrators and copula) beside ``demand-vN.json``
(``"recipe": "count-gbm"``, the configuration and the metrics). No pickles."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from caldec.models.calibration.recalibrators import IsotonicRecalibrator, recalibrator_from_state
from caldec.models.errors import ModelInputError
from caldec.models.inventory.count_choice import DISTRIBUTIONS, SCENARIOS
from caldec.models.inventory.count_features import SeriesInfo
from caldec.models.inventory.count_forecaster import (
    RECIPE,
    CountForecaster,
    CountModelConfig,
    config_from,
)
from caldec.models.inventory.forecaster import decode_series, encode_series, write_artifact
from caldec.models.persistence import decode_state


def _text(booster: Any) -> np.ndarray[Any, Any]:
    return np.frombuffer(booster.model_to_string().encode(), dtype=np.uint8)


def _booster(blob: Any) -> Any:
    import lightgbm as lgb

    return lgb.Booster(model_str=np.asarray(blob, dtype=np.uint8).tobytes().decode())


def to_bytes(model: CountForecaster) -> bytes:
    state: dict[str, Any] = {
        "recipe": np.array(model.recipe),
        "booster": _text(model.booster),
        "spread": _text(model.spread),
        "scale": model.info.scale,
        "store_code": model.info.store_code,
        "item_code": model.info.item_code,
        "price_ref": model.info.price_ref,
        "holidays": np.array(sorted(model.holidays), dtype=str),
        "variance_factor": model.variance_factor,
        "correlation": model.correlation,
        "recalibrators": {
            str(h): r.to_state() for h, r in enumerate(model.recalibrators) if r is not None
        },
    }
    if model.constant_size is not None:
        state["constant_size"] = model.constant_size
    return encode_series(state, model.items, model.stores)


def checked_correlation(value: Any, config: CountModelConfig) -> np.ndarray[Any, Any]:
    """The artifact's served correlation if it can be served as ``config`` says: a finite,
    symmetric ``(H, H)`` correlation with a Cholesky factor, the identity for independent
    days; and ``config`` names a served distribution and days ahead (a tampered or broken
    artifact is refused on load, not at the first order)."""
    if config.distribution not in DISTRIBUTIONS or config.scenarios not in SCENARIOS:
        raise ModelInputError(
            f"the artifact serves distribution {config.distribution!r} with scenarios "
            f"{config.scenarios!r}; known: {', '.join(DISTRIBUTIONS)} and {', '.join(SCENARIOS)}"
        )
    c = np.asarray(value, dtype=np.float64)
    h = config.horizon
    if c.shape != (h, h) or not np.all(np.isfinite(c)):
        raise ModelInputError(f"the artifact's correlation must be a finite ({h}, {h}) matrix")
    if not (np.allclose(c, c.T, atol=1e-9) and np.allclose(np.diag(c), 1.0, atol=1e-9)):
        raise ModelInputError("the artifact's correlation must be symmetric with a unit diagonal")
    try:
        np.linalg.cholesky(c)
    except np.linalg.LinAlgError:
        raise ModelInputError("the artifact's correlation is not positive definite") from None
    if config.scenarios == "independent" and not np.array_equal(c, np.eye(h)):
        raise ModelInputError("an artifact with independent days must serve the identity")
    return c


def from_bytes(
    blob: bytes, config: CountModelConfig, metrics: dict[str, Any] | None = None
) -> CountForecaster:
    state = decode_state(blob)
    correlation = checked_correlation(state["correlation"], config)
    recal: list[IsotonicRecalibrator | None] = [None] * config.horizon
    for key, value in dict(state.get("recalibrators", {})).items():
        r = recalibrator_from_state(value)
        if isinstance(r, IsotonicRecalibrator):
            recal[int(key)] = r
    items, stores = decode_series(state)
    info = SeriesInfo(
        np.asarray(state["scale"], dtype=np.float64),
        np.asarray(state["store_code"], dtype=np.int64),
        np.asarray(state["item_code"], dtype=np.int64),
        np.asarray(state["price_ref"], dtype=np.float64),
    )
    return CountForecaster(
        config, _booster(state["booster"]), _booster(state["spread"]), info,
        items, stores,
        frozenset(str(d) for d in np.asarray(state["holidays"])),
        np.asarray(state["variance_factor"], dtype=np.float64), recal,
        correlation, metrics or {},
        constant_size=(
            np.asarray(state["constant_size"], dtype=np.float64)
            if "constant_size" in state else None
        ),
    )  # fmt: skip


def save(model: CountForecaster, folder: Path) -> Path:
    """``demand-vN.npz`` and ``demand-vN.json`` with the next free ``N``; returns the npz."""
    meta = {"recipe": RECIPE, "config": asdict(model.config), "metrics": model.metrics}
    return write_artifact(folder, to_bytes(model), meta)


def load(path: Path) -> CountForecaster:
    meta = json.loads(path.with_suffix(".json").read_text())
    return from_bytes(path.read_bytes(), config_from(meta["config"]), meta["metrics"])
