"""GET /metrics (Prometheus) and the JSON logs."""

from __future__ import annotations

import json
import logging

from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from service.logs import JsonFormatter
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


def test_metrics_count_decisions_rewards_refits_and_time_requests(client: TestClient) -> None:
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

    assert delta("caldec_decisions_total", policy="m") == 300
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
    # calibration error of the stored refit version, read from the database
    raw = _value(after, "caldec_calibration_error", policy="m", version="2", kind="raw")
    served = _value(after, "caldec_calibration_error", policy="m", version="2", kind="after")
    assert raw > 0 and 0 < served < raw
    assert _value(after, "caldec_model_version", policy="m") == 2


def test_json_log_lines_carry_level_logger_message_and_extras() -> None:
    record = logging.LogRecord("caldec.refit", logging.WARNING, __file__, 1, "refit %s", ("m",),
                               None)  # fmt: skip
    record.policy = "m"
    line = json.loads(JsonFormatter().format(record))
    assert line["level"] == "warning" and line["logger"] == "caldec.refit"
    assert line["message"] == "refit m" and line["policy"] == "m" and line["ts"].endswith("+00:00")
