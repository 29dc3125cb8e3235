"""safeplan_learner: learners (core, no rclpy), the policy and learner nodes, and the ``safeplan`` command.

Layout, one folder per role:

- ``algos/``: one file per algorithm; ``algos/registry.py`` holds TrainConfig, the algorithm table,
  ``resolve`` and the config/algos/*.yaml loading.
- ``learning/``: in-process learning cores (no rclpy): trainer, rollout_buffer, networks, danger_stats.
- ``recorded/``: learning and acting on recorded or streamed episodes (no rclpy): episodes,
  rollout_learner, policy_runner.
- ``nodes/``: the rclpy nodes, policy_node and learner_node.
- ``commands/``: the ``safeplan`` command: cli (the dispatcher), train, graph, replay, experiment.
- ``experiments/``: the paper's grids, runner, report, evaluation.

Old module paths (``safeplan_learner.trainer``, ``safeplan_learner.policy_runner``, ...) keep
working through :data:`MOVED`: a meta path finder serves each old name as the very same module
object as its new home (``sys.modules`` holds both names), so classes stay identical for
isinstance and pickle (old checkpoints), and ``python -m safeplan_learner.<old>`` runs the new
module. New code imports the new paths.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys

# old dotted name (below this package) -> new dotted name (below this package)
MOVED = {
    "algorithms": "algos.registry",
    "trainer": "learning.trainer",
    "buffers": "learning.rollout_buffer",
    "networks": "learning.networks",
    "danger_stats": "learning.danger_stats",
    "rollouts": "recorded.episodes",
    "learner": "recorded.rollout_learner",
    "policy_runner": "recorded.policy_runner",
    "policy_node": "nodes.policy_node",
    "learner_node": "nodes.learner_node",
    "cli": "commands.cli",
    "training": "commands.train",
    "replay_cli": "commands.replay",
    "graph": "commands.graph",
    "experiments.command": "commands.experiment",
}


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finder and loader of the old names in MOVED: importing one imports (once) and returns the new module."""

    def __init__(self, package: str, moved: dict[str, str]):
        self.targets = {f"{package}.{old}": f"{package}.{new}" for old, new in moved.items()}

    def find_spec(self, fullname, path=None, target=None):
        if fullname not in self.targets:
            return None
        return importlib.machinery.ModuleSpec(fullname, self, origin=f"alias of {self.targets[fullname]}")

    def create_module(self, spec):
        module = importlib.import_module(self.targets[spec.name])
        spec.loader_state = module.__spec__  # the import system overwrites module.__spec__ with the alias spec
        return module

    def exec_module(self, module):
        module.__spec__ = module.__spec__.loader_state  # already executed under its new name; keep its own spec

    def get_code(self, fullname):
        """For ``python -m <old name>`` (runpy): run the new module as __main__."""
        new = self.targets[fullname]
        return compile(f"import runpy\nrunpy.run_module({new!r}, run_name='__main__', alter_sys=True)\n",
                       f"<{fullname}: alias of {new}>", "exec")


# once per process, even if this package is reloaded (the class is then a new object)
if not any(type(finder).__name__ == _MovedModules.__name__ for finder in sys.meta_path):
    sys.meta_path.insert(0, _MovedModules(__name__, MOVED))
