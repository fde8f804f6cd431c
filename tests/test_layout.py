"""The package layout rules: the box runs without torch, and stage packages hold only their service.

- No module under ``services/`` or ``proto/`` imports ``exporters`` or ``torch``, at any indentation
  (imports inside functions count: they run when a command does).
- A stage package (one with ``__main__.py``) holds no evaluation, benchmark or dataset tool.
- The box-side commands run with torch made unimportable.
- No module under ``services/``, ``proto/``, ``exporters/`` is longer than 600 lines (a short, commented
  list of files being split elsewhere aside).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FORBIDDEN_ON_THE_BOX = ("exporters", "torch", "torchvision", "onnx")  # onnx: the export package, not runtime


def _imported_modules(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
    return found


def test_no_box_module_imports_the_torch_side():
    offenders = []
    for top in ("services", "proto"):
        for path in sorted((REPO / top).rglob("*.py")):
            for lineno, module in _imported_modules(path):
                if module.split(".")[0] in FORBIDDEN_ON_THE_BOX:
                    offenders.append(f"{path.relative_to(REPO)}:{lineno}: imports {module}")
    assert not offenders, "\n".join(offenders)


def test_the_scan_sees_imports_inside_functions(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    if True:\n        from exporters.dasnet import export\n")
    assert (3, "exporters.dasnet") in _imported_modules(probe)


def test_stage_packages_hold_only_their_service():
    stages = [p.parent for p in (REPO / "services").glob("*/__main__.py")]
    assert len(stages) >= 6, stages
    offline_like = []
    for stage in stages:
        for path in stage.glob("*.py"):
            if path.stem.startswith(("eval", "bench", "dataset", "kinect", "train", "export")):
                offline_like.append(str(path.relative_to(REPO)))
    assert not offline_like, (
        f"offline tools inside stage packages (move them to services/offline): {offline_like}"
    )


def _torch_blocked_env(tmp_path: Path) -> dict[str, str]:
    """An environment in which ``import torch`` fails, for this process's children."""
    blocker = tmp_path / "blocker" / "torch"
    blocker.mkdir(parents=True)
    (blocker / "__init__.py").write_text("raise ImportError('torch is not installed on the harvester box')\n")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(blocker.parent), str(REPO), env.get("PYTHONPATH", "")])
    return env


def _pomona(args: list[str], env: dict[str, str], timeout_s: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", "--log-level", "WARNING", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def _require_models() -> None:
    from services.runtime.paths import models_dir

    for name in ("dasnet.onnx", "pointnet.onnx"):
        if not (models_dir() / name).is_file():
            pytest.skip(f"{models_dir() / name} is missing")


def test_the_blocker_blocks(tmp_path):
    env = _torch_blocked_env(tmp_path)
    r = subprocess.run([sys.executable, "-c", "import torch"], env=env, capture_output=True, text=True)
    assert r.returncode != 0 and "harvester box" in r.stderr


def test_box_commands_run_without_torch(tmp_path):
    _require_models()
    import cv2

    from services.orchard_sim import SceneConfig, render_frame

    env = _torch_blocked_env(tmp_path)
    frame = render_frame(SceneConfig(n_apples=(5, 5)), seed=3)
    cv2.imwrite(str(tmp_path / "c.png"), cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "d.png"), frame.depth_mm)
    (tmp_path / "k.json").write_text(json.dumps(frame.camera.as_dict()))
    t = str(tmp_path)
    commands = {
        "infer": f"infer --color {t}/c.png --depth {t}/d.png --intrinsics {t}/k.json --out {t}/r.json",
        "eval recognition": f"eval recognition --synthetic 2 --out {t}/e.json",
        "bench recognition": f"bench recognition --runs 2 --warmup 1 --paper-dir {t}/none --out {t}/b.json",
    }
    for name, args in commands.items():
        r = _pomona(args.split(), env)
        assert r.returncode == 0, (
            f"pomona {name} failed without torch:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
        )


