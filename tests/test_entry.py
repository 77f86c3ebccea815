"""Issue 24 row 19: the installed ``geoworld`` script's entry point catches a Ctrl-C that
lands while the CLI is still being imported (exit 130, one line, no traceback)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: What pip's console script does (``from <module> import <func>; sys.exit(<func>())``), with
#: a Ctrl-C arriving while ``geoworld_cli.cli.app`` is imported.
SCRIPT = """
import importlib.abc, sys, tomllib
target = tomllib.load(open("pyproject.toml", "rb"))["project"]["scripts"]["geoworld"]
module, func = target.split(":")

class CtrlC(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "geoworld_cli.cli.app":
            raise KeyboardInterrupt
        return None

sys.meta_path.insert(0, CtrlC())
import importlib
entry = getattr(importlib.import_module(module), func)
sys.exit(entry())
"""


def test_ctrl_c_while_importing_the_cli_is_exit_130_one_line():
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 130, r.stderr[-3000:]
    assert r.stderr == "interrupted; rerun the same command to resume\n"
    assert "Traceback" not in r.stdout + r.stderr


def test_the_entry_module_imports_nothing_of_the_cli():
    """The script's target module must not import the CLI at module level (else the import
    happens before the handler exists)."""
    target = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    module = target["geoworld"].split(":")[0]
    code = f"import sys, {module}; print('geoworld_cli.cli.app' in sys.modules)"
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr


def test_the_sweep_and_the_entry_point_agree_on_the_parent_variable():
    from geoworld_cli.cli import sweep
    from geoworld_cli.entry import DIE_WITH_PARENT_ENV

    assert sweep.DIE_WITH_PARENT_ENV == DIE_WITH_PARENT_ENV
