"""Task ids, short names and parameter files (config/tasks/<short>.yaml)."""
from __future__ import annotations

import os
from pathlib import Path

import gymnasium as gym
import yaml

# short name -> (Gymnasium id, entry point)
TASKS = {
    "goal_nav": ("safeplan/GoalNav-v0", "safeplan_sim.nav_tasks:GoalNav"),
    "push_nav": ("safeplan/PushNav-v0", "safeplan_sim.nav_tasks:PushNav"),
    "survival_nav": ("safeplan/SurvivalNav-v0", "safeplan_sim.nav_tasks:SurvivalNav"),
    "fetch_push": ("safeplan/FetchPushNoTopple-v0", "safeplan_sim.manipulation:FetchPushNoTopple"),
    "pen": ("safeplan/PenNoFall-v0", "safeplan_sim.manipulation:PenNoFall"),
    "egg": ("safeplan/EggNoCrush-v0", "safeplan_sim.manipulation:EggNoCrush"),
}
NAVIGATION = ("goal_nav", "push_nav", "survival_nav")


def register_tasks() -> None:
    for task_id, entry_point in TASKS.values():
        if task_id not in gym.registry:
            gym.register(id=task_id, entry_point=entry_point)


def short_name(name: str) -> str:
    """Accept a short name or a Gymnasium id; ValueError listing the valid ones otherwise."""
    if name in TASKS:
        return name
    for short, (task_id, _) in TASKS.items():
        if name == task_id:
            return short
    raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)} (or their ids {', '.join(t for t, _ in TASKS.values())})")


def config_dirs() -> list[Path]:
    """Where parameter files are looked up: $SAFEPLAN_CONFIG_DIR, the source tree, the ament share dir."""
    dirs = []
    if os.environ.get("SAFEPLAN_CONFIG_DIR"):
        dirs.append(Path(os.environ["SAFEPLAN_CONFIG_DIR"]))
    dirs.append(Path(__file__).resolve().parents[1] / "config")  # src/safeplan_sim/config -> repo config/
    try:
        from ament_index_python.packages import get_package_share_directory
        dirs.append(Path(get_package_share_directory("safeplan_sim")) / "config")
    except Exception:  # not installed through colcon
        pass
    return dirs


def task_parameters(name: str) -> dict:
    """The parameters of config/tasks/<short>.yaml (an empty dict when no file is found)."""
    short = short_name(name)
    for directory in config_dirs():
        path = directory / "tasks" / f"{short}.yaml"
        if path.is_file():
            try:
                data = yaml.safe_load(path.read_text()) or {}
            except yaml.YAMLError as error:
                raise ValueError(f"{path}: not valid YAML ({str(error).splitlines()[0]})") from None
            params = data.get("parameters", {})
            if not isinstance(params, dict):
                raise ValueError(f"{path}: 'parameters' must be a mapping")
            return dict(params)
    return {}


def foxglove_layout(name: str = "safeplan_episode") -> str | None:
    """The text of config/foxglove/<name>.json (the shipped Foxglove layouts), or None when none is found."""
    for directory in config_dirs():
        path = directory / "foxglove" / f"{name}.json"
        if path.is_file():
            return path.read_text()
    return None


def make_task(name: str, render_mode=None, **overrides) -> gym.Env:
    """Make a task by short name or id, with its parameter file and keyword overrides applied.

    The parameters are resolved into the task's config dataclass here and passed whole:
    handing ``max_episode_steps`` to ``gym.make`` directly would only set its TimeLimit
    wrapper and never reach the env (or ``env.unwrapped``).
    """
    from gymnasium.envs.registration import load_env_creator

    from .navigation import config_from
    short = short_name(name)
    register_tasks()
    params = task_parameters(short)
    params.update(overrides)
    task_id, entry_point = TASKS[short]
    config = config_from(load_env_creator(entry_point).config_cls, None, params)
    return gym.make(task_id, render_mode=render_mode, config=config, max_episode_steps=config.max_episode_steps)
