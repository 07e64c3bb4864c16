"""[ours] caldec's policies in your own Python, the MABWiser way: ``Bandit(arms, n_features,
algorithm, **params)`` with ``fit``, ``partial_fit``, ``predict`` and ``predict_expectations``.

It drives the server's own ``ServedPolicy`` (``models.bandits.serving``), built from the same
configuration (``PolicyConfig``: every parameter of ``POST /policies``, with its defaults and
checks), so it learns, calibrates and refits as a served policy does: every reward trains the
regression; for CalLinUCB each reward is also a calibration point, judged by the forecast the
policy made for that arm before learning it (prequential), and the recalibrator is refit on
the newest ``calibration_window`` points at every ``refit_every_n``-th one (the server's
``refit_mode="inline"``; in process no time passes for ``refit_every_seconds``) and served only
if the held-out check accepts it. No web, no database: nothing is logged but what it keeps.

A batch is checked whole before anything is learned (unknown arms, a context of the wrong
width or beyond ``feature_bound``, a reward outside ``reward_range`` or not finite): a refused
batch changes nothing. Decisions are seeded: the same seed and the same calls give the same
arms.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.policy import PolicyConfig
from caldec.models.bandits.serving import ServedPolicy
from caldec.models.bandits.window import CalibrationWindow, refit_when_due
from caldec.models.errors import ModelInputError
from caldec.models.types import FloatArray


class Bandit:
    """A LinUCB or CalLinUCB policy over named ``arms`` with ``n_features`` shared context
    features; ``params`` are ``POST /policies``' (``alpha``, ``exploration``, ``seed``, ...;
    ``model="hybrid", arm_features={arm: [numbers]}`` for arms described by features)."""

    def __init__(
        self, arms: Sequence[str], n_features: int, algorithm: str = "callinucb", **params: Any
    ) -> None:
        self.arms = [str(a) for a in arms]
        if not self.arms or len(set(self.arms)) != len(self.arms):
            raise ModelInputError("arms must be a non-empty list of distinct names")
        described = params.get("arm_features")
        if isinstance(described, Mapping):  # {arm: [numbers]}, as POST /policies takes it
            if set(described) != set(self.arms):
                raise ModelInputError("arm_features must describe every arm and no other")
            params = {**params, "arm_features": [described[a] for a in self.arms]}
        self.config = PolicyConfig(algorithm=algorithm, **params)  # type: ignore[arg-type]
        self.config.check_shape(len(self.arms), n_features)
        self.config.check_draws(len(self.arms))
        self.n_features = int(n_features)
        self._start()

    def _start(self) -> None:
        model = self.config.new_model(len(self.arms), self.n_features)
        self.policy = ServedPolicy(model=model, serving=self.config.serving_rules())
        keep = self.policy.serving.calibration_window
        self.window = CalibrationWindow(keep) if isinstance(model, CalLinUCB) else None
        self.refits = 0  # accepted refits so far
        self.rounds = 0  # rewards learned: the event ids of the calibration split
        self.predictions = 0  # contexts decided: the event ids that seed the decisions

    def fit(self, decisions: Sequence[str], rewards: ArrayLike, contexts: ArrayLike) -> Bandit:
        """Forget everything learned, then learn the logged rounds (``partial_fit``)."""
        rows = self._checked(decisions, rewards, contexts)  # refused before anything is lost
        self._start()
        return self._learn(*rows)

    def partial_fit(
        self, decisions: Sequence[str], rewards: ArrayLike, contexts: ArrayLike
    ) -> Bandit:
        """Learn logged rounds in order: the arm played in each, its reward and its context
        ``(n, n_features)``; whichever policy chose the arms (see ``models.bandits.offline``)."""
        return self._learn(*self._checked(decisions, rewards, contexts))

    def predict(self, contexts: ArrayLike) -> list[str]:
        """The arm this policy plays for each context row, by its exploration rule."""
        return [self.arms[arm] for arm, _ in self._decide(contexts)]

    def predict_proba(self, contexts: ArrayLike) -> list[dict[str, float]]:
        """Each row's probability of every arm under the exploration rule (what a log's
        propensities record)."""
        return [
            dict(zip(self.arms, map(float, probabilities), strict=True))
            for _, probabilities in self._decide(contexts)
        ]

    def predict_expectations(self, contexts: ArrayLike) -> list[dict[str, float]]:
        """Each row's expected reward of every arm (CalLinUCB: through its recalibrator)."""
        out = []
        for x in self._contexts(contexts):
            scores = self.policy.model.score(x)
            means = scores.expected if scores.expected is not None else scores.mean
            out.append(dict(zip(self.arms, map(float, means), strict=True)))
        return out

    # ------------------------------------------------------------------ internals
    def _decide(self, contexts: ArrayLike) -> list[tuple[int, FloatArray]]:
        out = []
        for x in self._contexts(contexts):
            choice, _ = self.policy.choose(x, f"predict:{self.predictions}")
            self.predictions += 1
            out.append((choice.arm, choice.probabilities))
        return out

    def _contexts(self, contexts: ArrayLike) -> FloatArray:
        x = np.array(contexts, dtype=np.float64)  # a copy: the window keeps rows of it
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ModelInputError(f"contexts must be rows of {self.n_features} features")
        bound = self.config.feature_bound
        if not np.all(np.isfinite(x)) or np.any(np.abs(x) > bound):
            raise ModelInputError(f"every context value must be finite and within {bound:g}")
        return x

    def _checked(
        self, decisions: Sequence[str], rewards: ArrayLike, contexts: ArrayLike
    ) -> tuple[list[int], FloatArray, FloatArray]:
        if isinstance(decisions, str):
            raise ModelInputError("decisions must be a list of arm names, not one string")
        unknown = sorted({str(d) for d in decisions} - set(self.arms))
        if unknown:
            raise ModelInputError(f"unknown arm(s): {', '.join(map(repr, unknown[:5]))}")
        arms = [self.arms.index(str(d)) for d in decisions]
        y = np.asarray(rewards, dtype=np.float64).reshape(-1)
        x = self._contexts(contexts)
        if not len(arms) == y.size == x.shape[0]:
            raise ModelInputError("decisions, rewards and contexts must have one row each")
        rules = self.config.reward_rules()
        for value in y:
            error = rules.reward_error(float(value))
            if error is not None:
                raise ModelInputError(error)
        return arms, y, x

    def _learn(self, arms: list[int], rewards: FloatArray, contexts: FloatArray) -> Bandit:
        policy, window = self.policy, self.window
        for arm, reward, x in zip(arms, rewards, contexts, strict=True):
            event = f"round:{self.rounds}"
            self.rounds += 1
            scores = policy.model.score(x)  # the forecast made before the reward is learned
            policy.learn(arm, x, float(reward))
            if window is None:
                continue
            fstd = 1.0 if scores.forecast_std is None else float(scores.forecast_std[arm])
            window.add(event, arm, x, float(reward), float(scores.mean[arm]), fstd)
            if refit_when_due(policy, window) is not None:
                self.refits += 1
        return self
