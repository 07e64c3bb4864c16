"""The inventory tenancy scenarios of ``test_tenants.py`` against a real ``caldec serve`` in
keys mode, on SQLite and PostgreSQL; the server log must hold no unhandled error."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine

from caldec.models.datasets.favorita import SalesPanel
from caldec.service.inventory.tables import OrderRow, SalesRow
from caldec.service.migrate import upgrade
from tests.service.inventory.test_tenants import SCENARIOS, SHOP, Shop, make_keys
from tests.service.live_server import DATABASES, ENV, _database
from tests.service.test_durability import _free_port, start_server


# ------------------------------------------------------------------ a real caldec serve
@pytest.fixture(scope="module", params=DATABASES)
def live_shop(
    request: pytest.FixtureRequest,
    tmp_path_factory: pytest.TempPathFactory,
    artifact: tuple[Path, SalesPanel],
) -> Iterator[Shop]:
    tmp = tmp_path_factory.mktemp(f"tenants-{request.param}")
    with _database(request, tmp) as url:
        upgrade(url)
        keys = make_keys(url)
        port = _free_port()
        env = {
            **ENV,
            "CALDEC_DATABASE_URL": url,
            "CALDEC_PORT": str(port),
            "CALDEC_AUTH": "keys",
            "CALDEC_KEY_CACHE_SECONDS": "0",
            "CALDEC_INVENTORY_MODEL": str(artifact[0]),
            **{f"CALDEC_{name.upper()}": str(value) for name, value in SHOP.items()},
        }
        log = tmp / "server.log"
        proc = start_server(env, port, log, wait=180)
        base = f"http://127.0.0.1:{port}"

        def post_raw(path: str, raw: bytes, headers: dict[str, str]) -> Any:
            return httpx.post(base + path, content=raw, headers=headers, timeout=60)

        def get_raw(path: str, params: dict[str, Any], headers: dict[str, str]) -> Any:
            return httpx.get(base + path, params=params, headers=headers, timeout=60)

        try:
            yield Shop(url, keys, artifact[1], post_raw, get_raw)
        finally:
            proc.terminate()
            proc.wait(timeout=30)
        text_ = log.read_text(errors="replace")
        assert "unhandled error" not in text_ and "Traceback" not in text_, text_[-3000:]


@pytest.fixture
def fresh_live_shop(live_shop: Shop) -> Shop:
    """The module's server with its inventory rows cleared (each scenario starts empty)."""
    engine = create_engine(live_shop.url)
    with engine.begin() as conn:
        conn.execute(SalesRow.__table__.delete())
        conn.execute(OrderRow.__table__.delete())
    engine.dispose()
    return live_shop


@pytest.mark.slow
@pytest.mark.parametrize("scenario", SCENARIOS, ids=lambda s: s.__name__)
def test_against_a_real_server(fresh_live_shop: Shop, scenario: Any) -> None:
    scenario(fresh_live_shop)
