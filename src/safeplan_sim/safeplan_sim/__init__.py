"""safeplan_sim: the paper's six MuJoCo safety tasks (no rclpy here).

Importing this package registers safeplan/GoalNav-v0, PushNav-v0, SurvivalNav-v0,
FetchPushNoTopple-v0, PenNoFall-v0 and EggNoCrush-v0. ``make_task("goal_nav")`` also
applies config/tasks/goal_nav.yaml. Every task reports info["cost"] in [0, 1],
info["failure"] (terminates) and info["feature"] (the safety feature b(s)).
"""
import os

try:
    import mujoco  # noqa: F401  (imports the MUJOCO_GL backend eagerly)
except (ImportError, AttributeError, OSError) as _error:
    if os.environ.get("MUJOCO_GL"):
        raise ImportError(f"mujoco cannot load the MUJOCO_GL={os.environ['MUJOCO_GL']} backend "
                          f"({type(_error).__name__}); install it (egl: libegl1, osmesa: libosmesa6) or unset MUJOCO_GL") from None
    raise

from .registry import NAVIGATION, TASKS, make_task, register_tasks, short_name, task_parameters

register_tasks()

__all__ = ["NAVIGATION", "TASKS", "make_task", "register_tasks", "short_name", "task_parameters"]
