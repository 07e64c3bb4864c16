"""The dashboard at ``/ui`` in a real headless browser (Debian's chromium, driven by selenium)
against a real ``caldec serve``: the page loads with no request leaving localhost, its charts
draw from the API, a rollback from the version table serves a new version, and in keys mode
nothing shows until a key is entered.

Screenshots: ``CALDEC_SCREENSHOTS=docs/dashboard .venv/bin/python -m pytest
tests/service/test_dashboard.py`` writes the committed ones (docs/dashboard/README.md).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from caldec.models.datasets.favorita import load_favorita
from caldec.models.datasets.favorita_synth import SynthConfig, write
from caldec.models.inventory.demand_model import DemandModelConfig
from caldec.models.inventory.features import n_features
from caldec.models.inventory.forecaster import save, train_forecaster
from caldec.service.auth.keys import create_key
from caldec.service.core.db import make_engine, make_session_factory
from caldec.service.migrate import upgrade
from tests.service.test_durability import _free_port, start_server

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
D = 3

pytestmark = pytest.mark.slow


def _browser_or_skip() -> None:
    if Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists():
        return
    message = (
        "chromium and chromium-driver are not installed (apt-get install chromium chromium-driver)"
    )
    if os.environ.get("CI") == "true":
        pytest.fail(message)  # .ci/run installs them: required there
    pytest.skip(message)


@pytest.fixture()
def browser(tmp_path: Path) -> Iterator[Any]:
    _browser_or_skip()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking", "--disable-sync",
                 "--disable-component-update", "--window-size=1400,1800",
                 f"--user-data-dir={tmp_path / 'chromium'}"):  # fmt: skip
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=options, service=Service(CHROMEDRIVER))
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


def _serve(tmp_path: Path, **env: str) -> tuple[str, Any, str]:
    url = f"sqlite:///{tmp_path / 'ui.db'}"
    upgrade(url)
    port = _free_port()
    env = {"CALDEC_DATABASE_URL": url, "CALDEC_PORT": str(port), "CALDEC_LOG_LEVEL": "warning",
           **env}  # fmt: skip
    proc = start_server(env, port, tmp_path / "server.log")
    return f"http://127.0.0.1:{port}", proc, url


def _stop(proc: Any) -> None:
    proc.terminate()
    proc.wait(timeout=30)


def _seed(base: str, headers: dict[str, str] | None = None) -> None:
    """A CalLinUCB policy fed a miscalibrated stream (noise 0.5 where it forecasts 1), then
    refit: versions 1 (initial) and 2 (refit, with its reliability curve)."""
    h = headers or {}
    body = {"name": "banner", "algorithm": "callinucb", "arms": ["a", "b", "c"], "n_features": D,
            "calibration": "holdout", "calibration_fraction": 0.3, "estimate_noise": False,
            "refit_every_n": 10**6}  # fmt: skip
    assert httpx.post(f"{base}/policies", json=body, headers=h).status_code == 201
    rng = np.random.default_rng(0)
    theta = rng.normal(size=(3, D))
    events = []
    with httpx.Client(base_url=base, headers=h, timeout=30) as client:
        for i in range(600):
            x = rng.normal(size=D)
            out = client.post("/choose-arm", json={"policy": "banner", "context": x.tolist(),
                                                   "event_id": f"e{i}"}).json()  # fmt: skip
            arm = ["a", "b", "c"].index(out["arm"])
            events.append({"event_id": out["event_id"],
                           "reward": float(x @ theta[arm] + 0.5 * rng.normal())})  # fmt: skip
        for start in range(0, len(events), 200):
            sent = client.post("/webhooks/reward", json={"events": events[start : start + 200]})
            assert sent.status_code == 200, sent.text
        refit = client.post("/policies/banner/refit").json()
    assert refit["accepted"] and refit["model_version"] == 2, refit


def _demand_model(tmp_path: Path) -> tuple[Path, Any]:
    """A small trained demand model on seeded Favorita-shaped files (as tests/service/inventory)."""
    write(SynthConfig(n_items=2, n_stores=1, start="2013-06-01", end="2016-08-31", seed=5),
          tmp_path / "favorita")  # fmt: skip
    panel = load_favorita(tmp_path / "favorita", n_items=2)
    forecaster = train_forecaster(
        panel, DemandModelConfig(n_features=n_features(), epochs=2, mc_samples=20)
    )
    return save(forecaster, tmp_path / "artifacts"), panel


INVENTORY_ENV = {"CALDEC_INVENTORY_SHELF_LIFE": "5", "CALDEC_INVENTORY_CANDIDATES": "300",
                 "CALDEC_INVENTORY_SAMPLES": "40"}  # fmt: skip


def _orders(base: str, panel: Any, days: range) -> None:
    """Both planners order both items each day, and each order gets that day's demand."""
    with httpx.Client(base_url=base, timeout=60) as client:
        for day in days:
            for item in range(2):
                for planner in ("calibrated", "heuristic"):
                    event = f"{planner}-{day}-{item}"
                    body = {"event_id": event, "item": str(panel.items[item]),
                            "date": str(panel.dates[day].date()), "inventory": [1, 0, 2, 0, 3],
                            "history": panel.demand[day - 40 : day, item].tolist(),
                            "planner": planner}  # fmt: skip
                    assert client.post("/order", json=body).status_code == 200
                    sold = {"event_id": event, "demand": float(panel.demand[day, item])}
                    assert client.post("/webhooks/sales", json=sold).status_code == 200


