"""What ``safeplan replay --video`` draws over a re-simulated episode (no rclpy).

Navigation tasks, in the 3D scene at render time (geoms added to the renderer's scene
after ``update_scene``, so the task model never changes): a translucent orange disk of
radius failure radius + danger width under every hazard (the hazard is drawn over it,
so what shows around it is the danger ring), placed where the hazard is in that frame
(survival_nav's traps move), and the robot's sphere recoloured by the shield's decision
for the action taken from that frame's state.

Every task (manipulation too), in a strip under the image: the caption (step, cost,
reason, cluster, candidate count, proposed -> executed action), a timeline of the whole
episode's decisions with the current step marked, and a legend.
"""
from __future__ import annotations

import json
from typing import Callable, NamedTuple

import mujoco
import numpy as np

# RGB (0-255) of the robot and the timeline for each shield decision; a step without one
# (not in danger, or nothing recorded) keeps the robot's own colour.
DECISION_COLOURS = {
    "replaced": (225, 30, 30),  # the proposed action was not in the candidate set: the shield chose another
    "proposed_kept": (245, 170, 0),  # in danger, but the proposed action was a candidate
    "released": (190, 50, 215),  # the shield let go (magenta: the robot itself is blue)
    "no_candidate": (140, 140, 140),  # in danger with nothing to choose from: the proposed action ran
}
OTHER_COLOUR = (30, 30, 30)  # a reason this module does not know
UNSHIELDED = ("not_in_danger",)
ZONE_RGBA = (0.95, 0.15, 0.15, 0.25)  # light red on the white floor; the hazard shows darker inside
TIMELINE_BACKGROUND = (225, 225, 225)
STRIP_BACKGROUND = (250, 250, 250)


class Decision(NamedTuple):
    """One recorded ``intervention`` message (the shield's decision for the action at ``step``)."""

    step: int
    reason: str
    cluster: int = -1
    candidates: int = 0
    proposed: tuple = ()
    executed: tuple = ()
    plan_id: int = -1  # plan_step decisions (plan_horizon > 1): the plan executed; -1 otherwise
    plan_step: int = -1

    @property
    def shielded(self) -> bool:
        return self.reason not in UNSHIELDED


def decision_from_json(text: str) -> Decision | None:
    """The Decision of one intervention JSON text; None when it is not one."""
    try:
        value = json.loads(text)
        return Decision(int(value["step"]), str(value["reason"]), int(value.get("cluster", -1)),
                        int(value.get("candidates", 0)), tuple(value.get("proposed") or ()),
                        tuple(value.get("executed") or ()))
    except (ValueError, TypeError, KeyError, AttributeError):
        return None


def decision_colour(decision: Decision | None) -> tuple[int, int, int] | None:
    """The RGB for a shielded decision; None when the step was not shielded."""
    if decision is None or not decision.shielded:
        return None
    return DECISION_COLOURS.get(decision.reason, OTHER_COLOUR)


def _action_text(values, names) -> str:
    if names is not None and len(values) == 1 and float(values[0]).is_integer() and 0 <= int(values[0]) < len(names):
        return names[int(values[0])]
    return ""


SEPARATOR = " | "


def caption(step: int, cost: float, decision: Decision | None = None, action_names=None, end: str = "") -> str:
    """One frame's caption, e.g. ``step 12 | cost 0.63 | replaced | cluster 3 | candidates 5 | forward -> stop``.

    A step the shield was not consulted on (``not_in_danger``) names only the reason and
    the action; discrete actions are named with ``action_names``. ``end`` (``FAILURE``,
    ``terminated``, ``truncated``) is appended on the episode's last frame. A long
    caption wraps at the separators."""
    parts = [f"step {step}", f"cost {cost:.2f}"]
    if decision is not None:
        parts.append(decision.reason)
        if decision.shielded:
            parts += [f"cluster {decision.cluster}", f"candidates {decision.candidates}"]
        if decision.plan_id >= 0:
            parts.append(f"plan {decision.plan_id} step {decision.plan_step}")
        proposed, executed = _action_text(decision.proposed, action_names), _action_text(decision.executed, action_names)
        if executed:
            parts.append(executed if proposed in ("", executed) else f"{proposed} -> {executed}")
    if end:
        parts.append(end)
    return SEPARATOR.join(parts)


