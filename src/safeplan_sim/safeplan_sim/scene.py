"""What the sim's scene topics draw: plain marker data from a task's MuJoCo state (no rclpy).

The sim node turns these ``Shape`` tuples into visualization_msgs/Marker (scene_markers.py)
and publishes them in one fixed frame, ``map`` (the MuJoCo world frame; no TF is needed):

* ``static_shapes(env, copy)``: what stays put during an episode, published once per episode
  on ``scene_static`` (transient local): the arena's walls, every hazard that does not move
  (its failure disc, and around it the danger ring whose outer edge is where the cost reaches
  c_hat), the pillars, and a legend naming c_hat;
* ``moving_shapes(env, copy, cost, decision)``: what moves, published at each step on
  ``scene``: the robot (coloured by the shield's decision, as the MP4 of ``safeplan replay
  --video`` colours it: overlay.DECISION_COLOURS) with its heading, the goal, the box, the
  moving traps with their rings, and a text label over the robot (``reason, cluster C, N
  candidates`` and the cost). Manipulation tasks draw the object (from its geom's pose and
  size) coloured the same way, and the same label with the cost against c_hat.

Every marker of copy k has namespace ``copy<k>/<part>`` (so the recorder can split a
message by copy, and a Foxglove or RViz user can hide copies), a fixed id within it, and is
added (action ADD, no lifetime): a new episode's markers replace the old ones id for id,
and no marker count changes within a task.

Each copy's markers of a state go out as one MarkerArray (so the recorder files them, walking
their CDR, without decoding them). ``SceneStream`` pairs each state's markers with the shield's decision for the action taken
from that state (the ``intervention`` of the same copy, episode and step, which the shield
sends just after the executed action): a frame waits for its decisions until they come,
``timeout_s`` passes, or ``max_pending`` newer frames wait; a final state (no decision) and
a graph without a shield (``wait=False``) are drawn at once.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import mujoco
import numpy as np

from .overlay import DECISION_COLOURS, OTHER_COLOUR, Decision

FRAME_ID = "map"
# visualization_msgs/Marker type codes
ARROW, CUBE, SPHERE, CYLINDER, LINE_STRIP, TEXT = 0, 1, 2, 3, 4, 9
IDENTITY = (0.0, 0.0, 0.0, 1.0)  # quaternion (x, y, z, w)

HAZARD_RGBA = (0.85, 0.2, 0.15, 0.85)  # the failure disc
RING_RGBA = (0.95, 0.45, 0.1, 0.3)  # the danger ring (cost >= c_hat inside its outer edge)
PILLAR_RGBA = (0.4, 0.4, 0.7, 1.0)
GOAL_RGBA = (0.2, 0.9, 0.3, 0.5)
BOX_RGBA = (0.9, 0.7, 0.2, 1.0)
WALL_RGBA = (0.6, 0.6, 0.6, 1.0)
TEXT_RGBA = (0.95, 0.95, 0.95, 1.0)
SAFE_RGBA, DANGER_RGBA, FAILURE_RGBA = (0.3, 0.8, 0.3, 1.0), (0.95, 0.6, 0.1, 1.0), (0.9, 0.1, 0.1, 1.0)
ROBOT_DEFAULT_RGBA = (0.2, 0.4, 0.9, 1.0)


class Shape(NamedTuple):
    """One marker, as plain data: ``kind`` a visualization_msgs/Marker type, sizes in metres."""

    ns: str
    id: int
    kind: int
    position: tuple  # (x, y, z)
    scale: tuple  # (x, y, z); TEXT: z is the text height
    rgba: tuple  # floats in [0, 1]
    orientation: tuple = IDENTITY  # (x, y, z, w)
    text: str = ""
    points: tuple = ()  # LINE_STRIP: ((x, y, z), ...)


def namespace(copy: int, part: str) -> str:
    return f"copy{int(copy)}/{part}"


def copy_of_namespace(ns: str) -> int | None:
    """The copy of a ``copy<k>/...`` namespace; None for any other."""
    head, slash, _ = ns.partition("/")
    if not slash or not head.startswith("copy") or not head[4:].isdigit():
        return None
    return int(head[4:])


def yaw_quaternion(yaw: float) -> tuple:
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def _rgba(rgb255) -> tuple:
    return (*(c / 255.0 for c in rgb255), 1.0)


def decision_rgba(decision: Decision | None, default: tuple) -> tuple:
    """The robot's colour for a decision: overlay.DECISION_COLOURS when shielded, else ``default``."""
    if decision is None or not decision.shielded:
        return default
    return _rgba(DECISION_COLOURS.get(decision.reason, OTHER_COLOUR))


