"""Offscreen RGB rendering with a clear one-line error when no GL backend works."""
from __future__ import annotations

import os
from typing import Callable

import mujoco
import numpy as np


class NoGLBackendError(RuntimeError):
    """Raised with one line saying which backend failed and how to get one."""


def make_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    backend = os.environ.get("MUJOCO_GL", "(unset: MuJoCo picks glfw)")
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as error:  # mujoco raises plain Exceptions / RuntimeErrors from GL set-up
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise NoGLBackendError(
            f"no OpenGL backend for offscreen rendering (MUJOCO_GL={backend}: {first_line}); "
            "set MUJOCO_GL=egl (libegl1) or MUJOCO_GL=osmesa (libosmesa6)") from None


def render_rgb(renderer: mujoco.Renderer, data: mujoco.MjData, camera: str | int = -1,
               decorate: Callable[[mujoco.MjvScene], None] | None = None) -> np.ndarray:
    """(height, width, 3) uint8 image of ``data`` from ``camera``.

    ``decorate(scene)`` runs between ``update_scene`` and ``render``: it may add geoms to
    the scene or recolour them (safeplan_sim.overlay), leaving the model untouched."""
    renderer.update_scene(data, camera=camera)
    if decorate is not None:
        decorate(renderer.scene)
    return renderer.render()
