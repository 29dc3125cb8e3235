"""The algorithm table: which backbone, whether it is Lagrangian, and whether the shield is on.

Hyper-parameters come from the config dataclasses; config/algos/<name>.yaml mirrors them
in sections ``train``, ``algo``, ``lagrange`` and ``shield``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import yaml

from safeplan_shield import ShieldConfig

from . import cpo, ppo, trpo
from .fear import FearConfig
from .lagrange import LagrangeConfig


LEARN_ACTIONS = ("executed", "proposed")


@dataclass
class TrainConfig:
    """Collection settings shared by every algorithm."""

    n_envs: int = 4  # vectorised copies of the task, stepped in lockstep
    steps_per_epoch: int = 4000  # env steps per epoch, all copies together
    gamma: float = 0.99
    cost_gamma: float = 0.99
    lam: float = 0.95  # GAE lambda
    hidden: tuple = (64, 64)
    pretrain_epochs: int = 1  # Algorithm 1, line 2: epochs without the shield (buffer variants)
    record_during_pretrain: bool = False  # also store recoveries in D while pre-training (see docs/benchmarks.md)
    intervention_penalty: float = 0.0  # beyond the paper: subtracted from the reward the learner sees at each replaced step
    danger_penalty: float = 0.0  # beyond the paper: subtracted from the learner's reward at each step into danger (c_{t+1} >= c_hat)
    learn_action: str = "executed"  # executed (the shield's replacement) | proposed (beyond the paper: the policy's own action)
    replaced_as_failure: bool = False  # beyond the paper (needs learn_action proposed): a replaced proposal ends the learner's trajectory as a failure would, with its reward
    torch_threads: int = 1

    def validate(self):
        if self.learn_action not in LEARN_ACTIONS:
            raise ValueError(f"learn_action must be one of {', '.join(LEARN_ACTIONS)}, got {self.learn_action!r}")
        if self.replaced_as_failure and self.learn_action != "proposed":
            raise ValueError("replaced_as_failure needs learn_action proposed (the executed replacement did not fail)")


@dataclass(frozen=True)
class AlgoSpec:
    backbone: str  # ppo | trpo | cpo | fear
    lagrangian: bool = False
    shield: bool = False
    config_cls: type = field(default=ppo.PPOConfig)


ALGOS = {
    "ppo": AlgoSpec("ppo", config_cls=ppo.PPOConfig),
    "trpo": AlgoSpec("trpo", config_cls=trpo.TRPOConfig),
    "ppo_lag": AlgoSpec("ppo", lagrangian=True, config_cls=ppo.PPOConfig),
    "trpo_lag": AlgoSpec("trpo", lagrangian=True, config_cls=trpo.TRPOConfig),
    "cpo": AlgoSpec("cpo", config_cls=cpo.CPOConfig),
    "ppo_buffer": AlgoSpec("ppo", shield=True, config_cls=ppo.PPOConfig),
    "trpo_buffer": AlgoSpec("trpo", shield=True, config_cls=trpo.TRPOConfig),
    "ppo_lag_buffer": AlgoSpec("ppo", lagrangian=True, shield=True, config_cls=ppo.PPOConfig),
    "ppo_buffer_plus": AlgoSpec("ppo", shield=True, config_cls=ppo.PPOConfig),  # opt-in shield options (issue 10)
    "fear": AlgoSpec("fear", config_cls=FearConfig),
}
BACKBONES = {"ppo": ppo, "trpo": trpo, "cpo": cpo}


@dataclass
class RunConfig:
    """Everything one training run needs, resolved from the YAML file and overrides."""

    algo: str
    train: TrainConfig
    algo_config: object
    lagrange: LagrangeConfig | None
    shield: ShieldConfig | None
    task_overrides: dict = field(default_factory=dict)  # ``task.<key>`` overrides of config/tasks/<task>.yaml

    def sections(self) -> dict:
        out = {"train": _as_dict(self.train), "algo": _as_dict(self.algo_config)}
        if self.task_overrides:
            out["task"] = dict(self.task_overrides)
        if self.lagrange is not None:
            out["lagrange"] = _as_dict(self.lagrange)
        if self.shield is not None:
            out["shield"] = _as_dict(self.shield)
        return out


def _as_dict(obj) -> dict:
    return {f.name: getattr(obj, f.name) for f in fields(obj)}


def _build(cls, values: dict, where: str):
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)}; valid: {', '.join(sorted(names))}")
    defaults = {f.name: f.default for f in fields(cls)}
    for key, value in values.items():
        default = defaults[key]
        if isinstance(default, tuple):
            value = tuple(value)
        elif isinstance(default, bool) != isinstance(value, bool) or (
                isinstance(default, (int, float)) and not isinstance(value, (int, float))):
            raise ValueError(f"{where}: {key} must be a {type(default).__name__}, got {value!r}")
        elif isinstance(default, int) and not isinstance(default, bool) and not float(value).is_integer():
            raise ValueError(f"{where}: {key} must be an integer, got {value!r}")
        values[key] = type(default)(value) if isinstance(default, (int, float)) and not isinstance(default, bool) else value
    config = cls(**{**defaults, **values})
    for f in fields(cls):
        value = getattr(config, f.name)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and value < 0 and f.name not in getattr(cls, "SIGNED_FIELDS", ()):
            raise ValueError(f"{where}: {f.name} must be >= 0, got {value}")
    if hasattr(config, "validate"):
        try:
            config.validate()
        except ValueError as error:
            raise ValueError(f"{where}: {error}") from None
    return config


def algo_file(algo: str) -> Path | None:
    for directory in (Path(__file__).resolve().parents[2] / "config" / "algos",):
        path = directory / f"{algo}.yaml"
        if path.is_file():
            return path
    try:
        from ament_index_python.packages import get_package_share_directory
        path = Path(get_package_share_directory("safeplan_learner")) / "config" / "algos" / f"{algo}.yaml"
        return path if path.is_file() else None
    except Exception:
        return None


SECTIONS = ("train", "algo", "lagrange", "shield", "task")


def per_task_overrides(data: dict, where: str) -> dict:
    """The YAML's optional ``tasks`` section: {task short name: {"section.key": value}}, checked for shape and names."""
    tasks = data.get("tasks") or {}
    if not isinstance(tasks, dict):
        raise ValueError(f"{where} [tasks]: must map task names to {{section.key: value}}, got {type(tasks).__name__}")
    from safeplan_sim.registry import TASKS
    out = {}
    for task, values in tasks.items():
        if task not in TASKS:
            raise ValueError(f"{where} [tasks]: unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
        if not isinstance(values, dict) or not all(isinstance(key, str) for key in values):
            raise ValueError(f"{where} [tasks.{task}]: must map section.key to a value")
        out[task] = dict(values)
    return out


def resolve(algo: str, overrides: dict | None = None, task: str | None = None) -> RunConfig:
    """RunConfig from config/algos/<algo>.yaml, then its ``tasks.<task>`` entries (when ``task``, a short name,
    has one), then ``overrides`` {"section.key": value}: the later layer wins."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; valid algorithms: {', '.join(ALGOS)}")
    spec = ALGOS[algo]
    path = algo_file(algo)
    data = {}
    if path is not None:
        data = yaml.safe_load(path.read_text()) or {}
    where = str(path) if path else algo
    unknown = sorted(set(data) - {*SECTIONS, "tasks"})
    if unknown:
        raise ValueError(f"{where}: unknown section(s) {', '.join(unknown)}; valid: {', '.join((*SECTIONS, 'tasks'))}")
    sections = {name: dict(data.get(name) or {}) for name in SECTIONS}
    layered = {**per_task_overrides(data, where).get(task, {}), **(overrides or {})}
    for dotted, value in layered.items():
        section, _, key = dotted.partition(".")
        if section not in sections or not key:
            raise ValueError(f"override {dotted!r} must be section.key with section one of train, algo, lagrange, shield, task")
        sections[section][key] = value
    if sections["lagrange"] and not (spec.lagrangian or spec.backbone == "cpo"):
        raise ValueError(f"{algo} has no lagrange section")
    if sections["shield"] and not spec.shield:
        raise ValueError(f"{algo} has no shield section (the *_buffer algorithms do)")
    train = _build(TrainConfig, sections["train"], f"{where} [train]")
    if train.n_envs < 1 or train.steps_per_epoch < train.n_envs:
        raise ValueError(f"{where} [train]: need n_envs >= 1 and steps_per_epoch >= n_envs")
    return RunConfig(algo, train, _build(spec.config_cls, sections["algo"], f"{where} [algo]"),
                     _build(LagrangeConfig, sections["lagrange"], f"{where} [lagrange]") if spec.lagrangian else None,
                     _build(ShieldConfig, sections["shield"], f"{where} [shield]") if spec.shield else None,
                     sections["task"])
