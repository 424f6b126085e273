"""The code is ruff- and mypy-clean (as STYLE.md asks), checked where CI runs."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent


@pytest.mark.parametrize("tool", [["ruff", "check", "backstep", "tuning", "tests", "bench"],
                                  ["mypy", "backstep", "tuning"]])
def test_static_checks_pass(tool):
    exe = shutil.which(tool[0], path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.fail(f"{tool[0]} is not installed (it is in the dev extra)")
    proc = subprocess.run([exe, *tool[1:]], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
