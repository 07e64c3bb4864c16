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
