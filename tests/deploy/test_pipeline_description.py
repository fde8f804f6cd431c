"""deploy/pipeline.toml is the one description of the graph: the code and every deploy file agree with it,
and no service spells another stage's name."""

from __future__ import annotations

import ast
import importlib
import re
import shlex
import typing
from pathlib import Path

import pytest

from services.launcher import stages
from services.launcher.processes import PipelineOptions, expected_instances
from services.runtime.graph import PipelineFileError, load_pipeline, parse_pipeline
from services.runtime.service import Service, Stage
from tests.deploy.conftest import DEPLOY, REPO

GRAPH = load_pipeline()
NAMES = GRAPH.names()


def service_class(module: str) -> type:
    mod = importlib.import_module(f"{module}.service")
    found = [
        v
        for v in vars(mod).values()
        if isinstance(v, type) and issubclass(v, Service) and v.__module__ == mod.__name__
    ]
    assert len(found) == 1, f"{module}.service: expected one Service subclass, found {found}"
    return found[0]


def test_the_shipped_description_is_the_one_loaded():
    assert GRAPH.path == DEPLOY / "pipeline.toml"
    assert NAMES[0] == stages.source() and not GRAPH.stage(stages.source()).inputs


@pytest.mark.parametrize("name", NAMES)
def test_each_stage_s_code_matches_its_entry(name):
    spec = GRAPH.stage(name)
    assert importlib.util.find_spec(f"{spec.module}.__main__") is not None
    cls = service_class(spec.module)
    assert cls.name == name
    assert typing.get_type_hints(cls.__init__)["cfg"] is spec.config_class()
    if issubclass(cls, Stage):
        assert cls.input_topic in spec.input_topics(), f"{name}: reads {cls.input_topic.name}"
        assert cls.output_topic is spec.output_topic(), f"{name}: writes {cls.output_topic}"


def test_dispatch_targets_follow_the_description():
    assert [GRAPH.dispatch_target(n) for n in NAMES] == [
        GRAPH.stage(n).sends_to if GRAPH.stage(GRAPH.stage(n).sends_to).scalable else None for n in NAMES
    ]
    # Every scalable stage is fed by dispatch (otherwise its workers would each get every message).
    fed = {GRAPH.dispatch_target(n) for n in NAMES}
    assert {s.name for s in GRAPH.stages if s.scalable} <= fed


def test_no_service_spells_another_stage_s_name():
    offenders = []
    for path in sorted((REPO / "services").rglob("*.py")):
        rel = path.relative_to(REPO)
        if len(rel.parts) < 3 or rel.parts[1] not in (*NAMES, "runtime") or rel.name == "graph.py":
            continue  # the stages and their runtime; the CLI, offline tools and launcher name stages for users
        own = rel.parts[1]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Constant) and node.value in NAMES and node.value != own:
                offenders.append(f"{rel}:{node.lineno}: {node.value!r}")
    assert offenders == [], "stage names belong in deploy/pipeline.toml:\n" + "\n".join(offenders)


def test_launcher_tables_come_from_the_description():
    assert tuple(reversed(NAMES)) == stages.services()
    assert {s.name: s.metrics_port for s in GRAPH.stages} == stages.metrics_ports()
    assert set(stages.scalable()) == {s.name for s in GRAPH.stages if s.scalable}
    opts = PipelineOptions(workers={"recognition": 3, "pose_consumer": 2})
    assert expected_instances(opts)["recognition"] == 3
    assert expected_instances(opts)["pose_consumer"] == 1  # not scalable: the description's


@pytest.mark.parametrize("name", NAMES)
def test_systemd_unit_runs_the_stage_s_module_on_its_port(name):
    spec = GRAPH.stage(name)
    stem = "pomona-" + name.replace("_", "-")
    unit = DEPLOY / "systemd" / (f"{stem}@.service" if spec.scalable else f"{stem}.service")
    text = unit.read_text().replace("\\\n", " ")
    exec_start = re.search(r"^ExecStart=(.+)$", text, re.M)[1]
    assert shlex.split(exec_start)[1:3] == ["-m", spec.module]
    port = re.search(r"^Environment=METRICS_PORT=(\S+)$", text, re.M)[1]
    for k in range(3 if spec.scalable else 1):
        assert int(port.replace("%i", str(k))) == spec.metrics_port + 10 * k