# -- the 3D scene ---------------------------------------------------------------------------------
def danger_zones(env) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(centres (n, 2), failure radii (n,), danger width) of a navigation task now; None for other tasks."""
    if callable(getattr(env, "danger_zones", None)):
        centres, radii, width = env.danger_zones()
        return np.asarray(centres, float).reshape(-1, 2), np.asarray(radii, float).ravel(), float(width)
    if hasattr(env, "traps_xy"):
        traps, cfg = np.asarray(env.traps_xy, float).reshape(-1, 2), env.config
        return traps, np.full(len(traps), float(cfg.trap_size)), float(cfg.danger_radius)
    return None


def add_danger_zones(scene: mujoco.MjvScene, centres, radii, width: float, rgba=ZONE_RGBA, z: float = 0.003) -> int:
    """Append one translucent disk of radius ``radii[i] + width`` per centre; returns how many were added."""
    added = 0
    for (x, y), radius in zip(np.asarray(centres, float).reshape(-1, 2), np.asarray(radii, float).ravel()):
        if scene.ngeom >= scene.maxgeom:
            break
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_CYLINDER, np.array([radius + width, 0.002, 0.0]),
                            np.array([x, y, z]), np.eye(3).ravel(), np.asarray(rgba, np.float32))
        geom.category = mujoco.mjtCatBit.mjCAT_DECOR
        # mjv_initGeom (3.3.7) leaves objtype and objid as the slot held them: a reused scene's old values
        # would make this disk pass for a model geom (recolour would paint it)
        geom.objtype, geom.objid = mujoco.mjtObj.mjOBJ_UNKNOWN, -1
        scene.ngeom += 1
        added += 1
    return added


def recolour(scene: mujoco.MjvScene, geom_ids, rgb) -> int:
    """Set the colour of the scene geoms drawn for model geoms ``geom_ids``; returns how many changed."""
    ids, changed = set(int(i) for i in geom_ids), 0
    rgba = np.array([*(c / 255.0 for c in rgb), 1.0], np.float32)
    for i in range(scene.ngeom):
        geom = scene.geoms[i]
        if geom.objtype == mujoco.mjtObj.mjOBJ_GEOM and geom.objid in ids:
            geom.rgba[:] = rgba
            changed += 1
    return changed


def scene_decorator(env, decision: Decision | None, robot_geoms=()) -> Callable[[mujoco.MjvScene], None]:
    """What to add to the scene of ``env``'s current state (for rendering.render_rgb's ``decorate``)."""

    def decorate(scene):
        zones = danger_zones(env)
        if zones is not None:
            add_danger_zones(scene, *zones)
        colour = decision_colour(decision)
        if colour is not None:
            recolour(scene, robot_geoms, colour)

    return decorate


# -- the strip under the image ---------------------------------------------------------------------
def _font(size: int):
    from PIL import ImageFont
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def _wrap(draw, text: str, font, width: float) -> list[str]:
    lines, line = [], ""
    for part in text.split(SEPARATOR):
        candidate = f"{line}{SEPARATOR}{part}" if line else part
        if line and draw.textlength(candidate, font=font) > width:
            lines.append(line)
            line = part
        else:
            line = candidate
    return lines + [line]


class Strip:
    """Draws the caption strip for one episode (the legend and the timeline are drawn once)."""

    def __init__(self, width: int, decisions: dict[int, Decision], last_step: int, zones: bool = True):
        from PIL import Image, ImageDraw
        self.width, self.last_step = width, max(int(last_step), 1)
        self.font_size = max(8, min(14, width // 32))
        self.font = _font(self.font_size)
        self.line = self.font_size + 4
        self.pad = max(2, self.font_size // 3)
        self.caption_lines = 2
        self.swatch = 2 * self.line - 4  # the decision's colour, left of the caption
        self.timeline_top = 2 * self.pad + self.caption_lines * self.line
        self.timeline_height = max(4, self.font_size // 2)
        # legend entries laid out in rows that fit the width
        box = self.font_size - 2
        entries = list(DECISION_COLOURS.items())
        if zones:
            entries.append(("danger zone", tuple(int(round(255 * (c * ZONE_RGBA[3] + 1 - ZONE_RGBA[3]))) for c in ZONE_RGBA[:3])))
        measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
        rows, x = [[]], self.pad
        for label, colour in entries:
            span = box + 3 + int(measure.textlength(label, font=self.font))
            if rows[-1] and x + span > width - self.pad:
                rows.append([])
                x = self.pad
            rows[-1].append((x, label, colour))
            x += span + 2 * self.pad + 2
        legend_top = self.timeline_top + self.timeline_height + self.pad
        self.height = legend_top + len(rows) * self.line + self.pad
        self.height += self.height % 2  # even, for H.264's 4:2:0 chroma
        image = Image.new("RGB", (width, self.height), STRIP_BACKGROUND)
        draw = ImageDraw.Draw(image)
        # timeline: one column per step, coloured by its decision
        x0, x1 = self.pad, width - self.pad
        y0, y1 = self.timeline_top, self.timeline_top + self.timeline_height
        draw.rectangle([x0, y0, x1 - 1, y1 - 1], fill=TIMELINE_BACKGROUND)
        for step, decision in decisions.items():
            colour = decision_colour(decision)
            if colour is not None and 0 <= step <= self.last_step:
                left, right = self._x(step), self._x(step + 1)
                draw.rectangle([left, y0, max(left, right - 1), y1 - 1], fill=colour)
        for r, row in enumerate(rows):
            top = legend_top + r * self.line
            for x, label, colour in row:
                draw.rectangle([x, top + 2, x + box, top + 2 + box], fill=colour, outline=(60, 60, 60))
                draw.text((x + box + 3, top), label, fill=(40, 40, 40), font=self.font)
        self.template = np.asarray(image).copy()

    def _x(self, step: int) -> int:
        usable = self.width - 2 * self.pad
        return self.pad + int(round(usable * step / (self.last_step + 1)))

    def draw(self, text: str, step: int, colour=None) -> np.ndarray:
        """(height, width, 3) uint8: the caption ``text`` after a swatch of ``colour`` (an empty box when
        None), and the timeline's cursor at ``step``."""
        from PIL import Image, ImageDraw
        image = Image.fromarray(self.template.copy())
        draw = ImageDraw.Draw(image)
        x = self.pad
        draw.rectangle([x, self.pad, x + self.swatch, self.pad + self.swatch], fill=colour or STRIP_BACKGROUND,
                       outline=(60, 60, 60) if colour is None else colour)
        x += self.swatch + self.pad
        for i, line in enumerate(_wrap(draw, text, self.font, self.width - x - self.pad)[:self.caption_lines]):
            draw.text((x, self.pad + i * self.line), line, fill=(0, 0, 0), font=self.font)
        left = self._x(min(max(step, 0), self.last_step))
        draw.rectangle([left, self.timeline_top - 2, left + 1, self.timeline_top + self.timeline_height + 1], fill=(0, 0, 0))
        return np.asarray(image)


