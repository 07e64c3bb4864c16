"""Named features encoded into context vectors (models/bandits/features.py)."""

from __future__ import annotations

import numpy as np
import pytest

from caldec.models.bandits.features import FeatureSchema, bucket
from caldec.models.errors import ModelInputError

SPECS = [
    {"name": "price", "type": "numeric"},
    {"name": "color", "type": "categorical", "vocabulary": ["red", "green", "blue"]},
    {"name": "user", "type": "hashed", "buckets": 8},
]


def test_a_context_is_encoded_column_by_column_in_schema_order() -> None:
    schema = FeatureSchema.of(SPECS)
    assert schema.width == 1 + 3 + 8
    assert schema.columns()[:5] == ["price", "color=red", "color=green", "color=blue", "user#0"]
    x = schema.encode({"price": 2.5, "color": "green", "user": "u-17"})
    expected = np.zeros(12)
    expected[0], expected[2] = 2.5, 1.0
    expected[4 + bucket("user", "u-17", 8)] = 1.0
    assert np.array_equal(x, expected)


def test_absent_or_unknown_categories_leave_their_columns_zero() -> None:
    schema = FeatureSchema.of(SPECS)
    x = schema.encode({"price": 1.0, "color": "purple"})
    assert x[1:].sum() == 0.0 and x[0] == 1.0


def test_the_hash_bucket_is_stable_and_spreads_values() -> None:
    assert bucket("user", "alice", 1000) == bucket("user", "alice", 1000)
    hits = {bucket("user", f"u{i}", 16) for i in range(400)}
    assert len(hits) == 16
    # the feature's name salts the hash: the same value of two features spreads independently
    same = sum(bucket("user", f"v{i}", 1000) == bucket("item", f"v{i}", 1000) for i in range(200))
    assert same < 5
    # pinned: the same value lands in the same bucket in every release (logs stay readable)
    assert (
        bucket("user", "alice", 1000)
        == int.from_bytes(
            __import__("hashlib").blake2b(b"user=alice", digest_size=8).digest(), "little"
        )
        % 1000
    )


@pytest.mark.parametrize(
    "context",
    [
        {"color": "red"},  # numeric feature missing
        {"price": "2"},
        {"price": True},
        {"price": float("nan")},
        {"price": 1.0, "colour": "red"},  # a typo
        {"price": 1.0, "color": ["red"]},
    ],
)
def test_a_bad_context_is_refused_with_the_reason(context: dict[str, object]) -> None:
    with pytest.raises(ModelInputError):
        FeatureSchema.of(SPECS).encode(context)


@pytest.mark.parametrize(
    "specs",
    [
        [],
        [{"name": "a", "type": "numeric"}, {"name": "a", "type": "numeric"}],
        [{"name": "a", "type": "categorical", "vocabulary": []}],
        [{"name": "a", "type": "hashed", "buckets": 0}],
        [{"name": "a", "type": "text"}],
    ],
)
def test_a_bad_schema_is_refused(specs: list[dict[str, object]]) -> None:
    with pytest.raises(ModelInputError):
        FeatureSchema.of(specs)