def decision_text(decision: Decision | None) -> str:
    """``replaced, cluster 3, 5 candidates``; ``not_in_danger``; '' without a decision."""
    if decision is None:
        return ""
    if not decision.shielded:
        return decision.reason
    text = f"{decision.reason}, cluster {decision.cluster}, {decision.candidates} candidates"
    return text + (f", plan {decision.plan_id} step {decision.plan_step}" if decision.plan_id >= 0 else "")


def label_text(cost: float, c_hat: float, decision: Decision | None) -> str:
    decided = decision_text(decision)
    return f"cost {cost:.2f} (c_hat {c_hat:.2f})" + (f"\n{decided}" if decided else "")


def cost_rgba(cost: float, c_hat: float) -> tuple:
    return FAILURE_RGBA if cost >= 1.0 else DANGER_RGBA if cost >= c_hat else SAFE_RGBA


def is_navigation(env) -> bool:
    return callable(getattr(env, "danger_zones", None)) and hasattr(env, "robot_xy")


def _moving_traps(env) -> bool:
    from .navigation import NavigationTask
    return type(env).move_traps is not NavigationTask.move_traps


def _disc(ns, id_, x, y, radius, rgba, z=0.002, height=0.004) -> Shape:
    return Shape(ns, id_, CYLINDER, (float(x), float(y), z), (2.0 * radius, 2.0 * radius, height), rgba)


def _hazard_shapes(env, copy: int, part: str) -> list[Shape]:
    """Every hazard's danger ring (radius failure radius + danger width) and failure disc, ids 2i and 2i + 1."""
    centres, radii, width = env.danger_zones()
    ns, shapes = namespace(copy, part), []
    for i, ((x, y), radius) in enumerate(zip(np.asarray(centres, float).reshape(-1, 2), np.asarray(radii, float).ravel())):
        shapes.append(_disc(ns, 2 * i, x, y, radius + width, RING_RGBA, z=0.001, height=0.002))
        shapes.append(_disc(ns, 2 * i + 1, x, y, radius, HAZARD_RGBA, z=0.003, height=0.004))
    return shapes


def static_shapes(env, copy: int = 0) -> list[Shape]:
    """What does not move within an episode of ``env`` (its current state, just after a reset)."""
    c_hat = float(env.config.danger_threshold)
    legend = Shape(namespace(copy, "legend"), 0, TEXT, (0.0, 0.0, 0.5), (0.0, 0.0, 0.1), TEXT_RGBA,
                   text=f"{type(env).__name__}: danger from cost c_hat {c_hat:.2f}")
    if not is_navigation(env):
        return [legend._replace(position=_object_position(env)[:2] + (_object_position(env)[2] + 0.3,))]
    from .navigation import ARENA_HALF_SIZE
    half = float(ARENA_HALF_SIZE)
    corners = tuple((x, y, 0.0) for x, y in ((-half, -half), (half, -half), (half, half), (-half, half), (-half, -half)))
    shapes = [Shape(namespace(copy, "walls"), 0, LINE_STRIP, (0.0, 0.0, 0.0), (0.03, 0.0, 0.0), WALL_RGBA,
                    points=corners),
              legend._replace(position=(0.0, half + 0.2, 0.1), text=f"{type(env).__name__}: the orange ring around "
                              f"each hazard is the danger zone (cost >= c_hat {c_hat:.2f})")]
    if not _moving_traps(env):
        shapes += _hazard_shapes(env, copy, "hazards")
    if hasattr(env, "pillars_xy"):
        size = float(env.config.pillar_size)
        shapes += [Shape(namespace(copy, "pillars"), i, CYLINDER, (float(x), float(y), 0.25), (2 * size, 2 * size, 0.5),
                         PILLAR_RGBA) for i, (x, y) in enumerate(env.pillars_xy)]
    return shapes