def test_compose_and_prometheus_targets_match():
    yaml = pytest.importorskip("yaml", reason="PyYAML is not installed (pip install pyyaml)")
    services = yaml.safe_load((DEPLOY / "container" / "compose.yaml").read_text())["services"]
    for spec in GRAPH.stages:
        cmd = services[spec.name]["command"]
        assert cmd[0] == spec.module and f"--set=common.metrics.port={spec.metrics_port}" in cmd
    # The monitor is no stage (it only listens): compose runs it against the stages' router, published
    # on the host's loopback only (pomona-monitor.service binds 127.0.0.1 the same way).
    router = next(
        c for c in services[GRAPH.stages[0].name]["command"] if c.startswith("--set=common.bus.connect=")
    )
    monitor = services["monitor"]
    assert monitor["command"][:2] == ["services.cli", "monitor"]
    assert "--connect=" + yaml.safe_load(router.split("=", 2)[2])[0] in monitor["command"]
    assert monitor["ports"] and all(p.startswith("127.0.0.1:") for p in monitor["ports"])
    unit = (DEPLOY / "systemd" / "pomona-monitor.service").read_text()
    assert re.search(r"^ExecStart=\S+ -m services\.cli monitor ", unit, re.M)
    assert re.search(r"^Environment=MONITOR_HOST=127\.0\.0\.1$", unit, re.M)
    targets = yaml.safe_load((DEPLOY / "prometheus" / "targets" / "pomona.yml").read_text())
    assert {g["labels"]["service"]: g["targets"] for g in targets} == {
        s.name: [f"127.0.0.1:{s.metrics_port}"] for s in GRAPH.stages
    }
    dns = yaml.safe_load((DEPLOY / "container" / "prometheus.yml").read_text())
    found = {c["names"][0]: c["port"] for job in dns["scrape_configs"] for c in job["dns_sd_configs"]}
    assert found == {s.name: s.metrics_port for s in GRAPH.stages}


def test_dockerfile_ships_the_description():
    assert (
        "COPY deploy/pipeline.toml deploy/pipeline.toml" in (DEPLOY / "container" / "Dockerfile").read_text()
    )


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t: t.replace('sends_to = "recognition"', 'sends_to = "nowhere"'), "is not a stage"),
        (lambda t: t.replace('output = "clouds"', 'output = "grasps"'), "does not take its output"),
        (lambda t: t.replace('inputs = ["frame"]', 'inputs = ["frames"]'), "no topic 'frames'"),
        (lambda t: t.replace("metrics_port = 9103", "metrics_port = 9102"), "metrics ports repeat"),
        (lambda t: t.replace("scalable = true", 'scalable = "yes"', 1), "field 'scalable' must be a bool"),
        (
            lambda t: t.replace("instances = 1\nmetrics_port = 9105", "instances = 2\nmetrics_port = 9105"),
            "instances must be 1",
        ),
        (lambda t: t + "\n[extra]\n", "expected only [[stage]] tables"),
    ],
)
def test_a_wrong_description_is_named(tmp_path: Path, edit, message):
    bad = tmp_path / "pipeline.toml"
    bad.write_text(edit((DEPLOY / "pipeline.toml").read_text()))
    with pytest.raises(PipelineFileError, match=re.escape(message)) as err:
        parse_pipeline(bad)
    assert str(bad) in str(err.value)


@pytest.mark.parametrize("router", ["router", "router-remote"])
def test_hardened_acl_lets_each_stage_publish_its_output(router):
    """The hardened router's access control follows the description: a stage's certificate may put its
    output topic and announce its own workers."""
    import json

    zenoh = pytest.importorskip("zenoh")
    conf = zenoh.Config.from_json5((DEPLOY / "zenoh" / "hardened" / f"{router}.json5").read_text())
    acl = json.loads(conf.get_json("access_control"))
    rules = {r["id"]: r for r in acl["rules"]}
    from services.launcher import hardened_acl

    for spec in GRAPH.stages:
        # A camera/arm pair's services have a subject, rules and a session config per camera (cam0 shipped).
        per_camera = spec.name in hardened_acl.PER_CAMERA
        subject = hardened_acl.subject_id(spec.name, "cam0") if per_camera else spec.name
        granted = {r for p in acl["policies"] if subject in p["subjects"] for r in p["rules"]}
        put = f"put_{spec.output.replace('/', '_')}" + ("_cam0" if per_camera else "")
        key_expr = f"pomona/*/cam0/{spec.output}/v1/**" if per_camera else f"pomona/*/*/{spec.output}/**"
        assert put in granted and key_expr in rules[put]["key_exprs"], spec.name
        assert f"alive_{spec.name}" in granted, spec.name
        config = hardened_acl.common_name(spec.name, "cam0") if per_camera else spec.name
        assert (DEPLOY / "zenoh" / "hardened" / f"{config}.json5").is_file()


def test_cli_names_a_missing_description_in_one_line(tmp_path):
    import subprocess
    import sys

    from tests.deploy.conftest import child_env

    env = child_env() | {"POMONA_PIPELINE_FILE": str(tmp_path / "none.toml")}
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", "up", "--frames", "1"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"pomona up: {tmp_path / 'none.toml'}: cannot read the pipeline description (No such file or directory); "
        "set POMONA_PIPELINE_FILE"
    ]


