"""/docs and /redoc work offline: every asset they load is served by caldec itself."""

from __future__ import annotations

import re

from fastapi.testclient import TestClient


def test_the_docs_pages_load_only_assets_the_server_serves(client: TestClient) -> None:
    for page in ("/docs", "/redoc"):
        html = client.get(page)
        assert html.status_code == 200 and html.headers["content-type"].startswith("text/html")
        assert "cdn" not in html.text.lower() and "fonts.googleapis" not in html.text
        sources = re.findall(r'(?:src|href)="([^"]+)"', html.text)
        urls = re.findall(r"url: ?'([^']+)'", html.text) + re.findall(
            r'spec-url="([^"]+)"', html.text
        )
        assert sources and all(not s.startswith(("http:", "https:", "//")) for s in sources)
        for path in sources + urls:
            asset = client.get("/" + path.lstrip("/"))
            assert asset.status_code == 200, path
            assert len(asset.content) > 100
    js = client.get("/docs/assets/swagger-ui-bundle.js")
    assert js.headers["content-type"].startswith("text/javascript") and b"SwaggerUI" in js.content
    assert client.get("/openapi.json").json()["info"]["title"] == "caldec"
    assert client.get("/docs/assets/nope.js").status_code == 404


def test_redoc_s_attribution_logo_is_served_here_not_by_its_cdn(client: TestClient) -> None:
    bundle = client.get("/docs/assets/redoc.standalone.js").content
    assert b"cdn.redoc.ly" not in bundle and b"/docs/assets/redocly-logo.svg" in bundle
    assert b"https://" not in bundle.split(b"redocly logo", 1)[1][:200]  # the img's own src
    logo = client.get("/docs/assets/redocly-logo.svg")
    assert logo.status_code == 200 and logo.headers["content-type"].startswith("image/svg+xml")