def _wait(driver: Any, condition: Callable[[], Any], what: str, timeout: float = 30) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.1)
    logs = driver.get_log("browser")
    raise AssertionError(f"timed out waiting for {what}; browser log: {logs}")


def _paths(driver: Any, chart: str) -> int:
    return int(driver.execute_script(
        f"return document.querySelectorAll('#{chart} path.series').length"))  # fmt: skip


def _screenshot(driver: Any, name: str) -> None:
    folder = os.environ.get("CALDEC_SCREENSHOTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(Path(folder) / name))


def test_the_dashboard_draws_a_policy_and_rolls_it_back(browser: Any, tmp_path: Path) -> None:
    artifact, panel = _demand_model(tmp_path)
    base, proc, _ = _serve(tmp_path, CALDEC_INVENTORY_MODEL=str(artifact), **INVENTORY_ENV)
    try:
        quiet = {"name": "quiet", "algorithm": "linucb", "arms": ["x", "y"], "n_features": 1}
        assert httpx.post(f"{base}/policies", json=quiet).status_code == 201  # listed first
        one = {"policy": "quiet", "context": [0.5]}
        assert httpx.post(f"{base}/choose-arm", json=one).status_code == 200  # before banner's
        _seed(base)
        _orders(base, panel, range(len(panel.dates) - 12, len(panel.dates) - 2))
        assert httpx.get(f"{base}/", follow_redirects=False).headers["location"] == "/ui"
        browser.get(f"{base}/ui")
        _wait(browser, lambda: browser.execute_script("return document.body.dataset.loaded"),
              "the policy to load")  # fmt: skip
        names = [
            e.text for e in browser.find_elements("css selector", "#policies tbody td:first-child")
        ]
        assert names == ["quiet", "banner"]
        # it opens on the policy with the most recent decision, not the first listed
        assert browser.execute_script("return document.body.dataset.loaded") == "banner"
        for chart in ("chart-decisions", "chart-reward", "chart-reliability", "chart-calibration"):
            assert _paths(browser, chart) >= 1, chart
        # decisions and rewarded: both drawn, 600 of each in the last 24 hours
        drawn = browser.execute_script(
            "return [...document.querySelectorAll('#chart-decisions path.series')]"
            ".map(p => p.dataset.name)")  # fmt: skip
        assert drawn == ["decisions", "rewarded"]
        bars = browser.find_elements("css selector", "#chart-arms rect.bar")
        assert len(bars) == 3
        shares = [
            e.text
            for e in browser.find_elements("css selector", "#chart-arms text:not(.axis-title)")
        ][1::2]
        assert sum(float(s.split("%")[0]) for s in shares) == pytest.approx(100, abs=0.2)
        assert browser.find_element("id", "reliability-version").text == "2"
        # every chart names its axes; the version chart labels only versions that exist
        for chart in (
            "chart-decisions",
            "chart-reward",
            "chart-arms",
            "chart-reliability",
            "chart-calibration",
        ):
            titles = browser.find_elements("css selector", f"#{chart} text.axis-title")
            assert len(titles) == 2 and all(t.text for t in titles), chart
        ticks = [e.text for e in browser.find_elements("css selector", "#chart-calibration .tick")]
        assert ticks == ["v2"]
        drawn = browser.execute_script(
            "return [...document.querySelectorAll('#chart-reward path.series')]"
            ".map(p => p.dataset.name)")  # fmt: skip
        assert drawn == ["this policy", "uniform"]  # one bucket each, a dot each
        assert len(browser.find_elements("css selector", "#chart-reward circle")) == 2
        refits = browser.find_elements("css selector", "#refits tbody tr")
        assert [r.get_attribute("class") for r in refits] == ["accepted"]
        assert "v2" in refits[0].text
        assert "one time bucket" in browser.find_element("id", "stats-note").text
        assert not browser.find_element("id", "key-form").is_displayed()  # open mode: no key box
        assert "none" in browser.find_element("id", "pending").text  # no reward window
        # the inventory KPIs: one daily series per planner in each chart
        _wait(browser, lambda: browser.execute_script("return document.body.dataset.inventory"),
              "the inventory KPIs")  # fmt: skip
        for chart in ("chart-waste", "chart-stockout", "chart-inventory-reward"):
            assert _paths(browser, chart) == 2, chart
            titles = browser.find_elements("css selector", f"#{chart} text.axis-title")
            assert len(titles) == 2 and all(t.text for t in titles), chart
        kpis = httpx.get(f"{base}/inventory/kpis?by_day=true").json()
        assert len(kpis) == 2 * 10  # ten days, two planners
        _screenshot(browser, "policy.png")

        rows = browser.find_elements("css selector", "#versions tbody tr")
        assert [r.get_attribute("data-version") for r in rows] == ["2", "1"]
        rows[1].find_element("css selector", "button.rollback").click()
        browser.switch_to.alert.accept()
        _wait(browser, lambda: "now serves version 3" in browser.find_element("id", "status").text,
              "the rollback")  # fmt: skip
        served = httpx.get(f"{base}/policies/banner").json()
        assert served["model_version"] == 3
        versions = httpx.get(f"{base}/policies/banner/versions").json()
        assert versions[-1]["reason"] == "rollback" and versions[-1]["metrics"]["to_version"] == 1
        _wait(browser, lambda: browser.find_elements("css selector", "#versions tbody tr")[0]
              .text.startswith("3 (serving)"), "the version table to follow")  # fmt: skip
        # every request the page made went to caldec itself (no CDN)
        origins = browser.execute_script(
            "return performance.getEntriesByType('resource').map(e => new URL(e.name).origin)"
        )
        assert set(origins) <= {base}
        _screenshot(browser, "rolled-back.png")
        # the API docs too, rendered: ReDoc and Swagger UI load nothing from elsewhere
        for page, rendered in (("/redoc", ".api-content"), ("/docs", ".opblock")):
            browser.get(f"{base}{page}")
            _wait(
                browser,
                lambda r=rendered: browser.execute_script(  # type: ignore[misc]
                    f"return document.querySelectorAll('{r}').length"
                ),
                f"{page} to render",
            )
            origins = browser.execute_script(
                "return performance.getEntriesByType('resource').map(e => new URL(e.name).origin)"
            )
            assert origins and set(origins) <= {base}, (page, origins)
    finally:
        _stop(proc)


def test_in_keys_mode_the_dashboard_shows_nothing_until_a_key_is_entered(
    browser: Any, tmp_path: Path
) -> None:
    base, proc, url = _serve(tmp_path, CALDEC_AUTH="keys")
    try:
        engine = make_engine(url)
        key, _ = create_key(
            make_session_factory(engine), "dashboard", ["admin", "decide", "feedback"], None
        )
        engine.dispose()
        _seed(base, {"Authorization": f"Bearer {key}"})
        assert httpx.get(f"{base}/policies").status_code == 401  # the data needs the key
        browser.get(f"{base}/ui")
        _wait(browser, lambda: "needs an API key" in browser.find_element("id", "status").text,
              "the key prompt")  # fmt: skip
        assert browser.find_element("id", "key-form").is_displayed()
        assert browser.find_elements("css selector", "#policies tbody tr") == []
        assert browser.find_element("id", "policy-section").get_attribute("hidden") is not None
        _screenshot(browser, "keys-mode.png")
        browser.find_element("id", "key").send_keys(key)
        browser.find_element("css selector", "#key-form button").click()
        _wait(browser, lambda: browser.execute_script("return document.body.dataset.loaded"),
              "the policy to load with the key")  # fmt: skip
        assert _paths(browser, "chart-decisions") == 2
    finally:
        _stop(proc)


def test_the_dashboard_assets_are_in_the_package() -> None:
    from caldec.service.core import ui

    for name in ("index.html", *ui.TYPES):
        assert (ui.ASSETS / name).is_file(), name
    page = (ui.ASSETS / "index.html").read_text()
    assert "http://" not in page and "https://" not in page  # nothing fetched from elsewhere
