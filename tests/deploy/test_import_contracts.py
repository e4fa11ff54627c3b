"""The import contracts of pyproject.toml (``[tool.importlinter]``, which CI runs as ``make lint``)
break on what they forbid: each case adds one forbidden import to a copy of the packages. That the
tree itself keeps them is ``make lint``'s part."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from deploy_helpers import REPO

PACKAGES = ("particlepose", "server", "model", "client")

# name: (files added to the copy, or appended to where they exist; what lint-imports must report)
CASES = {
    "a layer imports the one above it": (
        {"model/data/_probe.py": "import model.inference\n"}, "model.data is not allowed to import model.inference"),
    "the model imports the service": (
        {"model/network/_probe.py": "import server.settings\n"}, "model.network is not allowed to import server"),
    "the service imports the command line": (
        {"server/_probe.py": "import particlepose.commands\n"}, "server is not allowed to import particlepose"),
    "vn imports se3": ({"model/vn.py": "import model.se3\n"}, "model.vn is not allowed to import model.se3"),
    "the client imports torch": ({"client/_probe.py": "import torch\n"}, "client is not allowed to import torch"),
    "the client imports the model": (
        {"client/_probe.py": "from model.se3 import so3_exp\n"}, "client is not allowed to import model"),
    "two modules of the service import each other": (
        {"server/_probe_a.py": "import server._probe_b\n", "server/_probe_b.py": "import server._probe_a\n"},
        "No cycles are allowed in server"),
}


def lint_imports(tree: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` with the repository's contracts, on the packages in ``tree``."""
    # import-linter is in requirements.lock: a missing command is a broken install, not a skip.
    binary = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")
    assert binary, "lint-imports not found: install requirements.lock (import-linter)"
    return subprocess.run([binary, "--config", str(REPO / "pyproject.toml"), "--no-cache", "--no-logo"], cwd=tree,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("case", CASES)
def test_a_forbidden_import_breaks_its_contract(case, tmp_path):
    added, report = CASES[case]
    for package in PACKAGES:
        shutil.copytree(REPO / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    for path, line in added.items():
        with open(tmp_path / path, "a") as f:
            f.write(line)
    run = lint_imports(tmp_path)
    assert run.returncode == 1, run.stdout + run.stderr
    assert report in run.stdout, run.stdout
