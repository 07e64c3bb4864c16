"""The policies the bandit benchmark runs, by name.

caldec's own policies are described by the same parameters as ``POST /policies`` (so the HTTP
replay creates exactly the policy the in-process run used); peers by their library settings.
[ours] LinUCB and CalLinUCB each run on the alpha grid 0.1, 0.3, 1 and 3, CalLinUCB(alpha)
paired with LinUCB(alpha); ``callinucb-a1`` (the shipped defaults: prequential calibration of
the Gaussian predictive forecast, one isotonic recalibrator, the ``quantile`` score) is also
compared with LinUCB at the grid's best alpha in hindsight. The other ``callinucb-*`` rows are
ablations at alpha 1: another score form, per-arm recalibrators, Algorithm 1's holdout, and the
Bernoulli forecast for 0/1 rewards (``reward_type="auto"``: binary on the 0/1 sets, continuous
elsewhere). ``linucb-noise-a1`` is LinUCB with CalLinUCB's own noise model and no recalibration,
which separates what the noise estimate does from what the recalibrator does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

ALPHAS = (0.1, 0.3, 1.0, 3.0)
CALLINUCB_ALPHA = 1.0
REFERENCE_LINUCB = "linucb-a1"
REFERENCE_CALLINUCB = "callinucb-a1"
BEST_LINUCB = "linucb-best"
BEST_CALLINUCB = "callinucb-best"
INLINE = {"refit_mode": "inline"}  # refits at fixed rewards, so a sequential replay matches


@dataclass(frozen=True)
class PolicySpec:
    name: str
    family: str  # caldec | mabwiser-linucb | mabwiser-lints | vw | random | oracle
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def is_caldec(self) -> bool:
        return self.family == "caldec"


def _alpha_name(family: str, alpha: float) -> str:
    return f"{family}-a{alpha:g}"


def _callinucb(**params: Any) -> dict[str, Any]:
    return {"algorithm": "callinucb", "alpha": CALLINUCB_ALPHA, **INLINE, **params}


ABLATIONS: dict[str, dict[str, Any]] = {
    "callinucb-scaled": _callinucb(score="scaled"),
    "callinucb-mean": _callinucb(score="mean"),
    "callinucb-arm": _callinucb(per_arm=True),
    "callinucb-holdout": _callinucb(calibration="holdout"),
    "callinucb-auto-platt": _callinucb(reward_type="auto", binary_recalibrator="platt"),
    "callinucb-auto-iso": _callinucb(reward_type="auto", binary_recalibrator="isotonic"),
}

POLICIES: dict[str, PolicySpec] = {
    **{
        _alpha_name("linucb", a): PolicySpec(
            _alpha_name("linucb", a), "caldec", {"algorithm": "linucb", "alpha": a}
        )
        for a in ALPHAS
    },
    "linucb-noise-a1": PolicySpec(
        "linucb-noise-a1", "caldec", {"algorithm": "linucb", "alpha": 1.0, "estimate_noise": True}
    ),
    **{
        _alpha_name("callinucb", a): PolicySpec(
            _alpha_name("callinucb", a), "caldec", _callinucb(alpha=a)
        )
        for a in ALPHAS
    },
    **{name: PolicySpec(name, "caldec", params) for name, params in ABLATIONS.items()},
    "mabwiser-linucb": PolicySpec("mabwiser-linucb", "mabwiser-linucb", {"alpha": 1.0}),
    "mabwiser-lints": PolicySpec("mabwiser-lints", "mabwiser-lints", {"alpha": 1.0}),
    "vw-squarecb": PolicySpec("vw-squarecb", "vw", {"args": "--squarecb"}),
    "vw-epsilon": PolicySpec("vw-epsilon", "vw", {"args": "--epsilon 0.05"}),
    "random": PolicySpec("random", "random"),
    "oracle": PolicySpec("oracle", "oracle"),
}

DEFAULT_POLICIES = tuple(POLICIES)


def resolve(names: list[str]) -> list[PolicySpec]:
    unknown = [n for n in names if n not in POLICIES and n not in (BEST_LINUCB, BEST_CALLINUCB)]
    if unknown:
        raise ValueError(f"unknown policies {unknown}; choose from {sorted(POLICIES)}")
    return [POLICIES[n] for n in names if n in POLICIES]


def caldec_policy_body(
    spec: PolicySpec, name: str, arms: list[str], n_features: int, seed: int
) -> dict[str, Any]:
    """The ``POST /policies`` body of a caldec policy spec."""
    return {"name": name, "arms": arms, "n_features": n_features, "seed": seed, **spec.params}
