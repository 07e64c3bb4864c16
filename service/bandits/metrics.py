"""The bandit domain's Prometheus counters (decisions and learned rewards per policy and arm,
reward statuses, refits) and its scrape-time gauges: the held-out calibration error of each
policy's newest refit and its newest version number, read from the model-versions table
(``versions``) so they are the same whichever process did the refit."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from prometheus_client import Counter, Gauge, Histogram
from prometheus_client.core import GaugeMetricFamily

from caldec.service.bandits import versions
from caldec.service.core.metrics import REGISTRY, DatabaseCollector, register_database_collector

DECISIONS = Counter(
    "caldec_decisions", "Decisions served and logged, by policy and chosen arm.",
    ["policy", "arm"], registry=REGISTRY,
)  # fmt: skip
# the value side (arms are bounded by the policy's configuration, at most 1000 each)
LEARNED = Counter(
    "caldec_learned_rewards",
    "Rewards the policies learn (webhook rewards, window sums and defaults), by chosen arm.",
    ["policy", "arm"],
    registry=REGISTRY,
)
LEARNED_SUM = Gauge(
    "caldec_learned_reward_sum",
    "The sum of those rewards (a gauge: rewards may be negative; summed over workers).",
    ["policy", "arm"],
    multiprocess_mode="sum",
    registry=REGISTRY,
)
REWARDS = Counter(
    "caldec_rewards", "Reward events received.", ["policy", "status"], registry=REGISTRY
)
QUARANTINED = Counter(
    "caldec_quarantined_rewards",
    "Logged rewards the model could not learn (flagged and skipped, see GET /policies/{name}).",
    ["policy"],
    registry=REGISTRY,
)
REFITS = Counter(
    "caldec_refit_runs", "Recalibrator refit runs by result.", ["policy", "result"],
    registry=REGISTRY,
)  # fmt: skip
REFIT_SECONDS = Histogram(
    "caldec_refit_duration_seconds",
    "Recalibrator refit duration.",
    ["policy"],
    buckets=(0.01, 0.05, 0.1, 0.5, 1.0, 5.0, 30.0, 120.0),
    registry=REGISTRY,
)


def count_learned(policy: str, arm: str, reward: float) -> None:
    LEARNED.labels(policy, arm).inc()
    LEARNED_SUM.labels(policy, arm).inc(reward)


class CalibrationCollector(DatabaseCollector):
    """The held-out calibration error of each policy's newest refit version (eq. 2), and the
    number of that version: one series per policy and kind, however many refits there were."""

    def collect(self) -> Iterator[GaugeMetricFamily]:
        gauge = GaugeMetricFamily(
            "caldec_calibration_error",
            "Held-out calibration error of a policy's model version (eq. 2 of the PIT values; "
            "the Brier reliability for 0/1 rewards), by recalibrator (raw: before "
            "recalibration).",
            labels=["policy", "kind"],
        )
        refit_version = GaugeMetricFamily(
            "caldec_calibration_version",
            "The model version whose refit caldec_calibration_error reports.",
            labels=["policy"],
        )
        latest = GaugeMetricFamily(
            "caldec_model_version", "The newest stored model version of each policy.",
            labels=["policy"],
        )  # fmt: skip
        if self.factory is not None:
            with self.factory() as session:
                refits = versions.refit_metrics(session)
                newest = versions.newest_version_by_name(session)
            newest_refit: dict[str, tuple[int, dict[str, Any]]] = {}
            for policy, version, metrics in refits:  # in version order
                newest_refit[policy] = (version, metrics)
            for policy, (version, metrics) in newest_refit.items():
                for kind, value in _calibration_values(metrics).items():
                    gauge.add_metric([policy, kind], value)
                refit_version.add_metric([policy], float(version))
            for policy, version in newest:
                latest.add_metric([policy], float(version))
        yield gauge
        yield refit_version
        yield latest


def _calibration_values(metrics: dict[str, Any]) -> dict[str, float]:
    """The ``calibration_error_*`` numbers a refit stored: raw, serving (before), candidate."""
    kinds = ("raw", "serving", "candidate", "after")
    out: dict[str, float] = {}
    for kind in kinds:
        value = metrics.get(f"calibration_error_{kind}")
        if isinstance(value, int | float):
            out[kind] = float(value)
    return out


register_database_collector(CalibrationCollector())