def test_importing_the_launcher_reads_no_description(tmp_path):
    """The description is read when the launcher first needs it, not as a side effect of an import."""
    import subprocess
    import sys

    from tests.deploy.conftest import child_env

    env = child_env() | {"POMONA_PIPELINE_FILE": str(tmp_path / "none.toml")}
    code = (
        "import services.launcher.up, services.launcher.pipeline, services.launcher.stages as p, "
        "services.offline.bench.soak, "
        "services.offline.bench.pipeline\n"
        "from services.runtime.graph import _cached\n"
        "assert _cached.cache_info().currsize == 0, _cached.cache_info()\n"
        "try:\n    p.services()\nexcept Exception as exc:\n    print(type(exc).__name__)"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "PipelineFileError"


PORT_RE = re.compile(r"(?<![\d.])(91\d\d)(?!\d)")


def _tag_tolerant_loader(yaml):
    """SafeLoader that reads compose's own tags (``!override``, ``!reset``) as the plain node below."""

    class Loader(yaml.SafeLoader):
        pass

    def plain(loader, _suffix, node):
        if isinstance(node, yaml.MappingNode):
            return loader.construct_mapping(node, deep=True)
        if isinstance(node, yaml.SequenceNode):
            return loader.construct_sequence(node, deep=True)
        return loader.construct_scalar(node)

    Loader.add_multi_constructor("!", plain)
    return Loader


def _yaml_blocks(obj, out: list[str]) -> list[str]:
    """The text of every mapping and list item of a parsed YAML document, innermost first."""
    import json

    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else []
    for key, value in items:
        _yaml_blocks(value, out)
        out.append(f"{key} {json.dumps(value)}")
    return out


def test_every_metrics_port_spelled_in_deploy_is_the_description_s():
    """The /metrics ports live in deploy/pipeline.toml; every other deploy file that spells one (units,
    configs' comments, compose, Prometheus targets and rule tests, the Dockerfile) must spell the port of
    the stage it is about: in YAML the stage named in the innermost block around it, elsewhere the one
    named on its line, else in the lines above, else in the file's name. Worker k: port + 10 k."""
    yaml = pytest.importorskip("yaml", reason="PyYAML is not installed (pip install pyyaml)")
    ports = {n: GRAPH.stage(n).metrics_port for n in NAMES} | {
        o.name: o.metrics_port for o in GRAPH.observers
    }
    names = sorted(ports, key=len, reverse=True)
    allowed = {n: {ports[n] + 10 * k for k in range(10)} for n in ports}
    launcher_port = 9100  # pomona up's own /metrics (services/launcher/up.py --metrics-port)
    stage_ports = [GRAPH.stage(n).metrics_port for n in NAMES]
    every = f"{min(stage_ports)}-{max(stage_ports)}"  # "all the stages' ports" (EXPOSE)

    def stages_in(text: str) -> list[str]:
        return [n for n in names if n in text]

    wrong, checked = [], 0
    for path in sorted(DEPLOY.rglob("*")):
        if not path.is_file() or path.name == "pipeline.toml":
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        rel = path.relative_to(REPO)
        file_stage = [n for n in names if n in path.name.replace("-", "_")][:1]
        if path.suffix in (".yml", ".yaml"):
            docs = yaml.load_all(text, Loader=_tag_tolerant_loader(yaml))
            blocks = [b for doc in docs if doc is not None for b in _yaml_blocks(doc, [])]
            found = [(int(p), b) for b in blocks for p in PORT_RE.findall(b)]
            for port in {p for p, _ in found}:
                checked += 1
                owners = next((stages_in(b) for p, b in found if p == port and stages_in(b)), [])
                if not any(port in allowed[n] for n in owners):
                    wrong.append(f"{rel}: {port} (stage {owners or '?'})")
            continue
        lines = text.splitlines()
        for i, line in enumerate(lines):
            for mt in PORT_RE.finditer(line.replace("%i", "0").replace(every, "")):
                port = int(mt[1])
                checked += 1
                above = (stages_in(lines[j]) for j in range(i, max(-1, i - 10), -1))
                owners = next((o for o in above if o), file_stage)
                if (owners and any(port in allowed[n] for n in owners)) or (
                    not owners and port == launcher_port
                ):
                    continue
                wrong.append(f"{rel}:{i + 1}: {port} (stage {owners or '?'}): {line.strip()}")
    assert checked > 20
    assert wrong == [], "metrics ports that disagree with deploy/pipeline.toml:\n" + "\n".join(wrong)
