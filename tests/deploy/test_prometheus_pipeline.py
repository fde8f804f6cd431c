"""The monitoring stack end to end: `pomona up`, a real Prometheus server (Debian's), the shipped config.

Starts the pipeline with the shipped models, starts Prometheus on the shipped prometheus.yml and alert
rules (scrape interval shortened to 1 s, targets pointed at this pipeline's ports), waits for scrapes,
then runs every Grafana panel's PromQL through Prometheus's HTTP API: each must return data. Also
checks every target is up and every rule group evaluates without error.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from services.launcher.ports import port_free
from services.launcher.stages import metrics_port, metrics_ports
from services.runtime.paths import models_dir
from tests.deploy.conftest import DEPLOY, REPO, child_env, free_port, need_tool

pytestmark = [pytest.mark.integration, pytest.mark.slow]

DASHBOARD = DEPLOY / "grafana" / "dashboards" / "pomona.json"
RATE_WINDOW = "10s"  # stands in for Grafana's $__rate_interval (>= 4 scrapes of 1 s)
WAIT_S = 150.0  # pipeline start (model loading on a busy machine) plus enough scrapes


def pick_metrics_offset() -> int:
    """An offset for `pomona up --metrics-offset` whose every /metrics port is free."""
    for offset in range(21000, 40000, 1000):
        ports = [metrics_port(s, k, offset) for s in metrics_ports() for k in range(2)]
        if all(port_free(p) for p in ports):
            return offset
    pytest.skip("no free block of /metrics ports")


def write_prometheus_config(root: Path, offset: int, web_port: int) -> Path:
    """The shipped deploy/prometheus with 1 s intervals and this pipeline's targets."""
    shutil.copytree(DEPLOY / "prometheus", root, dirs_exist_ok=True)
    cfg = root / "prometheus.yml"
    text = cfg.read_text()
    for old, new in (
        ("scrape_interval: 5s", "scrape_interval: 1s"),
        ("scrape_timeout: 4s", "scrape_timeout: 1s"),
        ("evaluation_interval: 5s", "evaluation_interval: 1s"),
        ("127.0.0.1:9090", f"127.0.0.1:{web_port}"),
    ):
        assert old in text, f"deploy/prometheus/prometheus.yml no longer has {old!r}"
        text = text.replace(old, new)
    cfg.write_text(text)
    # file_sd reads YAML; JSON is YAML.
    groups = [
        {"targets": [f"127.0.0.1:{metrics_port(s, 0, offset)}"], "labels": {"service": s}}
        for s in metrics_ports()
    ]
    for f in (root / "targets").glob("*.yml"):
        f.unlink()
    (root / "targets" / "pomona.yml").write_text(json.dumps(groups))
    return cfg


def api(port: int, path: str, **params) -> dict:
    url = f"http://127.0.0.1:{port}/api/v1/{path}"
    if params:
        url += "?" + urllib.parse.urlencode(params)
    with urllib.request.urlopen(url, timeout=5) as r:
        body = json.loads(r.read())
    assert body["status"] == "success", body
    return body["data"]


def panel_queries() -> list[tuple[str, str]]:
    d = json.loads(DASHBOARD.read_text())
    out = []
    for p in d["panels"]:
        for t in p.get("targets", []):
            out.append((f"{p['title']} [{t['refId']}]", t["expr"].replace("$__rate_interval", RATE_WINDOW)))
    return out


