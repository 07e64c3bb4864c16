"""Explicit, pickle-free persistence of model state as versioned ``.npz`` bytes.

A state is a dict whose values are numpy arrays, Python scalars, strings or nested dicts of the
same. Nested keys are flattened with ``/``; strings and scalars become 0-d arrays. Loading uses
``allow_pickle=False``, so a stored blob can never execute code.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from caldec.models.errors import ModelInputError

FORMAT_VERSION = 1
_VERSION_KEY = "__format_version__"


def _flatten(state: dict[str, Any], prefix: str, out: dict[str, np.ndarray[Any, Any]]) -> None:
    for key, value in state.items():
        if "/" in key:
            raise ModelInputError(f"state keys may not contain '/': {key!r}")
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            if not value:
                out[f"{name}/"] = np.array("")  # an empty dict survives the round trip
            _flatten(value, f"{name}/", out)
        else:
            array = np.asarray(value)
            if array.dtype == object:
                raise ModelInputError(f"state value {name!r} is not a plain array or scalar")
            out[name] = array


def encode_state(state: dict[str, Any]) -> bytes:
    """Serialise ``state`` to ``.npz`` bytes.

    >>> decode_state(encode_state({"a": np.arange(3), "m": {"k": "isotonic"}}))["m"]["k"]
    'isotonic'
    """
    flat: dict[str, np.ndarray[Any, Any]] = {_VERSION_KEY: np.array(FORMAT_VERSION)}
    _flatten(state, "", flat)
    buffer = io.BytesIO()
    np.savez(buffer, **flat)  # type: ignore[arg-type]
    return buffer.getvalue()


def _scalar_or_array(array: np.ndarray[Any, Any]) -> Any:
    return array.item() if array.ndim == 0 else array


def decode_state(blob: bytes) -> dict[str, Any]:
    """Inverse of ``encode_state``."""
    with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
        flat = {key: npz[key] for key in npz.files}
    version = int(flat.pop(_VERSION_KEY, np.array(-1)))
    if version != FORMAT_VERSION:
        raise ModelInputError(f"unsupported state format version {version}")
    state: dict[str, Any] = {}
    for name, array in sorted(flat.items()):
        parts = name.split("/")
        node = state
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        if parts[-1]:
            node[parts[-1]] = _scalar_or_array(array)
    return state
