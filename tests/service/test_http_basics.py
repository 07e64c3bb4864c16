"""What a person or a probe meets at the edges of the API: a wrong route or method, bad JSON,
HEAD on the dashboard's pages and the icon a browser asks for."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from caldec.service.app import create_app
from caldec.service.migrate import upgrade
from tests.service.conftest import make_settings

# nothing here depends on the database kind: SQLite only


@pytest.fixture
def client(sqlite_url: str) -> Iterator[TestClient]:
    upgrade(sqlite_url)
    with TestClient(create_app(make_settings(sqlite_url))) as test_client:
        yield test_client


def test_an_unknown_route_is_named_with_its_method_and_escaped_path(client: TestClient) -> None:
    r = client.get("/no-such%00route%01")
    assert r.status_code == 404
    assert r.json() == {
        "type": "not_found",
        "detail": "no route GET '/no-such\\x00route\\x01': the routes are listed at /docs",
    }


@pytest.mark.parametrize(
    ("method", "path", "allowed"),
    [
        ("DELETE", "/choose-arm", "POST"),
        # two routes serve /policies/{name}/evaluations (GET lists, POST starts): both named
        ("DELETE", "/policies/anything/evaluations", "GET, POST"),
    ],
)
def test_a_wrong_method_names_every_method_served_at_that_path(
    client: TestClient, method: str, path: str, allowed: str
) -> None:
    r = client.request(method, path)
    assert r.status_code == 405
    assert r.headers["allow"] == allowed
    assert r.json() == {
        "type": "http_error",
        "detail": f"{method} is not allowed on {path!r}; allowed: {allowed}",
    }


def test_a_body_that_is_not_json_says_so_and_where(client: TestClient) -> None:
    r = client.post("/choose-arm", content=b'{"policy": "x",')
    assert r.status_code == 422
    assert r.json()["type"] == "validation_error"
    detail = r.json()["detail"]
    assert detail.startswith("the body is not valid JSON (at character 15: ")
    assert "property name" in detail


def test_head_answers_the_dashboards_pages_as_get_does(client: TestClient) -> None:
    # the body itself is dropped by the server (uvicorn), and by this test client, for HEAD
    root = client.head("/", follow_redirects=False)
    assert (root.status_code, root.headers["location"]) == (307, "/ui")
    for path in ("/ui", "/ui/assets/app.js", "/favicon.ico"):
        r, got = client.head(path), client.get(path)
        assert r.status_code == 200, path
        assert r.headers["content-type"] == got.headers["content-type"]
        assert int(r.headers["content-length"]) == len(got.content) > 0


def test_the_icon_is_served_without_a_key_and_the_page_links_it(sqlite_url: str) -> None:
    upgrade(sqlite_url)
    with TestClient(create_app(make_settings(sqlite_url, auth="keys"))) as client:
        icon = client.get("/favicon.ico")
        assert icon.status_code == 200
        assert icon.headers["content-type"].startswith("image/svg+xml")
        assert icon.content.startswith(b"<svg")
        assert client.get("/ui/assets/favicon.svg").content == icon.content
        assert '<link rel="icon" href="/ui/assets/favicon.svg"' in client.get("/ui").text
        assert client.get("/policies").status_code == 401  # the API still needs one
