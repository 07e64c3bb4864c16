"""The policies the bandit benchmark runs, by name.

caldec's own policies are described by the same parameters as ``POST /policies`` (so the HTTP
replay creates exactly the policy the in-process run used); peers by their library settings.
[ours] The LinUCB alpha grid is 0.1, 0.3, 1 and 3; CalLinUCB runs at alpha = 1 (q = Phi(1) =
0.84), LinUCB's usual setting, and is compared with LinUCB at the same alpha and at the grid's
best alpha in hindsight.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

ALPHAS = (0.1, 0.3, 1.0, 3.0)
CALLINUCB_ALPHA = 1.0
REFERENCE_LINUCB = "linucb-a1"
BEST_LINUCB = "linucb-best"


@dataclass(frozen=True)
class PolicySpec:
    name: str
    family: str  # caldec | mabwiser-linucb | mabwiser-lints | vw | random | oracle
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def is_caldec(self) -> bool:
        return self.family == "caldec"


def _alpha_name(alpha: float) -> str:
    return f"linucb-a{alpha:g}"


POLICIES: dict[str, PolicySpec] = {
    **{
        _alpha_name(a): PolicySpec(_alpha_name(a), "caldec", {"algorithm": "linucb", "alpha": a})
        for a in ALPHAS
    },
    **{
        f"callinucb-{short}{suffix}": PolicySpec(
            f"callinucb-{short}{suffix}",
            "caldec",
            {
                "algorithm": "callinucb",
                "alpha": CALLINUCB_ALPHA,
                "recalibrator": kind,
                "per_arm": per_arm,
                "refit_mode": "inline",
            },
        )
        for short, kind in (("iso", "isotonic"), ("sig", "sigmoid"))
        for suffix, per_arm in (("", False), ("-arm", True))
    },
    "callinucb-iso-preq": PolicySpec(
        "callinucb-iso-preq",
        "caldec",
        {
            "algorithm": "callinucb",
            "alpha": CALLINUCB_ALPHA,
            "calibration": "prequential",
            "refit_mode": "inline",
        },
    ),
    "mabwiser-linucb": PolicySpec("mabwiser-linucb", "mabwiser-linucb", {"alpha": 1.0}),
    "mabwiser-lints": PolicySpec("mabwiser-lints", "mabwiser-lints", {"alpha": 1.0}),
    "vw-squarecb": PolicySpec("vw-squarecb", "vw", {"args": "--squarecb"}),
    "vw-epsilon": PolicySpec("vw-epsilon", "vw", {"args": "--epsilon 0.05"}),
    "random": PolicySpec("random", "random"),
    "oracle": PolicySpec("oracle", "oracle"),
}

DEFAULT_POLICIES = tuple(POLICIES)


def resolve(names: list[str]) -> list[PolicySpec]:
    unknown = [n for n in names if n not in POLICIES and n != BEST_LINUCB]
    if unknown:
        raise ValueError(f"unknown policies {unknown}; choose from {sorted(POLICIES)}")
    return [POLICIES[n] for n in names if n in POLICIES]


def caldec_policy_body(
    spec: PolicySpec, name: str, arms: list[str], n_features: int, seed: int
) -> dict[str, Any]:
    """The ``POST /policies`` body of a caldec policy spec."""
    return {"name": name, "arms": arms, "n_features": n_features, "seed": seed, **spec.params}
