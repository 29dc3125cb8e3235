"""safeplan_learner's folder layout: one folder per role, and every pre-layout module path still imports.

The old names (safeplan_learner.trainer, .policy_runner, ...) are aliases served by the finder
in safeplan_learner/__init__.py from its MOVED table: the very same module objects, so classes
compare identical and old pickles (checkpoints naming old class paths) load.
"""
import importlib
import json
import pickle
import subprocess
import sys
from pathlib import Path

import safeplan_learner
from safeplan_learner import MOVED

PACKAGE = Path(safeplan_learner.__file__).resolve().parent
SETUP = PACKAGE.parent / "setup.py"
PURE_CORE = ("algos", "learning", "recorded", "experiments")  # no rclpy, by import or by source
FOLDERS = {"algos", "learning", "recorded", "nodes", "commands", "experiments"}
# every console script of setup.py: name -> new target, and the old target it replaced
CONSOLE_SCRIPTS = {"safeplan": ("safeplan_learner.commands.cli:main", "safeplan_learner.cli:main"),
                   "policy_node": ("safeplan_learner.nodes.policy_node:main", "safeplan_learner.policy_node:main"),
                   "learner_node": ("safeplan_learner.nodes.learner_node:main", "safeplan_learner.learner_node:main")}


def test_every_old_name_imports_as_the_very_same_module():
    for old, new in MOVED.items():
        old_module = importlib.import_module(f"safeplan_learner.{old}")
        new_module = importlib.import_module(f"safeplan_learner.{new}")
        assert old_module is new_module, old
        assert sys.modules[f"safeplan_learner.{old}"] is new_module
        assert new_module.__name__ == new_module.__spec__.name == f"safeplan_learner.{new}"  # its own spec kept
        assert Path(new_module.__file__).is_file()
        parent, _, child = f"safeplan_learner.{old}".rpartition(".")
        assert getattr(sys.modules[parent], child) is new_module  # `import safeplan_learner.trainer` binds it too


def test_old_from_imports_give_identical_classes_and_old_pickles_load():
    from safeplan_learner.algorithms import TrainConfig, resolve
    from safeplan_learner.algos.registry import TrainConfig as NewTrainConfig
    from safeplan_learner.learner import RolloutLearner
    from safeplan_learner.policy_runner import PolicyRunner
    from safeplan_learner.recorded.policy_runner import PolicyRunner as NewPolicyRunner
    from safeplan_learner.recorded.rollout_learner import RolloutLearner as NewRolloutLearner
    from safeplan_learner.trainer import Trainer
    from safeplan_learner.learning.trainer import Trainer as NewTrainer
    from safeplan_learner.experiments.command import run_experiment
    from safeplan_learner.commands.experiment import run_experiment as new_run_experiment
    assert (TrainConfig, RolloutLearner, PolicyRunner, Trainer, run_experiment) == (
        NewTrainConfig, NewRolloutLearner, NewPolicyRunner, NewTrainer, new_run_experiment)
    config = resolve("ppo_buffer").train
    assert isinstance(config, NewTrainConfig)
    # a checkpoint written before the move names the class by its old path
    old_pickle = pickle.dumps(config, protocol=2).replace(b"safeplan_learner.algos.registry", b"safeplan_learner.algorithms")
    assert b"safeplan_learner.algorithms" in old_pickle
    assert pickle.loads(old_pickle) == config and type(pickle.loads(old_pickle)) is NewTrainConfig


def test_console_scripts_point_at_the_new_modules_and_the_old_targets_still_resolve():
    setup = SETUP.read_text()
    for name, (new, old) in CONSOLE_SCRIPTS.items():
        assert f'"{name} = {new}"' in setup, name
        for target in (new, old):
            module, _, function = target.partition(":")
            assert callable(getattr(importlib.import_module(module), function)), target
        assert getattr(importlib.import_module(old.partition(":")[0]), "main") is \
            getattr(importlib.import_module(new.partition(":")[0]), "main")


def test_python_dash_m_runs_the_old_and_the_new_cli():
    for module in ("safeplan_learner.commands.cli", "safeplan_learner.cli"):
        result = subprocess.run([sys.executable, "-m", module, "trian"], capture_output=True, text=True, timeout=120)
        assert result.returncode == 2, (module, result.stderr)
        assert result.stderr.strip().startswith("safeplan: unknown command 'trian'"), (module, result.stderr)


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


def test_old_names_do_not_shadow_new_ones_and_point_at_real_modules():
    new_top = {new.split(".")[0] for new in MOVED.values()}
    assert new_top <= FOLDERS
    for old, new in MOVED.items():
        assert old.split(".")[0] not in FOLDERS or old.startswith("experiments."), old
        assert (PACKAGE / f"{new.replace('.', '/')}.py").is_file(), new
        assert not (PACKAGE / f"{old.replace('.', '/')}.py").exists(), old  # no shim files