def tail(path: Path, n: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


@pytest.fixture
def pipeline_and_prometheus(tmp_path):
    prometheus = need_tool("prometheus")
    need_tool("promtool")
    missing = [n for n in ("dasnet.onnx", "pointnet.onnx") if not (models_dir() / n).is_file()]
    if missing:
        pytest.skip(f"the shipped models are not in {models_dir()}: {missing} (train and export them first)")
    offset = pick_metrics_offset()
    router_port = free_port()
    web_port = free_port()
    logs = tmp_path / "logs"
    up_log = open(tmp_path / "up.log", "w")  # noqa: SIM115 - closed in the finally below
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "up",
            "--port",
            str(router_port),
            "--metrics-offset",
            str(offset),
            "--log-dir",
            str(logs),
            "--monitor-port",  # the monitor page `pomona up` starts: off 8080, which may be taken
            str(free_port()),
            "--rate-hz",
            "8",
            # Some frames without apples (the synthetic frames are seeded, so the same ones every run):
            # recognition drops them as no_fruit, so the drops panel has data as well.
            "--set",
            "camera_ingest.synthetic.n_apples=[0, 7]",
        ],
        cwd=REPO,
        env=child_env(),
        stdout=up_log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    cfg = write_prometheus_config(tmp_path / "prometheus", offset, web_port)
    prom_log = open(tmp_path / "prometheus.log", "w")  # noqa: SIM115
    prom = subprocess.Popen(
        [
            prometheus,
            f"--config.file={cfg}",
            f"--storage.tsdb.path={tmp_path / 'tsdb'}",
            f"--web.listen-address=127.0.0.1:{web_port}",
            "--log.level=warn",
        ],
        cwd=cfg.parent,
        stdout=prom_log,
        stderr=subprocess.STDOUT,
    )
    try:
        yield {"web_port": web_port, "up": up, "prom": prom, "tmp": tmp_path, "logs": logs}
    finally:
        # SIGINT: `pomona up` stops every service cleanly (as Ctrl-C does).
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGINT)
            try:
                up.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait(10)
        prom.terminate()
        try:
            prom.wait(15)
        except subprocess.TimeoutExpired:
            prom.kill()
        up_log.close()
        prom_log.close()


def test_every_panel_query_returns_data(pipeline_and_prometheus):
    env = pipeline_and_prometheus
    port, tmp = env["web_port"], env["tmp"]
    queries = panel_queries()
    assert len(queries) >= 8
    deadline = time.monotonic() + WAIT_S
    empty: list[str] = [name for name, _ in queries]
    errors: dict[str, str] = {}
    while time.monotonic() < deadline:
        for proc, name in ((env["up"], "pomona up"), (env["prom"], "prometheus")):
            if proc.poll() is not None:
                log = tmp / ("up.log" if name == "pomona up" else "prometheus.log")
                pytest.fail(f"{name} exited with {proc.returncode}:\n{tail(log)}")
        empty, errors = [], {}
        for name, expr in queries:
            try:
                data = api(port, "query", query=expr)
            except (OSError, AssertionError) as exc:  # not up yet, or a bad query
                errors[name] = str(exc)
                empty.append(name)
                continue
            if not data["result"]:
                empty.append(name)
        if not empty:
            break
        time.sleep(2.0)
    assert not empty, (
        f"panel queries without data after {WAIT_S:.0f} s: {empty}\nerrors: {errors}\n"
        f"pomona up:\n{tail(tmp / 'up.log')}\nprometheus:\n{tail(tmp / 'prometheus.log')}"
    )

    # Every service's target is scraped and up.
    targets = api(port, "targets")["activeTargets"]
    pomona = [t for t in targets if t["labels"]["job"] == "pomona"]
    assert sorted(t["labels"]["service"] for t in pomona) == sorted(metrics_ports())
    assert all(t["health"] == "up" for t in pomona), [(t["scrapeUrl"], t["lastError"]) for t in pomona]

    # The shipped alert rules load and evaluate on real series without error.
    groups = api(port, "rules")["groups"]
    assert {g["name"] for g in groups} == {"pomona.recording", "pomona.alerts"}
    bad = [(r["name"], r.get("lastError")) for g in groups for r in g["rules"] if r["health"] != "ok"]
    assert not bad, bad
    # A healthy pipeline: no service is reported down.
    firing = [a["labels"]["alertname"] for a in api(port, "alerts")["alerts"] if a["state"] == "firing"]
    assert "PomonaServiceDown" not in firing
