"""Shape and finiteness checks shared by the public functions of ``models``."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from caldec.models.errors import ModelInputError


def as_finite_array(value: ArrayLike, name: str, ndim: int | None = None) -> NDArray[np.float64]:
    """Return ``value`` as a float64 array, raising ``ModelInputError`` on NaN/inf or bad rank.

    >>> as_finite_array([1, 2], "x").tolist()
    [1.0, 2.0]
    """
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ModelInputError(f"{name} must be numeric: {exc}") from exc
    if ndim is not None and array.ndim != ndim:
        raise ModelInputError(f"{name} must have {ndim} dimension(s), got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ModelInputError(f"{name} must contain only finite values")
    return array


def check_probabilities(p: NDArray[np.float64], name: str) -> NDArray[np.float64]:
    """Raise ``ModelInputError`` unless every entry of ``p`` lies in [0, 1]."""
    if np.any(p < 0.0) or np.any(p > 1.0):
        raise ModelInputError(f"{name} must lie in [0, 1]")
    return p
