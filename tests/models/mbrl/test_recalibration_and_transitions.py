"""Per-dimension recalibration, the transitions file and its splits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from caldec.models.calibration.metrics import calibration_error, gaussian_pit
from caldec.models.errors import ModelInputError, NotFittedError
from caldec.models.mbrl.recalibration import DimensionwiseRecalibrator
from caldec.models.mbrl.transitions import (
    concatenate,
    load_transitions,
    make_transitions,
    random_split,
    save_transitions,
)


@pytest.mark.parametrize("kind", ["isotonic", "sigmoid"])
def test_recalibrated_samples_are_calibrated_for_the_truth(kind: str) -> None:
    # forecasts N(0, 1) per dimension; truth N(0.5, 2^2) in dim 0 and N(0, 0.5^2) in dim 1
    rng = np.random.default_rng(0)
    truth = np.column_stack([rng.normal(0.5, 2.0, 3000), rng.normal(0.0, 0.5, 3000)])
    pit = gaussian_pit(np.zeros_like(truth), np.ones_like(truth), truth)
    r = DimensionwiseRecalibrator(kind).fit(pit)
    z = r.sample(torch.Size([40000, 2]), torch.Generator().manual_seed(1)).numpy()
    fresh = np.column_stack([rng.normal(0.5, 2.0, 3000), rng.normal(0.0, 0.5, 3000)])
    for d in range(2):
        # PITs of fresh truth under the empirical CDF of the recalibrated samples
        p = np.searchsorted(np.sort(z[:, d]), fresh[:, d]) / z.shape[0]
        raw = calibration_error(gaussian_pit(np.zeros(3000), np.ones(3000), fresh[:, d]))
        limit = 0.02 if kind == "isotonic" else 0.5 * raw  # sigmoid-on-p cannot be exact
        assert calibration_error(p) < limit < raw


def test_state_round_trip_and_errors() -> None:
    pit = np.random.default_rng(0).uniform(size=(50, 3)) ** 2
    r = DimensionwiseRecalibrator().fit(pit)
    back = DimensionwiseRecalibrator.from_state(r.to_state())
    assert np.array_equal(back.z_table_, r.z_table_)
    assert np.allclose(back.transform(pit), r.transform(pit))
    with pytest.raises(NotFittedError):
        DimensionwiseRecalibrator().transform(pit)
    with pytest.raises(ModelInputError):
        DimensionwiseRecalibrator().fit(pit[:1])
    with pytest.raises(ModelInputError):
        r.transform(pit[:, :2])


def _toy(n: int = 30):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, 3))
    nxt = np.vstack([obs[1:], rng.normal(size=(1, 3))])
    nxt[9] = rng.normal(size=3)  # an episode boundary after step 9
    done = np.zeros(n, bool)
    done[19] = True  # and a terminal one after step 19
    return make_transitions(obs, rng.uniform(size=(n, 2)), nxt, rng.normal(size=n), done)


def test_episodes_are_inferred_from_continuity_and_done() -> None:
    t = _toy()
    assert [len(e) for e in t.episodes()] == [10, 10, 10]


def test_file_round_trip_and_bad_files(tmp_path: Path) -> None:
    t = _toy()
    path = tmp_path / "t.npz"
    save_transitions(t, path)
    back = load_transitions(path)
    for name in ("obs", "act", "next_obs", "rew", "done", "episode"):
        assert np.array_equal(getattr(back, name), getattr(t, name))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ModelInputError, match="cannot read"):
        load_transitions(tmp_path / "bad.npz")
    np.savez(tmp_path / "short.npz", obs=t.obs)
    with pytest.raises(ModelInputError, match="lacks"):
        load_transitions(tmp_path / "short.npz")
    with pytest.raises(ModelInputError, match="non-finite"):
        make_transitions(t.obs * np.nan, t.act, t.next_obs, t.rew, t.done)
    with pytest.raises(ModelInputError):
        make_transitions(t.obs, t.act[:5], t.next_obs, t.rew, t.done)


def test_concatenate_and_random_split() -> None:
    t = _toy()
    both = concatenate([t, t])
    assert len(both) == 60
    train, held = random_split(len(both), 0.2, np.random.default_rng(1))
    assert len(held) == 12 and len(np.intersect1d(train, held)) == 0
    again = random_split(len(both), 0.2, np.random.default_rng(1))
    assert np.array_equal(again[1], held)
    with pytest.raises(ModelInputError):
        random_split(10, 1.0, np.random.default_rng(0))