@pytest.mark.integration
def test_pipeline_runs_without_torch(tmp_path):
    _require_models()
    env = _torch_blocked_env(tmp_path)
    from tests.integration.conftest import free_metrics_offset, free_port

    # Free ports: the machine may run another pipeline (or an engineer's) on the defaults.
    args = [
        "up",
        "--frames",
        "5",
        "--port",
        str(free_port()),
        "--metrics-offset",
        str(free_metrics_offset(19500)),
    ]
    r = _pomona([*args, "--no-monitor", "--log-dir", str(tmp_path / "logs")], env, timeout_s=240)
    assert r.returncode == 0, (
        f"pomona up --frames 5 failed without torch:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    )


def test_the_import_contracts_hold():
    """pyproject.toml's [tool.importlinter] contracts: torch only in exporters, proto below services, the
    stages independent, and no import cycle between files or folders."""
    lint = Path(sys.executable).with_name("lint-imports")
    if not lint.exists():
        pytest.skip("import-linter is not installed (pip install -e '.[dev]')")
    r = subprocess.run([str(lint), "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]


# Files a reader can hold: no module of the box or the torch side over this many lines (split one along
# what it does, one concern a file, rather than raise this).
MAX_MODULE_LINES = 600


def long_modules(root: Path, limit: int = MAX_MODULE_LINES) -> dict[str, int]:
    """Modules under ``root``'s services/, proto/ and exporters/ longer than ``limit`` lines."""
    out = {}
    for top in ("services", "proto", "exporters"):
        for path in sorted((root / top).rglob("*.py")):
            n = len(path.read_text().splitlines())
            if n > limit:
                out[str(path.relative_to(root))] = n
    return out


def test_no_module_is_longer_than_a_reader_can_hold():
    long = long_modules(REPO)
    assert not long, f"modules over {MAX_MODULE_LINES} lines (split them along what they do): {long}"


def test_the_line_count_sees_a_long_module(tmp_path):
    (tmp_path / "services" / "x").mkdir(parents=True)
    (tmp_path / "services" / "x" / "long.py").write_text("pass\n" * (MAX_MODULE_LINES + 1))
    (tmp_path / "services" / "x" / "short.py").write_text("pass\n" * MAX_MODULE_LINES)
    assert long_modules(tmp_path) == {"services/x/long.py": MAX_MODULE_LINES + 1}


# The offline floor is rooms by concern (issue 44): a handful of single tools at its top, every folder a
# small share of the code, and exporters/ reaching it through one module.
MAX_FILES_AT_OFFLINE_TOP = 5
MAX_FOLDER_SHARE = 0.15


def folder_shares(root: Path) -> dict[str, float]:
    """Each folder under services/, proto/, exporters/: its own .py lines (not its sub-folders') over all."""
    lines: dict[str, int] = {}
    for top in ("services", "proto", "exporters"):
        for path in (root / top).rglob("*.py"):
            key = str(path.parent.relative_to(root))
            lines[key] = lines.get(key, 0) + len(path.read_text().splitlines())
    total = sum(lines.values()) or 1
    return {k: v / total for k, v in lines.items()}


def test_the_offline_floor_is_folders_by_concern():
    offline = REPO / "services" / "offline"
    top = sorted(p.name for p in offline.glob("*.py"))
    assert len(top) <= MAX_FILES_AT_OFFLINE_TOP, f"files directly in services/offline/: {top}"
    for pkg in (p for p in offline.iterdir() if p.is_dir() and p.name != "__pycache__"):
        assert (pkg / "__init__.py").is_file(), f"{pkg.relative_to(REPO)} has no __init__.py"
        prefixed = [p.name for p in pkg.glob(f"{pkg.name}_*.py")]
        assert not prefixed, f"{pkg.relative_to(REPO)}: names repeat the folder's name: {prefixed}"


def test_no_folder_holds_more_than_its_share_of_the_code():
    big = {k: round(v, 3) for k, v in folder_shares(REPO).items() if v > MAX_FOLDER_SHARE}
    assert not big, f"folders over {MAX_FOLDER_SHARE:.0%} of the code (split them by concern): {big}"


def test_the_folder_share_sees_a_big_folder(tmp_path):
    (tmp_path / "services" / "big").mkdir(parents=True)
    (tmp_path / "services" / "small").mkdir(parents=True)
    (tmp_path / "services" / "big" / "a.py").write_text("pass\n" * 90)
    (tmp_path / "services" / "small" / "b.py").write_text("pass\n" * 10)
    assert folder_shares(tmp_path) == {"services/big": 0.9, "services/small": 0.1}


def test_the_exporters_contract_names_every_part_of_the_offline_floor():
    """The contract forbids exporters/ every part of services.offline but training_api: a new part must be
    added to it, or exporters could import it unseen."""
    import tomllib

    contracts = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    (contract,) = [c for c in contracts if c["name"].startswith("exporters reach the offline floor")]
    offline = REPO / "services" / "offline"
    parts = {p.stem for p in offline.glob("*.py")} | {
        p.name for p in offline.iterdir() if (p / "__init__.py").is_file()
    }
    expected = {f"services.offline.{name}" for name in parts - {"__init__", "training_api"}}
    assert set(contract["forbidden_modules"]) == expected