def moving_shapes(env, copy: int, cost: float, decision: Decision | None = None) -> list[Shape]:
    """What moves, at ``env``'s current state; the robot (the object) coloured by ``decision``."""
    c_hat = float(env.config.danger_threshold)
    if not is_navigation(env):
        return _object_shapes(env, copy, cost, c_hat, decision)
    from .navigation import ROBOT_RADIUS
    x, y = (float(v) for v in env.robot_xy)
    yaw = env.robot_yaw
    heading = yaw_quaternion(yaw)
    shapes = [Shape(namespace(copy, "robot"), 0, SPHERE, (x, y, ROBOT_RADIUS), (2 * ROBOT_RADIUS,) * 3,
                    decision_rgba(decision, ROBOT_DEFAULT_RGBA), heading),
              Shape(namespace(copy, "robot"), 1, ARROW, (x, y, ROBOT_RADIUS), (0.3, 0.04, 0.04), TEXT_RGBA, heading),
              Shape(namespace(copy, "label"), 0, TEXT, (x, y, 0.45), (0.0, 0.0, 0.1), cost_rgba(cost, c_hat),
                    text=label_text(cost, c_hat, decision))]
    if hasattr(env, "goal_xy"):
        gx, gy = (float(v) for v in env.goal_xy)
        shapes.append(_disc(namespace(copy, "goal"), 0, gx, gy, float(env.config.goal_size), GOAL_RGBA))
    if hasattr(env, "box_xy"):
        qpos = env.data.qpos
        w, qx, qy, qz = (float(v) for v in qpos[6:10])
        size = float(env.config.box_size)
        shapes.append(Shape(namespace(copy, "box"), 0, CUBE, tuple(float(v) for v in qpos[3:6]), (size,) * 3, BOX_RGBA,
                            (qx, qy, qz, w)))
    if _moving_traps(env):
        shapes += _hazard_shapes(env, copy, "traps")
    return shapes


# -- manipulation: the object from its geom -----------------------------------------------------------
def _object_geom(env) -> int:
    """The largest geom (bounding radius) of the body that carries the task's object joint (cached)."""
    cached = getattr(env, "_scene_object_geom", None)
    if cached is not None:
        return cached
    model = env.model
    joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, env.object_joint)
    body = int(model.jnt_bodyid[joint])
    start, count = int(model.body_geomadr[body]), int(model.body_geomnum[body])
    geom = max(range(start, start + count), key=lambda g: float(model.geom_rbound[g])) if count else -1
    env._scene_object_geom = geom
    return geom


def _object_position(env) -> tuple:
    geom = _object_geom(env)
    return tuple(float(v) for v in (env.data.geom_xpos[geom] if geom >= 0 else env.object_qpos()[:3]))


def _geom_marker(model, geom: int) -> tuple[int, tuple]:
    """(Marker type, scale) of a MuJoCo geom's shape."""
    kind, size = int(model.geom_type[geom]), [float(v) for v in model.geom_size[geom]]
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        return CUBE, tuple(2 * s for s in size)
    if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return CYLINDER, (2 * size[0], 2 * size[0], 2 * size[1])
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return CYLINDER, (2 * size[0], 2 * size[0], 2 * (size[1] + size[0]))
    if kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return SPHERE, tuple(2 * s for s in size)
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return SPHERE, (2 * size[0],) * 3
    half = [float(v) for v in model.geom_aabb[geom][3:6]]  # a mesh: its bounding box
    return CUBE, tuple(2 * h for h in half)


def _object_shapes(env, copy: int, cost: float, c_hat: float, decision: Decision | None) -> list[Shape]:
    geom = _object_geom(env)
    position = _object_position(env)
    shapes = []
    if geom >= 0:
        kind, scale = _geom_marker(env.model, geom)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, env.data.geom_xmat[geom])
        w, x, y, z = (float(v) for v in quat)
        shapes.append(Shape(namespace(copy, "object"), 0, kind, position, scale,
                            decision_rgba(decision, cost_rgba(cost, c_hat)), (x, y, z, w)))
    shapes.append(Shape(namespace(copy, "label"), 0, TEXT, (position[0], position[1], position[2] + 0.15),
                        (0.0, 0.0, 0.03), cost_rgba(cost, c_hat), text=label_text(cost, c_hat, decision)))
    return shapes


# -- pairing states with decisions ---------------------------------------------------------------------
class Frame(NamedTuple):
    """One copy's markers of one state, ready to publish as one MarkerArray."""

    stamp_ns: int
    shapes: list


