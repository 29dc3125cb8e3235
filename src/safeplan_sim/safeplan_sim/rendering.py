"""Offscreen RGB rendering with a clear one-line error when no GL backend works."""
from __future__ import annotations

import os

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


def render_rgb(renderer: mujoco.Renderer, data: mujoco.MjData, camera: str | int = -1) -> np.ndarray:
    """(height, width, 3) uint8 image of ``data`` from ``camera``."""
    renderer.update_scene(data, camera=camera)
    return renderer.render()
