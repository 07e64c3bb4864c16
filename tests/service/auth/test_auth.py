"""API keys (hashed, scoped, restricted to policies) and signed webhooks."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, select
from typer.testing import CliRunner

from caldec.cli.serve import app as cli
from caldec.service.app import create_app
from caldec.service.auth.keys import create_key, revoke_key
from caldec.service.auth.tables import ApiKeyRow
from caldec.service.core.db import make_engine, make_session_factory
from caldec.service.core.signatures import HEADER, sign, verify
from tests.service.bandits.test_api import ARMS, D, assert_error, row_counts
from tests.service.conftest import make_settings

SECRET = "whsec-test-0123456789abcdef0123456789"  # >= 32 bytes (settings.py)


@pytest.fixture
def locked(migrated_url: str) -> Iterator[tuple[TestClient, dict[str, str], str]]:
    factory = make_session_factory(make_engine(migrated_url))
    keys = {
        "admin": create_key(factory, "ops", ["admin"], None)[0],
        "decide": create_key(factory, "web", ["decide"], None)[0],
        "feedback": create_key(factory, "events", ["feedback"], None)[0],
        "only_a": create_key(factory, "team-a", ["decide", "feedback"], ["a"])[0],
        "metrics_a": create_key(factory, "team-a-dash", ["metrics"], ["a"])[0],
    }
    settings = make_settings(
        migrated_url, auth="keys", webhook_secret=SECRET, key_cache_seconds=0.0
    )
    with TestClient(create_app(settings)) as client:
        yield client, keys, migrated_url


def _auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def _signed_post(client: TestClient, path: str, body: dict, key: str, **kw) -> object:
    raw = json.dumps(body).encode()
    headers = {**_auth(key), HEADER: sign(SECRET, raw, **kw), "content-type": "application/json"}
    return client.post(path, content=raw, headers=headers)


def _policy(name: str) -> dict:
    return {"name": name, "algorithm": "linucb", "arms": ARMS, "n_features": D}


def test_keys_and_scopes(locked) -> None:
    client, keys, url = locked
    assert client.post("/policies", json=_policy("a")).status_code == 401
    bad = client.post("/policies", json=_policy("a"), headers=_auth("cdk_00000000_nope"))
    assert bad.status_code == 401 and bad.json()["type"] == "unauthorized"
    wrong = client.post("/policies", json=_policy("a"), headers=_auth(keys["decide"]))
    assert wrong.status_code == 403 and wrong.json()["type"] == "forbidden"
    for name in ("a", "b"):
        assert client.post("/policies", json=_policy(name), headers=_auth(keys["admin"])).is_success
    ctx = {"context": [0.1] * D}
    ok = client.post("/choose-arm", json={"policy": "b", **ctx}, headers=_auth(keys["decide"]))
    assert ok.status_code == 200
    # a key restricted to policy a
    assert client.post("/choose-arm", json={"policy": "b", **ctx},
                       headers=_auth(keys["only_a"])).status_code == 403  # fmt: skip
    mine = client.post("/choose-arm", json={"policy": "a", **ctx}, headers=_auth(keys["only_a"]))
    assert mine.status_code == 200
    listed = client.get("/policies", headers=_auth(keys["only_a"])).json()
    assert [p["name"] for p in listed] == ["a"]
    assert client.get("/policies/b", headers=_auth(keys["only_a"])).status_code == 403
    other, unused = (client.get(f"/policies/{n}/refits", headers=_auth(keys["only_a"]))
                     for n in ("b", "nobody"))  # fmt: skip
    assert other.status_code == unused.status_code == 403
    assert other.json() == unused.json() | {"detail": other.json()["detail"]}
    assert other.json()["detail"].replace("'b'", "'nobody'") == unused.json()["detail"]
    assert client.get("/policies/a/refits", headers=_auth(keys["only_a"])).json() == []
    # feedback needs the feedback scope and a signature; restricted keys only for their policy
    reward = {"event_id": ok.json()["event_id"], "reward": 1.0}
    assert _signed_post(client, "/webhooks/reward", reward, keys["decide"]).status_code == 403
    assert _signed_post(client, "/webhooks/reward", reward, keys["only_a"]).status_code == 404
    assert _signed_post(client, "/webhooks/reward", reward, keys["feedback"]).status_code == 200
    # probes stay open; metrics and the docs need a metrics (or admin) key
    assert client.get("/healthz").status_code == 200 and client.get("/livez").status_code == 200
    for path in ("/metrics", "/docs", "/redoc", "/openapi.json", "/docs/assets/swagger-ui.css"):
        assert_error(client.get(path), 401, "unauthorized")
        assert_error(client.get(path, headers=_auth(keys["decide"])), 403, "forbidden")
        assert client.get(path, headers=_auth(keys["admin"])).status_code == 200
    assert client.get("/metrics", headers=_auth(keys["metrics_a"])).status_code == 200
    assert row_counts(url)["rewards"] == 1


def test_webhook_signatures_and_replay_window(locked) -> None:
    client, keys, url = locked
    client.post("/policies", json=_policy("a"), headers=_auth(keys["admin"]))
    out = client.post("/choose-arm", json={"policy": "a", "context": [0.1] * D},
                      headers=_auth(keys["decide"])).json()  # fmt: skip
    body = {"event_id": out["event_id"], "reward": 0.5}
    unsigned = client.post("/webhooks/reward", json=body, headers=_auth(keys["feedback"]))
    assert unsigned.status_code == 401 and "signature" in unsigned.json()["detail"].lower()
    stale = _signed_post(client, "/webhooks/reward", body, keys["feedback"],
                         timestamp=int(time.time()) - 3600)  # fmt: skip
    assert stale.status_code == 401 and "tolerance" in stale.json()["detail"]
    raw = json.dumps(body).encode()
    tampered = client.post(
        "/webhooks/reward",
        content=json.dumps({**body, "reward": 99.0}).encode(),
        headers={**_auth(keys["feedback"]), HEADER: sign(SECRET, raw)},
    )
    assert tampered.status_code == 401 and "does not match" in tampered.json()["detail"]
    assert row_counts(url)["rewards"] == 0  # nothing written by a refused request
    assert _signed_post(client, "/webhooks/reward", body, keys["feedback"]).status_code == 200


def test_revoked_keys_stop_working_and_only_hashes_are_stored(locked) -> None:
    client, keys, url = locked
    factory = make_session_factory(make_engine(url))
    assert client.get("/policies", headers=_auth(keys["decide"])).status_code == 200
    key_id = keys["decide"].split("_")[1]
    revoke_key(factory, key_id)
    assert client.get("/policies", headers=_auth(keys["decide"])).status_code == 401
    engine = create_engine(url)
    with engine.connect() as conn:
        stored = [r.secret_sha256 for r in conn.execute(select(ApiKeyRow))]
    engine.dispose()
    assert all(len(h) == 64 for h in stored)
    assert not any(k.split("_", 2)[2] in h for k in keys.values() for h in stored)


def test_open_mode_needs_no_key(client: TestClient) -> None:
    assert client.post("/policies", json=_policy("a")).status_code == 201


def test_signature_helper() -> None:
    header = sign("k", b"{}", 1000)
    assert verify("k", b"{}", header, 300, now=1100) is None
    assert "tolerance" in (verify("k", b"{}", header, 300, now=2000) or "")
    assert verify("other", b"{}", header, 300, now=1100) is not None
    assert verify("k", b"{}", "t=abc,v1=00", 300) is not None


def test_keys_cli(migrated_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CALDEC_DATABASE_URL", migrated_url)
    runner = CliRunner()
    unknown = runner.invoke(cli, ["keys", "create", "--name", "ci", "--scope", "decide",
                                  "--policy", "a"])  # fmt: skip
    assert unknown.exit_code == 2 and "unknown policy: a" in unknown.output  # not created yet
    with TestClient(create_app(make_settings(migrated_url))) as app_client:
        assert app_client.post("/policies", json=_policy("a")).status_code == 201
    made = runner.invoke(cli, ["keys", "create", "--name", "ci", "--scope", "decide",
                               "--policy", "a"])  # fmt: skip
    assert made.exit_code == 0, made.output
    info = json.loads(made.output)
    assert info["key"].startswith("cdk_") and info["policies"] == ["a"]
    listed = json.loads(runner.invoke(cli, ["keys", "list"]).output)
    assert [k["key_id"] for k in listed] == [info["key_id"]] and "key" not in listed[0]
    revoked = runner.invoke(cli, ["keys", "revoke", info["key_id"]])
    assert revoked.exit_code == 0 and json.loads(revoked.output)["revoked_at"]
    assert runner.invoke(cli, ["keys", "revoke", "nope"]).exit_code == 2
    assert runner.invoke(cli, ["keys", "create", "--name", "x", "--scope", "root"]).exit_code == 2


def test_authentication_comes_before_the_body_and_hides_other_policies(locked) -> None:
    client, keys, _ = locked
    for name in ("a", "b"):
        client.post("/policies", json=_policy(name), headers=_auth(keys["admin"]))
    # without a key nothing about the body is told: malformed JSON, bad fields, unknown paths
    for body in (b"{not json", b'{"policy": 1}', b"\x00" * 10):
        assert_error(client.post("/choose-arm", content=body), 401, "unauthorized")
    assert_error(client.get("/policies/does-not-exist"), 401, "unauthorized")
    assert_error(client.post("/policies", content=b"[", headers=_auth("cdk_1_x")), 401)
    # with a valid key, the same malformed JSON is a 422
    assert_error(
        client.post("/choose-arm", content=b"{not json", headers=_auth(keys["decide"])), 422
    )
    # a restricted key cannot tell another policy's event from one that does not exist
    other = client.post("/choose-arm", json={"policy": "b", "context": [0.1] * D},
                        headers=_auth(keys["decide"])).json()["event_id"]  # fmt: skip
    seen = {}
    for event in (other, "no-such-event"):
        reply = _signed_post(client, "/webhooks/reward", {"event_id": event, "reward": 1.0},
                             keys["only_a"])  # fmt: skip
        seen[event] = (reply.status_code, reply.json()["type"])
    assert seen[other] == seen["no-such-event"] == (404, "not_found")
    # /metrics for a key restricted to policy a names no other policy
    text = client.get("/metrics", headers=_auth(keys["metrics_a"])).text
    assert 'policy="a"' in text and 'policy="b"' not in text
    # nor the inventory's series (no inventory grant), nor the timings of every tenant's
    # requests together
    assert "caldec_orders" not in text and "caldec_sales" not in text
    assert "caldec_request_duration_seconds" not in text
    full = client.get("/metrics", headers=_auth(keys["admin"])).text
    assert 'policy="b"' in full and "caldec_request_duration_seconds" in full
    assert "caldec_orders" in full
