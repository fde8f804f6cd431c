"""deploy/grafana: the dashboard JSON is the generator's output and asks for Pomona's metrics.

That every panel's query returns data from a live pipeline is tests/deploy/test_prometheus_pipeline.py.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

from services.runtime import metrics as pm
from tests.deploy.conftest import DEPLOY, REPO

GRAFANA = DEPLOY / "grafana"
DASHBOARD = GRAFANA / "dashboards" / "pomona.json"
RULES = DEPLOY / "prometheus" / "rules" / "pomona.rules.yml"

KNOWN = {v for k, v in vars(pm).items() if k.isupper() and isinstance(v, str) and v.startswith("pomona_")}
KNOWN |= {
    f"{n}_{s}"
    for n in (pm.PROCESSING_SECONDS, pm.E2E_LATENCY, pm.STAGE_LATENCY)
    for s in ("bucket", "sum", "count")
}


def panel_exprs(dashboard: dict) -> list[tuple[str, str]]:
    return [(p["title"], t["expr"]) for p in dashboard["panels"] for t in p.get("targets", [])]


def test_committed_json_is_the_generators_output():
    out = subprocess.run(
        [sys.executable, str(GRAFANA / "build_dashboard.py"), "--check"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr


def test_dashboard_has_the_panels_an_operator_needs():
    d = json.loads(DASHBOARD.read_text())
    titles = " | ".join(p["title"] for p in d["panels"]).lower()
    for words in (
        "p50 / p95 / p99",
        "per-stage latency",
        "frames per second",
        "drops by reason",
        "live instances",
        "picks per minute",
        "pick results by reason",
        "fruits counted",
    ):
        assert words in titles, f"no panel about {words!r}"
    latency = next(p for p in d["panels"] if "p99" in p["title"])
    exprs = [t["expr"] for t in latency["targets"]]
    for q in ("0.5", "0.95", "0.99"):
        assert any(e.startswith(f"histogram_quantile({q},") and pm.E2E_LATENCY in e for e in exprs)
    assert any(pm.BUDGET_GAUGE in e for e in exprs), "no budget line"
    assert pm.BUDGET_S == 0.32


def test_queries_use_pomona_metrics_and_recorded_rules():
    d = json.loads(DASHBOARD.read_text())
    recorded = set(re.findall(r"record:\s*(\S+)", RULES.read_text()))
    for title, expr in panel_exprs(d):
        names = set(re.findall(r"\bpomona_[a-z0-9_]+\b", expr))
        assert names <= KNOWN, f"{title}: unknown metric(s) {sorted(names - KNOWN)}"
        for rec in re.findall(r"\bpomona:[a-z0-9_:]+", expr):
            assert rec in recorded, f"{title}: {rec} is not a recording rule of {RULES.name}"


def test_provisioning_matches_the_dashboard():
    d = json.loads(DASHBOARD.read_text())
    ds = (GRAFANA / "provisioning" / "datasources" / "pomona.yml").read_text()
    uid = re.search(r"uid:\s*(\S+)", ds)[1]
    assert d["templating"]["list"][0]["current"]["value"] == uid
    for p in d["panels"]:
        assert p["datasource"]["uid"] == "${datasource}"
    provider = (GRAFANA / "provisioning" / "dashboards" / "pomona.yml").read_text()
    assert "type: file" in provider and "path: /var/lib/grafana/dashboards/pomona" in provider
