"""safeplan_learner's folder layout: one folder per role, and no alias of a pre-layout module path left.

A pre-1.0 project with no outside users renames and updates its callers: the old names
(safeplan_learner.trainer, .policy_runner, ...) no longer import.
"""
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

import safeplan_learner

PACKAGE = Path(safeplan_learner.__file__).resolve().parent
SETUP = PACKAGE.parent / "setup.py"
PURE_CORE = ("algos", "learning", "recorded", "experiments")  # no rclpy, by import or by source
FOLDERS = {"algos", "learning", "recorded", "nodes", "commands", "experiments"}
# every console script of setup.py: name -> its target
CONSOLE_SCRIPTS = {"safeplan": "safeplan_learner.commands.cli:main", "policy_node": "safeplan_learner.nodes.policy_node:main",
                   "learner_node": "safeplan_learner.nodes.learner_node:main"}
# the names the removed alias table served (pre-layout module paths)
OLD_NAMES = ("algorithms", "trainer", "buffers", "networks", "danger_stats", "rollouts", "learner", "policy_runner",
             "policy_node", "learner_node", "cli", "training", "replay_cli", "graph", "experiments.command")


@pytest.mark.parametrize("old", OLD_NAMES)
def test_no_pre_layout_name_imports_any_more(old):
    assert not any(type(finder).__name__ == "_MovedModules" for finder in sys.meta_path)
    assert not hasattr(safeplan_learner, "MOVED")
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(f"safeplan_learner.{old}")


def test_console_scripts_point_at_the_role_folders():
    setup = SETUP.read_text()
    for name, target in CONSOLE_SCRIPTS.items():
        assert f'"{name} = {target}"' in setup, name
        module, _, function = target.partition(":")
        assert callable(getattr(importlib.import_module(module), function)), target


def test_python_dash_m_runs_the_cli():
    result = subprocess.run([sys.executable, "-m", "safeplan_learner.commands.cli", "trian"], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().startswith("safeplan: unknown command 'trian'"), result.stderr


def test_pure_core_folders_never_import_rclpy():
    modules = sorted(f"safeplan_learner.{'.'.join(path.relative_to(PACKAGE).with_suffix('').parts)}"
                     for folder in PURE_CORE for path in (PACKAGE / folder).rglob("*.py"))
    modules = [m.removesuffix(".__init__") for m in modules]
    assert len(modules) > len(PURE_CORE)
    code = (f"import importlib, json, sys; [importlib.import_module(m) for m in {modules!r}]; "
            "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] == 'rclpy')))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1]) == []
    for folder in PURE_CORE:  # and no rclpy import hides in a function body either
        for path in (PACKAGE / folder).rglob("*.py"):
            source = path.read_text()
            assert "import rclpy" not in source and "from rclpy" not in source, path


def test_the_package_top_level_holds_only_init_and_folders():
    entries = {p.name for p in PACKAGE.iterdir() if p.name != "__pycache__"}
    assert {e for e in entries if (PACKAGE / e).is_file()} == {"__init__.py"}
    assert {e for e in entries if (PACKAGE / e).is_dir()} == FOLDERS
    for folder in FOLDERS:
        assert (PACKAGE / folder / "__init__.py").is_file(), folder


def test_no_shim_file_is_left_for_an_old_name():
    for old in OLD_NAMES:
        assert not (PACKAGE / f"{old.replace('.', '/')}.py").exists(), old