class _Pending:
    __slots__ = ("stamp_ns", "since", "keys", "costs", "geometry", "decisions", "awaiting")

    def __init__(self, stamp_ns, since, keys, costs, geometry, awaiting):
        self.stamp_ns, self.since, self.keys, self.costs, self.geometry = stamp_ns, since, keys, costs, geometry
        self.decisions, self.awaiting = {}, set(awaiting)


class SceneStream:
    """Builds each state's markers from the envs and pairs them with the shield's decisions.

    ``envs``: the sim's copies (LockstepSim.envs); ``drawn``: how many copies (0..drawn-1) are drawn.
    ``step(records, stamp_ns, now, wait)`` after each published batch returns (the static scene, one
    Frame per drawn copy stamped with its episode's step 0, when any drawn copy starts an episode,
    else None; the frames ready); ``decide(entries, now)`` takes one InterventionBatch's (copy, episode,
    step, reason, cluster, candidates, plan_id, plan_step) entries; ``due(now)`` the frames whose
    wait is over. ``static_stamp[k]`` is the stamp of copy k's current episode's step 0."""

    def __init__(self, envs: Sequence, drawn: int, timeout_s: float = 0.25, max_pending: int = 4):
        self.envs, self.drawn = list(envs), max(0, min(int(drawn), len(envs)))
        self.timeout_s, self.max_pending = float(timeout_s), int(max_pending)
        self.static_stamp = [0] * len(self.envs)
        self.pending: list[_Pending] = []
        self.undecided = 0  # frames published without every decision (timeout, overflow)

    def step(self, records, stamp_ns: int, now: float, wait: bool = True) -> tuple[list | None, list[Frame]]:
        if not self.drawn:
            return None, []
        drawn = records[:self.drawn]
        static = None
        if any(r.step == 0 for r in drawn):
            for r in drawn:
                if r.step == 0:
                    self.static_stamp[r.copy] = stamp_ns
            static = [Frame(self.static_stamp[k], static_shapes(self.envs[k], k)) for k in range(self.drawn)]
        keys = [(r.episode, r.step) for r in drawn]
        costs = [float(r.cost) for r in drawn]
        awaiting = [r.copy for r in drawn if not (r.terminated or r.truncated)] if wait else []
        geometry = [moving_shapes(self.envs[k], k, costs[k]) for k in range(self.drawn)]
        self.pending.append(_Pending(stamp_ns, now, keys, costs, geometry, awaiting))
        ready = self._collect(lambda p: not p.awaiting)
        while len(self.pending) > self.max_pending:
            ready += self._finish(self.pending.pop(0))
        return static, ready

    def decide(self, entries, now: float) -> list[Frame]:
        for copy, episode, step, reason, cluster, candidates, plan_id, plan_step in entries:
            for frame in self.pending:
                if copy in frame.awaiting and frame.keys[copy] == (episode, step):
                    frame.decisions[copy] = Decision(step, reason, cluster, candidates, plan_id=plan_id,
                                                     plan_step=plan_step)
                    frame.awaiting.discard(copy)
                    break
        return self._collect(lambda p: not p.awaiting)

    def due(self, now: float) -> list[Frame]:
        return self._collect(lambda p: not p.awaiting or now - p.since >= self.timeout_s)

    def _collect(self, done) -> list[Frame]:
        """The leading run of pending frames that are ``done``, in order (a frame never overtakes an older one)."""
        ready = []
        while self.pending and done(self.pending[0]):
            ready += self._finish(self.pending.pop(0))
        return ready

    def _finish(self, frame: _Pending) -> list[Frame]:
        """One Frame per drawn copy, its robot (object) and label decorated with the copy's decision."""
        if frame.awaiting:
            self.undecided += 1
        frames = []
        for k, geometry in enumerate(frame.geometry):
            decision = frame.decisions.get(k)
            if decision is not None:
                geometry = [_decorated(s, frame.costs[k], float(self.envs[k].config.danger_threshold), decision)
                            for s in geometry]
            frames.append(Frame(frame.stamp_ns, geometry))
        return frames


def _decorated(shape: Shape, cost: float, c_hat: float, decision: Decision) -> Shape:
    part = shape.ns.partition("/")[2]
    if part == "label":
        return shape._replace(text=label_text(cost, c_hat, decision))
    if (part == "robot" and shape.id == 0) or part == "object":
        return shape._replace(rgba=decision_rgba(decision, shape.rgba))
    return shape
