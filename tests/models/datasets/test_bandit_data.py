from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from caldec.models.datasets.bandit_tables import DatasetUnavailable, encode, load_table
from caldec.models.datasets.bandit_tasks import (
    SYNTHETIC,
    classification_task,
    load_task,
    mushroom_task,
    synthetic_linear_task,
)
from caldec.models.errors import ModelInputError

SHARED = Path(__file__).resolve().parents[4] / "shared" / "data"


def _frame(n: int = 60) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    return pd.DataFrame(
        {
            "size": rng.normal(10, 3, n),
            "colour": rng.choice(["red", "green", "blue"], n),
            "constant": np.ones(n),
            "label": rng.choice(["x", "y", "z"], n),
        }
    )


def test_encoding_one_hots_categoricals_standardises_and_drops_constants() -> None:
    table = encode(_frame(), "label", "toy")
    assert table.x.shape == (60, 4)  # size + 3 colours; the constant column is dropped
    assert set(table.feature_names) == {"size", "colour_red", "colour_green", "colour_blue"}
    np.testing.assert_allclose(table.x.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(table.x.std(axis=0), 1.0)


def test_classification_task_has_one_arm_per_class_and_reward_one_for_the_truth() -> None:
    table = encode(_frame(), "label", "toy")
    task = classification_task(table, np.random.default_rng(3))
    assert task.arms == ["x", "y", "z"]
    np.testing.assert_array_equal(task.rewards.sum(axis=1), 1.0)
    truth = np.array([task.arms[i] for i in task.optimal_arms])
    order = np.random.default_rng(3).permutation(60)
    np.testing.assert_array_equal(truth, table.labels[order])
    np.testing.assert_array_equal(task.contexts[:, 0], 1.0)  # the intercept column
    np.testing.assert_array_equal(task.contexts[:, 1:], table.x[order])


def test_the_same_seed_gives_the_same_stream_and_another_seed_another() -> None:
    table = encode(_frame(), "label", "toy")
    a = classification_task(table, np.random.default_rng(1))
    b = classification_task(table, np.random.default_rng(1))
    c = classification_task(table, np.random.default_rng(2))
    np.testing.assert_array_equal(a.contexts, b.contexts)
    assert not np.array_equal(a.contexts, c.contexts)


def test_mushroom_rewards_follow_the_riquelme_scheme() -> None:
    frame = pd.DataFrame({"cap": ["x", "b"] * 500, "label": ["e", "p"] * 500})
    task = mushroom_task(encode(frame, "label", "mushroom"), np.random.default_rng(0))
    assert task.arms == ["eat", "skip"]
    edible = task.expected[:, 0] == 5.0
    assert set(task.rewards[edible, 0]) == {5.0}
    poisonous_rewards = task.rewards[~edible, 0]
    assert set(poisonous_rewards) == {5.0, -35.0}
    assert abs(np.mean(poisonous_rewards == -35.0) - 0.5) < 0.08
    np.testing.assert_array_equal(task.expected[~edible, 0], -15.0)
    np.testing.assert_array_equal(task.rewards[:, 1], 0.0)
    np.testing.assert_array_equal(task.optimal_arms, np.where(edible, 0, 1))


def test_synthetic_linear_task_knows_its_optimal_arm() -> None:
    task = synthetic_linear_task(np.random.default_rng(0), n_rounds=500, n_features=4, n_arms=3)
    assert task.name == SYNTHETIC and task.rewards.shape == (500, 3)
    np.testing.assert_array_equal(task.optimal_arms, task.expected.argmax(axis=1))
    assert 0.2 < np.std(task.rewards - task.expected) / 0.5 < 1.5


def test_any_csv_or_parquet_with_a_label_column_loads_by_path(tmp_path: Path) -> None:
    frame = _frame()
    frame.to_csv(tmp_path / "mine.csv", index=False)
    frame.to_parquet(tmp_path / "mine.parquet")
    frame.to_csv(tmp_path / "zipped.csv.gz", index=False)
    for path in ("mine.csv", "mine.parquet", "zipped.csv.gz"):
        task = load_task(str(tmp_path / path), seed=0, horizon=40)
        assert task.n_rounds == 40 and task.arms == ["x", "y", "z"]
    by_name = load_table("mine", [tmp_path])
    assert by_name.x.shape == (60, 4)


def test_bundled_sets_load_by_name() -> None:
    for name, k in (("digits", 10), ("wine", 3), ("iris", 3), ("breast_cancer", 2)):
        task = load_task(name, seed=0)
        assert len(task.arms) == k


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data is not present")
def test_shared_uci_files_load_by_name() -> None:
    for name, k in (("mushroom", 2), ("shuttle", 7), ("letter", 26), ("satimage", 6), ("adult", 2)):
        task = load_task(name, seed=0, search_dirs=[SHARED], horizon=200)
        assert len(task.arms) == k and task.n_rounds == 200
        assert np.isfinite(task.contexts).all()


def test_missing_data_and_labels_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetUnavailable, match="caldec data fetch covertype"):
        load_table("covertype", [tmp_path])
    pd.DataFrame({"a": [1.0, 2.0], "b": ["x", "y"]}).to_csv(tmp_path / "nolabel.csv", index=False)
    with pytest.raises(ModelInputError, match="label"):
        load_table(str(tmp_path / "nolabel.csv"))
    assert load_table(str(tmp_path / "nolabel.csv"), label="b").labels.tolist() == ["x", "y"]
