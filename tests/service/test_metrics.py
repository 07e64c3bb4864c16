"""GET /metrics (Prometheus) and the JSON logs."""

from __future__ import annotations

import io
import json
import logging
import sys

import numpy as np
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import create_engine, text

from caldec.service.core.logs import JsonFormatter, configure_logging
from tests.service.bandits.test_api import create
from tests.service.bandits.test_refit_api import _miscalibrated_stream


def _samples(client: TestClient) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    response = client.get("/metrics")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain")
    out = {}
    for family in text_string_to_metric_families(response.text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def _value(samples: dict, name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


def _arm_total(samples: dict, name: str, policy: str) -> float:
    return sum(
        v for (n, labels), v in samples.items() if n == name and ("policy", policy) in labels
    )


def test_metrics_count_decisions_rewards_refits_and_time_requests(
    client: TestClient, migrated_url: str
) -> None:
    before = _samples(client)
    create(client, "m", calibration_fraction=0.3, estimate_noise=False, refit_every_n=10**6)
    _miscalibrated_stream(client, "m", 300)
    dup = client.post("/webhooks/reward", json={"events": [{"event_id": "m-0", "reward": 0.0}]})
    assert dup.status_code in (200, 409)
    assert client.post("/policies/m/refit").status_code == 200
    client.post("/choose-arm", json={"policy": "nope", "context": [0, 0, 0, 0]})  # 404
    after = _samples(client)

    def delta(name: str, **labels: str) -> float:
        return _value(after, name, **labels) - _value(before, name, **labels)

    def arm_delta(name: str) -> float:  # the registry is the process's: earlier tests count
        return _arm_total(after, name, "m") - _arm_total(before, name, "m")

    assert arm_delta("caldec_decisions_total") == 300
    arms = {
        dict(labels)["arm"]
        for (n, labels) in after
        if n == "caldec_decisions_total" and ("policy", "m") in labels
    }
    assert arms <= {"a", "b", "c"} and len(arms) > 1  # per chosen arm
    # the value side: what was learned, per arm, adds up to the logged rewards
    engine = create_engine(migrated_url)
    with engine.connect() as conn:
        logged = conn.execute(text("SELECT count(*), sum(reward) FROM rewards")).one()
    engine.dispose()
    assert arm_delta("caldec_learned_rewards_total") == logged[0] == 300
    assert arm_delta("caldec_learned_reward_sum") == pytest.approx(logged[1])
    assert delta("caldec_rewards_total", policy="m", status="recorded") == 300
    assert delta("caldec_refit_runs_total", policy="m", result="accepted") == 1
    assert delta("caldec_refit_duration_seconds_count", policy="m") == 1
    route = {"method": "POST", "route": "/choose-arm", "status": "200"}
    assert delta("caldec_request_duration_seconds_count", **route) == 300
    missing = {"method": "POST", "route": "/choose-arm", "status": "404"}
    assert delta("caldec_request_duration_seconds_count", **missing) == 1
    # routes are templates, so policy names do not multiply the series
    refit = {"method": "POST", "route": "/policies/{name}/refit", "status": "200"}
    assert delta("caldec_request_duration_seconds_count", **refit) == 1
    # calibration error of the newest refit version, read from the database: one series per
    # policy and kind however many refits there are (no version label)
    raw = _value(after, "caldec_calibration_error", policy="m", kind="raw")
    served = _value(after, "caldec_calibration_error", policy="m", kind="after")
    assert raw > 0 and 0 < served < raw
    assert _value(after, "caldec_calibration_version", policy="m") == 2
    assert _value(after, "caldec_model_version", policy="m") == 2
    rng = np.random.default_rng(7)
    for i in range(80):  # more of the same miscalibration, then a second refit
        x = rng.normal(size=4).tolist()
        event = client.post("/choose-arm", json={"policy": "m", "context": x, "event_id": f"n{i}"})
        reward = {"event_id": f"n{i}", "reward": float(0.5 * rng.normal())}
        assert client.post("/webhooks/reward", json=reward).status_code == 200, event.text
    second = client.post("/policies/m/refit").json()
    again = _samples(client)
    series = [k for k in again if k[0] == "caldec_calibration_error" and ("policy", "m") in k[1]]
    assert len(series) == len({dict(k[1])["kind"] for k in series}) == 4
    newest = second["model_version"] if second["accepted"] else 2
    assert _value(again, "caldec_calibration_version", policy="m") == newest


def test_json_log_lines_carry_level_logger_message_and_extras() -> None:
    record = logging.LogRecord("caldec.refit", logging.WARNING, __file__, 1, "refit %s", ("m",),
                               None)  # fmt: skip
    record.policy = "m"
    line = json.loads(JsonFormatter().format(record))
    assert line["level"] == "warning" and line["logger"] == "caldec.refit"
    assert line["message"] == "refit m" and line["policy"] == "m" and line["ts"].endswith("+00:00")


class _Stream(io.StringIO):
    def __init__(self, tty: bool) -> None:
        super().__init__()
        self.tty = tty

    def isatty(self) -> bool:
        return self.tty


@pytest.mark.parametrize("tty", [True, False])
def test_auto_logs_are_text_on_a_terminal_and_json_otherwise(
    tty: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    stream = _Stream(tty)
    monkeypatch.setattr(sys, "stderr", stream)
    try:
        configure_logging("info", "auto")
        logging.getLogger("caldec").info("caldec is serving: %s", "here")
    finally:
        monkeypatch.undo()
        configure_logging("info", "json")  # a handler on the real stderr again
    line = stream.getvalue().strip().splitlines()[-1]
    if tty:
        assert line.endswith("INFO caldec: caldec is serving: here") and not line.startswith("{")
    else:
        assert json.loads(line)["message"] == "caldec is serving: here"
