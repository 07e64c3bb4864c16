"""How a served bandit policy learns and recalibrates: its serving rules as a typed config
(``ServingRules``) and the small driver that follows them (``ServedPolicy``).

The server's runtime (``service/bandits/runtime.py``) and the in-process benchmark runner
(``experiments/bandits/caldec_runner.py``) both drive a ``ServedPolicy``, so a sequential HTTP
replay of a stream and the in-process run of it make the same decisions:

* a decision breaks ties with a generator seeded by the event id and the policy's seed
  (``models.events.tie_break_seed``), the same in every process and on every replay;
* every reward trains the regression; for a CalLinUCB policy every observed reward is also a
  calibration point (prequential: the forecast logged with its decision; holdout: a candidate
  for each refit's fresh ``D_cal``, see ``models/bandits/refit.py``);
* a refit is due after ``refit_every_n`` new calibration points (or, in the server's background
  mode, ``refit_every_seconds`` with any); it fits a candidate on the newest
  ``calibration_window`` points and swaps it in when ``models.calibration.acceptance`` accepts it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from caldec.models.bandits.callinucb import CalLinUCB
from caldec.models.bandits.exploration import Choice, Exploration, choose, eligible_mask
from caldec.models.bandits.linucb import ArmScores, LinUCB
from caldec.models.bandits.refit import (
    CalibrationLog,
    RefitConfig,
    RefitOutcome,
    holdout_log,
    refit_recalibrator,
)
from caldec.models.events import tie_break_seed
from caldec.models.types import FloatArray

Calibration = Literal["holdout", "prequential"]
RefitMode = Literal["background", "inline"]


@dataclass(frozen=True)
class ServingRules:
    """The parameters of a policy that say how it learns and recalibrates (built from the
    policy's configuration: ``models.bandits.policy.PolicyConfig.serving_rules``)."""

    calibration: Calibration = "prequential"  # or "holdout" (Algorithm 1's fresh D_cal per refit)
    calibration_fraction: float = 0.0  # holdout: the share of the window drawn as D_cal
    # [ours] the newest calibration points a refit uses: recent enough that their forecasts
    # come from a model like the serving one (older prequential forecasts are stale)
    calibration_window: int = 1_000
    calibration_eval_fraction: float = 0.25  # of those, kept out of the fit to measure it
    refit_every_n: int = 50
    refit_every_seconds: float = 300.0
    refit_mode: RefitMode = "background"  # or "inline": the N-th reward's request refits
    seed: int = 0
    exploration: Exploration = Exploration()

    @property
    def prequential(self) -> bool:
        return self.calibration == "prequential"

    @property
    def refit_config(self) -> RefitConfig:
        return RefitConfig(eval_fraction=self.calibration_eval_fraction)

    def holdout_salt(self, n_calibration: int) -> str:
        """A new random partition for every refit, the same on every replay of the log."""
        return f"{self.seed}:{n_calibration}"

    def tie_breaker(self, event_id: str) -> Callable[[], np.random.Generator]:
        """The generator that breaks ties of one event's scores (made only when needed)."""
        return lambda: np.random.default_rng(tie_break_seed(event_id, self.seed))

    def explorer(self, event_id: str) -> Callable[[], np.random.Generator]:
        """The generator of one event's exploration draws (``epsilon``, ``softmax``,
        ``thompson``): this thread's PCG64 set to a state hashed from the event id and the
        seed, the same on every replay and about 8 microseconds cheaper than making a new
        generator per decision (``ucb`` keeps ``tie_breaker``, so its tie-breaks replay
        exactly as before exploration rules existed)."""
        return lambda: _event_generator(tie_break_seed(f"explore:{event_id}", self.seed))


_THREAD = threading.local()


def _event_generator(seed: int) -> np.random.Generator:
    """This thread's generator, its PCG64 state set from the 64-bit ``seed``."""
    generator = getattr(_THREAD, "generator", None)
    if generator is None:
        generator = _THREAD.generator = np.random.Generator(np.random.PCG64(0))
    generator.bit_generator.state = {
        "bit_generator": "PCG64",
        "state": {"state": (seed << 64) | (seed ^ 0x9E3779B97F4A7C15), "inc": (seed << 1) | 1},
        "has_uint32": 0,
        "uinteger": 0,
    }
    return generator


@dataclass(kw_only=True)
class ServedPolicy:
    """A policy's model and the counters its serving rules keep. Not thread-safe: the server
    holds its runtime's lock around every call that changes the model or a counter."""

    model: LinUCB
    serving: ServingRules
    log_position: int = 0  # id of the newest reward applied (the server's log order)
    n_calibration: int = 0  # calibration points seen in all
    refit_mark: int = 0  # n_calibration when the serving recalibrator was fit (or last tried)
    updates_since_version: int = 0

    @property
    def recalibrates(self) -> bool:
        return isinstance(self.model, CalLinUCB)

    @property
    def pending_calibration(self) -> int:
        return self.n_calibration - self.refit_mark

    def trains_on(self, is_calibration: bool) -> bool:
        """Every reward trains the regression. ``is_calibration`` is only ever true for events
        logged before migration 0005 by a holdout policy, which withheld them for ever: they stay
        withheld, so replaying an old log rebuilds the model it built."""
        return self.serving.prequential or not is_calibration

    def calibrates_on(self, is_calibration: bool, source: str = "webhook") -> bool:
        """Every observed reward of a CalLinUCB policy is a calibration point. [ours] A default
        reward is an assumption, not an observation: it trains (as in Personalizer) but never
        reaches a recalibrator; nor does a legacy withheld event (it never trained, so a
        holdout refit cannot take it back out)."""
        return self.recalibrates and source != "default" and self.trains_on(is_calibration)

    def decide(self, x: FloatArray, event_id: str) -> tuple[int, ArmScores]:
        """The arm to play for context ``x`` (``(d,)`` shared or ``(K, d)`` per arm)."""
        choice, scores = self.choose(x, event_id)
        return choice.arm, scores

    def choose(
        self, x: FloatArray, event_id: str, eligible: Sequence[int] | None = None
    ) -> tuple[Choice, ArmScores]:
        """The arm to play among the ``eligible`` arm indices (all by default), by the
        policy's exploration rule, with its probability (``models.bandits.exploration``)."""
        mask = eligible_mask(self.model.config.n_arms, eligible)
        rules = self.serving
        rng = (
            rules.tie_breaker(event_id)
            if rules.exploration.kind == "ucb"
            else (rules.explorer(event_id))
        )
        return choose(self.model, x, rules.exploration, rng, mask)

    def learn(
        self,
        arm: int,
        x: FloatArray | None,
        reward: float,
        *,
        is_calibration: bool = False,
        source: str = "webhook",
        position: int = 0,
    ) -> None:
        """Learn one observed reward of ``arm`` for its context row ``x`` (in log order);
        ``x`` may be ``None`` only for a reward it does not train on (``trains_on``)."""
        if self.trains_on(is_calibration):
            if x is None:
                raise ValueError("a reward the policy trains on needs its context")
            self.model.update(arm, x, reward)
        self.updates_since_version += 1
        if self.calibrates_on(is_calibration, source):
            self.n_calibration += 1
        self.log_position = max(self.log_position, position)

    def refit_count_reached(self) -> bool:
        """``refit_every_n`` new calibration points since the last refit (or attempt)."""
        return self.recalibrates and self.pending_calibration >= self.serving.refit_every_n

    def inline_refit_due(self) -> bool:
        """``refit_mode="inline"``: the request that brings the N-th new point refits."""
        return self.serving.refit_mode == "inline" and self.refit_count_reached()

    def background_refit_due(self, seconds_since_refit: float) -> bool:
        """The background worker's trigger: N new points, or ``refit_every_seconds`` with any."""
        if not self.recalibrates or self.pending_calibration <= 0:
            return False
        return self.refit_count_reached() or (
            seconds_since_refit >= self.serving.refit_every_seconds
        )

    def calibration_log(
        self,
        snapshot: CalLinUCB,
        event_ids: Sequence[str],
        arms: NDArray[np.int64],
        rewards: FloatArray,
        *,
        forecasts: tuple[FloatArray, FloatArray] | None = None,
        contexts: FloatArray | None = None,
        n_calibration: int,
    ) -> CalibrationLog:
        """A refit's calibration points from the window's logged rewards: prequential, the
        ``forecasts`` (mean, forecast std) logged with each decision; holdout, a fresh D_cal of
        the window forecast by ``snapshot``'s regression refit without it (``contexts``)."""
        if self.serving.prequential:
            if forecasts is None:
                raise ValueError("a prequential refit needs the logged forecasts")
            mean, fstd = forecasts
            return CalibrationLog(list(event_ids), arms, mean, fstd, rewards)
        if contexts is None:
            raise ValueError("a holdout refit needs the logged contexts")
        return holdout_log(
            snapshot,
            event_ids,
            arms,
            contexts,
            rewards,
            self.serving.calibration_fraction,
            salt=self.serving.holdout_salt(n_calibration),
        )

    def fit_candidate(self, snapshot: CalLinUCB, log: CalibrationLog) -> RefitOutcome:
        """A candidate recalibrator for ``snapshot`` (a copy of the serving model) and whether
        it is accepted; raises ``RefitNotPossible`` when the log cannot fit and measure one."""
        return refit_recalibrator(snapshot, str(self.serving.seed), log, self.serving.refit_config)

    def adopt(self, outcome: RefitOutcome) -> None:
        """Swap an accepted candidate's recalibrators into the serving model."""
        if isinstance(self.model, CalLinUCB):
            self.model.set_recalibrators(outcome.recalibrators, outcome.calibrators)
