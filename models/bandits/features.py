"""Named features: a policy's declared context schema, and the vector a JSON context becomes.

A schema is a list of features, encoded in order into columns of the context vector:

* ``numeric``: one column, the value itself (required in every context);
* ``categorical`` with a ``vocabulary``: one column per listed value, 1 for the context's value
  (a value outside the vocabulary, or none, leaves them all 0);
* ``hashed`` into ``buckets``: one column per bucket, 1 in the bucket of the value's stable
  hash (BLAKE2b of ``name=value``, the same in every process and release; a missing value
  leaves them all 0). For open-ended values (user ids, free-text tags) where no vocabulary is
  known: distinct values may share a bucket.

A context names only declared features (a typo is an error, not a silently ignored feature).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray

KINDS = ("numeric", "categorical", "hashed")


@dataclass(frozen=True)
class Feature:
    name: str
    kind: str
    vocabulary: tuple[str, ...] = ()
    buckets: int = 0

    @property
    def width(self) -> int:
        return {"numeric": 1, "categorical": len(self.vocabulary), "hashed": self.buckets}[
            self.kind
        ]

    def columns(self) -> list[str]:
        if self.kind == "numeric":
            return [self.name]
        if self.kind == "categorical":
            return [f"{self.name}={v}" for v in self.vocabulary]
        return [f"{self.name}#{b}" for b in range(self.buckets)]


def bucket(name: str, value: str, buckets: int) -> int:
    digest = hashlib.blake2b(f"{name}={value}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") % buckets


class FeatureSchema:
    """The encoder of one policy's declared features (``of`` builds it from stored params)."""

    def __init__(self, features: Sequence[Feature]) -> None:
        if not features:
            raise ModelInputError("a feature schema needs at least one feature")
        names = [f.name for f in features]
        if len(set(names)) != len(names):
            raise ModelInputError("feature names must be unique")
        for f in features:
            if f.kind not in KINDS:
                raise ModelInputError(f"feature {f.name!r}: type must be one of {KINDS}")
            if f.kind == "categorical" and (
                not f.vocabulary or len(set(f.vocabulary)) != len(f.vocabulary)
            ):
                raise ModelInputError(
                    f"feature {f.name!r}: a non-empty vocabulary of unique values"
                )
            if f.kind == "hashed" and not 1 <= f.buckets <= 100_000:
                raise ModelInputError(f"feature {f.name!r}: buckets must be in [1, 100000]")
        self.features = tuple(features)
        self.width = sum(f.width for f in features)
        self._offsets: dict[str, int] = {}
        offset = 0
        for f in features:
            self._offsets[f.name] = offset
            offset += f.width
        self._vocab = {f.name: {v: i for i, v in enumerate(f.vocabulary)} for f in features}
        self._by_name = {f.name: f for f in features}

    @classmethod
    def of(cls, specs: Sequence[Mapping[str, Any]]) -> FeatureSchema:
        return cls(
            [
                Feature(
                    name=str(s["name"]),
                    kind=str(s["type"]),
                    vocabulary=tuple(str(v) for v in s.get("vocabulary") or ()),
                    buckets=int(s.get("buckets") or 0),
                )
                for s in specs
            ]
        )

    def columns(self) -> list[str]:
        return [c for f in self.features for c in f.columns()]

    def encode(self, context: Mapping[str, Any]) -> FloatArray:
        """The ``(width,)`` vector of a JSON context; ``ModelInputError`` says what is wrong."""
        unknown = sorted(set(context) - set(self._by_name))
        if unknown:
            raise ModelInputError(f"unknown feature(s): {', '.join(unknown[:10])}")
        x = np.zeros(self.width)
        for f in self.features:
            value = context.get(f.name)
            start = self._offsets[f.name]
            if f.kind == "numeric":
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise ModelInputError(f"feature {f.name!r} is numeric and required")
                if not math.isfinite(float(value)):
                    raise ModelInputError(f"feature {f.name!r} must be finite")
                x[start] = float(value)
                continue
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, str | int):
                raise ModelInputError(f"feature {f.name!r} takes a string (or integer) value")
            text = str(value)
            if f.kind == "categorical":
                index = self._vocab[f.name].get(text)
                if index is not None:
                    x[start + index] = 1.0
            else:
                x[start + bucket(f.name, text, f.buckets)] = 1.0
        return x
