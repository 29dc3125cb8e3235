"""Offscreen rendering runs in a subprocess: MUJOCO_GL is read when mujoco is first imported."""
import ctypes.util
import os
import subprocess
import sys

import pytest

SCRIPT = """
import safeplan_sim
env = safeplan_sim.make_task({name!r}, render_mode="rgb_array", render_size=64)
env.reset(seed=0)
image = env.render()
print(image.shape, image.dtype, int(image.std() > 0))
env.close()
"""


def run(code, backend):
    env = {**os.environ, "MUJOCO_GL": backend}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)


@pytest.mark.parametrize("name", ["goal_nav", "fetch_push"])
def test_renders_an_rgb_array_with_egl(name):
    result = run(SCRIPT.format(name=name), "egl")
    if "NoGLBackendError" in result.stderr:
        pytest.skip("no EGL on this machine: " + result.stderr.strip().splitlines()[-1])
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == "(64, 64, 3) uint8 1"


def test_a_missing_backend_is_reported_in_one_line():
    if ctypes.util.find_library("OSMesa"):
        pytest.skip("OSMesa is installed here, so that backend does not fail")
    result = run("import safeplan_sim", "osmesa")
    assert result.returncode != 0
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("ImportError: mujoco cannot load the MUJOCO_GL=osmesa backend") and "libosmesa6" in last
