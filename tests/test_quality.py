"""The code is ruff- and mypy-clean (as STYLE.md asks), checked where CI runs."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent


@pytest.mark.parametrize("tool", [["ruff", "check", "backstep", "tuning", "tests", "bench"],
                                  pytest.param(["mypy", "backstep", "tuning"],
                                               marks=pytest.mark.slow)])
def test_static_checks_pass(tool):
    exe = shutil.which(tool[0], path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.fail(f"{tool[0]} is not installed (it is in the dev extra)")
    proc = subprocess.run([exe, *tool[1:]], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]


def test_ci_runs_the_readme_test_command_and_it_selects_every_test():
    import shlex
    import tomllib

    readme = (ROOT / "README.md").read_text().splitlines()
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()
    assert readme[0] == "```bash" and readme[2] == ci[-1]  # README line 2 is what CI runs
    assert shlex.split(ci[-1])[1:] == ["-m", "pytest", "-q", "-m", ""]  # every marker
    ini = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    addopts = shlex.split(ini["addopts"])
    # The default run (the fast loop) deselects what the markers name, strictly.
    assert "--strict-markers" in addopts
    assert addopts[addopts.index("-m") + 1] == "not slow and not codegen"
    assert {m.split(":")[0] for m in ini["markers"]} >= {"slow", "codegen"}


def test_the_slow_doctests_named_in_conftest_exist():
    import importlib

    from tests.conftest import SLOW_DOCTESTS

    # A renamed module would silently put its heavy doctest back into the fast loop.
    for name in SLOW_DOCTESTS:
        module = importlib.import_module(name)
        assert ">>>" in (module.__doc__ or ""), name
