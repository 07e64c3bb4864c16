"""What a ``/choose-arm`` request may choose from and the context it scores, checked against
the served policy: the eligible arms (``arms`` or ``excluded_arms``, minus retired ones) and
the context (a vector, per-arm vectors, or named features encoded by the policy's schema,
within its ``feature_bound``). Every failure is a 422 naming what is wrong."""

from __future__ import annotations

from typing import Any

import numpy as np

from caldec.models.errors import ModelInputError
from caldec.service.bandits.runtime import PolicyRuntime
from caldec.service.bandits.schemas import ChooseArmRequest
from caldec.service.core.errors import InvalidInput


def eligible_arms(runtime: PolicyRuntime, request: ChooseArmRequest) -> list[int] | None:
    """The indices of the arms this request may choose from (``None``: every arm), after
    checking the names: ``arms`` (a subset) or ``excluded_arms``, minus retired arms."""
    index = runtime.arm_index
    named = request.arms if request.arms is not None else request.excluded_arms
    if named is not None:
        unknown = sorted(set(named) - set(index))
        if unknown:
            raise InvalidInput(f"unknown arm(s): {', '.join(unknown)}")
        if len(set(named)) != len(named):
            raise InvalidInput("an arm is named twice")
    retired = runtime.retired
    if request.arms is not None:
        chosen = [index[a] for a in runtime.arms if a in set(request.arms) and a not in retired]
    elif request.excluded_arms or retired:
        excluded = set(request.excluded_arms or ()) | retired
        chosen = [index[a] for a in runtime.arms if a not in excluded]
    else:
        return None
    if not chosen:
        raise InvalidInput("no eligible arm is left to choose from (all excluded or retired)")
    return None if len(chosen) == len(runtime.arms) else chosen


def scored_context(
    runtime: PolicyRuntime, request: ChooseArmRequest, eligible: list[int] | None
) -> tuple[Any, np.ndarray[Any, Any]]:
    """The context as stored (JSON) and as scored (array), after checking its shape; with
    per-arm contexts only the eligible arms' are needed (the others score as zeros, unused)."""
    d = runtime.n_features
    if request.context is not None:
        vector = _vector(runtime, request.context, "context")
        if len(vector) != d:
            raise InvalidInput(f"context has {len(vector)} values, policy expects {d}")
        return vector, _bounded(runtime, np.asarray(vector, dtype=float))
    contexts = {
        arm: _vector(runtime, c, f"contexts[{arm}]") for arm, c in (request.contexts or {}).items()
    }
    unknown = sorted(set(contexts) - set(runtime.arms))
    if unknown:
        raise InvalidInput(f"unknown arm(s) in contexts: {', '.join(unknown)}")
    needed = runtime.arms if eligible is None else [runtime.arms[i] for i in eligible]
    missing = [arm for arm in needed if arm not in contexts]
    if missing:
        raise InvalidInput(f"contexts is missing arm(s): {', '.join(missing)}")
    bad = [arm for arm in contexts if len(contexts[arm]) != d]
    if bad:
        raise InvalidInput(f"contexts for {', '.join(bad)} must have {d} values")
    stored = {arm: list(contexts[arm]) for arm in runtime.arms if arm in contexts}
    zeros = [0.0] * d
    matrix = np.array([stored.get(arm, zeros) for arm in runtime.arms], dtype=np.float64)
    return stored, _bounded(runtime, matrix)


def _vector(runtime: PolicyRuntime, context: Any, where: str) -> list[float]:
    """A context as the vector the model scores (and the log stores): as given, or a JSON
    object encoded by the policy's feature schema."""
    if not isinstance(context, dict):
        return list(context)
    schema = runtime.features
    if schema is None:
        raise InvalidInput(
            f"{where} is an object, but this policy declares no features (give a list of "
            f"{runtime.n_features} numbers, or create the policy with 'features')"
        )
    try:
        return [float(v) for v in schema.encode(context)]
    except ModelInputError as exc:
        raise InvalidInput(f"{where}: {exc}") from exc


def _bounded(runtime: PolicyRuntime, x: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    """``x`` when every value is within the policy's ``feature_bound``, else 422."""
    bound = runtime.rules.feature_bound
    if x.size and (float(x.max()) > bound or float(x.min()) < -bound):
        raise InvalidInput(
            f"context values must lie in [-{bound:g}, {bound:g}] (the policy's feature_bound)"
        )
    return x
