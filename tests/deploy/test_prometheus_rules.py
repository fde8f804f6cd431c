"""deploy/prometheus: the config and rules pass promtool, the rule unit tests pass, names are Pomona's."""

from __future__ import annotations

import re
import subprocess

import pytest

from services.launcher.stages import metrics_ports
from services.runtime import metrics as pm
from tests.deploy.conftest import DEPLOY, need_tool

PROM = DEPLOY / "prometheus"
RULES = PROM / "rules" / "pomona.rules.yml"
RULE_TESTS = PROM / "tests" / "pomona.rules.test.yml"

# Every metric name Pomona exports (services/runtime/metrics.py), with the series a histogram adds.
KNOWN = {v for k, v in vars(pm).items() if k.isupper() and isinstance(v, str) and v.startswith("pomona_")}
KNOWN |= {
    f"{n}_{s}"
    for n in (pm.PROCESSING_SECONDS, pm.E2E_LATENCY, pm.STAGE_LATENCY)
    for s in ("bucket", "sum", "count")
}


def load_yaml(path):
    # PyYAML is not a Pomona dependency; the promtool checks above run without it.
    yaml = pytest.importorskip("yaml", reason="PyYAML is not installed (pip install pyyaml)")
    return yaml.safe_load(path.read_text())


def promtool(*args: str) -> subprocess.CompletedProcess:
    tool = need_tool("promtool")
    return subprocess.run([tool, *args], cwd=PROM, capture_output=True, text=True, timeout=120)


def metric_names(expr: str) -> set[str]:
    return set(re.findall(r"\bpomona_[a-z0-9_]+\b", expr))


def alert_rules() -> list[dict]:
    groups = load_yaml(RULES)["groups"]
    return [r for g in groups for r in g["rules"] if "alert" in r]


def test_promtool_check_config():
    out = promtool("check", "config", "prometheus.yml")
    assert out.returncode == 0, out.stdout + out.stderr


def test_promtool_check_rules():
    out = promtool("check", "rules", str(RULES.relative_to(PROM)))
    assert out.returncode == 0, out.stdout + out.stderr


def test_promtool_test_rules():
    out = promtool("test", "rules", str(RULE_TESTS.relative_to(PROM)))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "SUCCESS" in out.stdout


def test_every_alert_has_a_firing_and_a_silent_case():
    tests = load_yaml(RULE_TESTS)["tests"]
    fires, silent = set(), set()
    for t in tests:
        for a in t["alert_rule_test"]:
            (fires if a["exp_alerts"] else silent).add(a["alertname"])
    names = {r["alert"] for r in alert_rules()}
    assert names == {
        "PomonaLatencyBudgetBroken",
        "PomonaServiceDown",
        "PomonaStageStalled",
        "PomonaPipelineStalled",
        "PomonaDropRateHigh",
        "PomonaFramesLost",
        "PomonaBadMessages",
        "PomonaClockSkew",
    }
    assert names <= fires, f"alerts never shown to fire: {sorted(names - fires)}"
    assert names <= silent, f"alerts never shown to stay silent: {sorted(names - silent)}"


def test_rules_use_only_pomona_metric_names():
    groups = load_yaml(RULES)["groups"]
    for rule in (r for g in groups for r in g["rules"]):
        unknown = metric_names(rule["expr"]) - KNOWN
        assert not unknown, f"{rule.get('alert') or rule.get('record')}: unknown metric(s) {sorted(unknown)}"


def test_targets_cover_every_service_on_its_port():
    groups = load_yaml(PROM / "targets" / "pomona.yml")
    got = {g["labels"]["service"]: g["targets"] for g in groups}
    assert got == {s: [f"127.0.0.1:{p}"] for s, p in metrics_ports().items()}
