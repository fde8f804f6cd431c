"""The monitor page in a real browser (headless Debian chromium through Playwright) on a real pipeline.

The page mirrors its numbers in ``data-*`` attributes; they must move while frames flow and end equal
to what an independent observer counted on the bus. A screenshot goes to the test's folder, and to
docs/images/monitor.png with POMONA_UPDATE_SCREENSHOT=1.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest

from services.launcher.pipeline import pipeline_running
from services.launcher.processes import PipelineOptions
from tests.integration.conftest import REPO, child_env, free_metrics_offset, free_port, require_models

pytestmark = [pytest.mark.integration, pytest.mark.slow]

CHROMIUM = Path("/usr/bin/chromium")
# --disable-dev-shm-usage: containers often give /dev/shm 64 MB, too little for Chromium's renderer.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu"]
N_FRAMES = 30
RATE_HZ = 4.0


def stats(page) -> dict[str, str]:
    return page.eval_on_selector("#stats", "e => Object.assign({}, e.dataset)")


def rows(page, table: str, attr: str) -> dict[str, int]:
    return {
        k: int(v)
        for k, v in page.eval_on_selector_all(
            f"#{table} tr[data-{attr}]", f"rs => rs.map(r => [r.dataset.{attr}, r.dataset.count])"
        )
    }


def wait_for(page, predicate, timeout_s: float, what: str) -> dict[str, str]:
    deadline = time.monotonic() + timeout_s
    while True:
        s = stats(page)
        if predicate(s):
            return s
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} within {timeout_s} s; page shows {s}")
        time.sleep(0.2)


def test_the_monitor_page_moves_and_matches_the_bus(tmp_path):
    if not CHROMIUM.is_file():
        pytest.skip(f"{CHROMIUM} is missing: apt-get install chromium (make test installs it)")
    playwright = pytest.importorskip(
        "playwright.sync_api", reason="playwright is missing: pip install -e '.[dev]'"
    )
    pytest.importorskip("aiohttp", reason="aiohttp is missing: pip install -e .")
    require_models()
    from services.launcher.observers import start_monitor, stop_child

    opts = PipelineOptions(
        router_port=free_port(),
        metrics_offset=free_metrics_offset(23000),
        log_dir=tmp_path / "logs",
        sets={"camera_ingest": [f"rate_hz={RATE_HZ}"]},
    )
    web_port = free_port()
    with pipeline_running(opts) as (pipe, obs):
        monitor, note = start_monitor(
            pipe.endpoint, web_port, tmp_path / "logs" / "monitor.log", REPO, child_env()
        )
        assert monitor is not None, note
        try:
            with playwright.sync_playwright() as p:
                browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
                page = browser.new_page(viewport={"width": 1400, "height": 760})
                page.goto(f"http://127.0.0.1:{web_port}/")
                pipe.start_camera([f"max_frames={N_FRAMES}"])
                first = wait_for(page, lambda s: int(s.get("processed", 0)) >= 3, 90, "no processed frames")
                later = wait_for(
                    page,
                    lambda s: int(s["processed"]) >= int(first["processed"]) + 3,
                    30,
                    "the processed count did not move",
                )
                assert int(later["updates"]) > int(first["updates"])
                assert float(later["fps"]) > 0 and int(later["e2eN"]) > 0
                page.wait_for_function(
                    "document.getElementById('frame').dataset.frameId !== undefined", timeout=20000
                )
                shown = int(page.eval_on_selector("#frame", "e => e.dataset.frameId"))
                page.wait_for_function(
                    f"Number(document.getElementById('frame').dataset.frameId) > {shown}", timeout=20000
                )  # the picture follows the stream
                wait_for(page, lambda s: int(s["accounted"]) >= 0.7 * N_FRAMES, 60, "the stream stalled")
                page.wait_for_timeout(600)
                page.screenshot(path=str(tmp_path / "monitor.png"))
                # Every frame accounted for on the bus; then the page must show the same figures.
                deadline = time.monotonic() + 90
                while sum(obs.first.ledger.totals().values()) < N_FRAMES and time.monotonic() < deadline:
                    time.sleep(0.2)
                totals = obs.first.ledger.totals()
                assert sum(totals.values()) == N_FRAMES, totals
                end = wait_for(
                    page,
                    lambda s: int(s["accounted"]) == N_FRAMES,
                    15,
                    f"the page did not reach {N_FRAMES} frames",
                )
                assert int(end["processed"]) == totals.get("processed", 0)
                assert int(end["dropped"]) == totals.get("dropped", 0)
                assert int(end["lost"]) == totals.get("lost", 0) == 0
                assert int(end["graspsValid"]) == obs.first.n_grasps
                assert int(end["e2eN"]) == totals.get("processed", 0)  # all within the last minute
                drops = {k: v for k, v in obs.first.ledger.drops_by_reason().items()}
                assert rows(page, "drops", "reason") == drops
                assert rows(page, "live", "stage") == dict(obs.live)
                browser.close()
        finally:
            stop_child(monitor)
    assert (tmp_path / "monitor.png").stat().st_size > 20_000
    if os.environ.get("POMONA_UPDATE_SCREENSHOT") == "1":
        shutil.copy(tmp_path / "monitor.png", REPO / "docs" / "images" / "monitor.png")


def test_pomona_up_starts_the_monitor_prints_its_url_and_stops_it(tmp_path):
    import subprocess
    import sys

    from services.launcher.ports import listening

    pytest.importorskip("aiohttp", reason="aiohttp is missing: pip install -e .")
    require_models()
    web_port = free_port()
    args = [
        "up",
        "--frames",
        "3",
        "--port",
        str(free_port()),
        "--metrics-offset",
        str(free_metrics_offset(23500)),
    ]
    args += ["--monitor-port", str(web_port), "--log-dir", str(tmp_path / "logs")]
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", "--log-level", "WARNING", *args],
        cwd=REPO,
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert f"monitor on http://127.0.0.1:{web_port}" in r.stdout
    assert not listening(web_port)  # stopped with the pipeline
