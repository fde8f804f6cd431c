"""``--help`` of every ``pomona`` command prints its usage and exits 0, and every ``python -m services...``
module the README and docs/ name exists (issue 44: the offline floor moved; the commands did not)."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

from services.cli import COMMANDS, main

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("words", [w for w, _, _ in COMMANDS], ids=lambda w: " ".join(w))
def test_every_command_has_help(words, capsys):
    module = next(mod for w, mod, _ in COMMANDS if w == words)
    if module.startswith("exporters.") and importlib.util.find_spec("torch") is None:
        pytest.skip("the train extra (torch) is not installed")
    with pytest.raises(SystemExit) as exc:
        main([*words, "--help"])
    assert exc.value.code == 0
    assert "usage: pomona " + " ".join(words) in capsys.readouterr().out


def documented_modules(root: Path) -> set[str]:
    """Every ``python -m services.X`` in the README, docs/, models/, deploy/ and the modules' docstrings."""
    texts = [root / "README.md", *(root / "docs").rglob("*.md"), *(root / "models").glob("*.md")]
    texts += [p for p in (root / "deploy").rglob("*") if p.is_file() and p.suffix in (".toml", ".service", "")]
    texts += list((root / "services").rglob("*.py"))
    found = set()
    for path in texts:
        found |= set(re.findall(r"python -m (services(?:\.[a-z_0-9]+)+)", path.read_text()))
    return found


def test_every_documented_module_exists():
    modules = documented_modules(REPO)
    # the scan sees the docs' commands and the docstrings'
    assert {"services.offline.infer_demo", "services.offline.bench.trail_tap"} <= modules
    missing = sorted(m for m in modules if importlib.util.find_spec(m) is None)
    assert not missing, f"modules the docs run with python -m that do not exist: {missing}"