def with_strip(image: np.ndarray, strip: np.ndarray) -> np.ndarray:
    """The image with the strip under it (the width made to match the strip's)."""
    if image.shape[1] != strip.shape[1]:
        raise ValueError(f"image width {image.shape[1]} != strip width {strip.shape[1]}")
    return np.concatenate([image, strip], axis=0)


def contact_sheet(frames: list[np.ndarray], columns: int, gap: int = 4) -> np.ndarray:
    """Frames of one size tiled left to right, top to bottom, ``gap`` white pixels apart."""
    if not frames:
        raise ValueError("no frames")
    height, width = frames[0].shape[:2]
    rows = -(-len(frames) // columns)
    sheet = np.full((rows * height + (rows - 1) * gap, columns * width + (columns - 1) * gap, 3), 255, np.uint8)
    for i, frame in enumerate(frames):
        r, c = divmod(i, columns)
        sheet[r * (height + gap):r * (height + gap) + height, c * (width + gap):c * (width + gap) + width] = frame
    return sheet


# -- one episode ------------------------------------------------------------------------------------
class EpisodeOverlay:
    """Renders ``env``'s current state with the overlays: ``frame(step, cost, end)`` per frame, then ``close()``.

    Navigation tasks are rendered here (their top camera, the env's render size) so the
    scene can be decorated; other tasks through ``env.render()``, with the strip only."""

    def __init__(self, env, decisions: dict[int, Decision], last_step: int):
        from .rendering import make_renderer
        self.env, self.decisions, self.last_step = env, decisions, last_step
        self.navigation = danger_zones(env) is not None
        self.renderer, self.strip, self.robot_geoms, self.action_names = None, None, (), None
        if self.navigation:
            model = env.model
            size = int(env.config.render_size)
            self.renderer = make_renderer(model, size, size)
            self.camera = "top" if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "top") >= 0 else -1
            robot = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "robot")
            self.robot_geoms = (robot,) if robot >= 0 else ()
            if hasattr(env.action_space, "n"):
                from .navigation import ACTION_NAMES
                self.action_names = ACTION_NAMES if len(ACTION_NAMES) == env.action_space.n else None

    def frame(self, step: int, cost: float, end: str = "") -> np.ndarray:
        from .rendering import render_rgb
        decision = None if end else self.decisions.get(step)
        if self.renderer is not None:
            image = render_rgb(self.renderer, self.env.data, self.camera,
                               decorate=scene_decorator(self.env, decision, self.robot_geoms))
        else:
            image = self.env.render()
        if self.strip is None:
            self.strip = Strip(image.shape[1], self.decisions, self.last_step, zones=self.navigation)
        text = caption(step, cost, decision, self.action_names, end)
        return with_strip(image, self.strip.draw(text, step, decision_colour(decision)))

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
