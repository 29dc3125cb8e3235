"""safeplan replay's video overlay: captions, decisions, danger-zone geoms, and the pixels they change."""
import json
import os
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

import safeplan_sim
from safeplan_sim.overlay import (DECISION_COLOURS, OTHER_COLOUR, Decision, Strip, caption, contact_sheet,
                                  danger_zones, decision_colour, decision_from_json, scene_decorator)

ACTION_NAMES = ("stop", "forward", "backward", "turn_left", "turn_right")


def test_caption_names_the_step_cost_and_decision():
    replaced = Decision(12, "replaced", 3, 5, (1.0,), (0.0,))
    assert (caption(12, 0.634, replaced, ACTION_NAMES)
            == "step 12 | cost 0.63 | replaced | cluster 3 | candidates 5 | forward -> stop")
    kept = Decision(7, "proposed_kept", 0, 2, (4.0,), (4.0,))
    assert caption(7, 0.5, kept, ACTION_NAMES) == "step 7 | cost 0.50 | proposed_kept | cluster 0 | candidates 2 | turn_right"
    assert caption(7, 0.5, kept) == "step 7 | cost 0.50 | proposed_kept | cluster 0 | candidates 2"  # no action names
    calm = Decision(2, "not_in_danger", -1, 0, (1.0,), (1.0,))
    assert caption(2, 0.0, calm, ACTION_NAMES) == "step 2 | cost 0.00 | not_in_danger | forward"
    assert caption(4, 0.0) == "step 4 | cost 0.00"  # nothing recorded for this step
    assert caption(40, 1.0, end="FAILURE") == "step 40 | cost 1.00 | FAILURE"
    plan = Decision(9, "plan_step", 1, 2, (1.0,), (0.0,), 4, 1)
    assert caption(9, 0.9, plan, ACTION_NAMES) == "step 9 | cost 0.90 | plan_step | cluster 1 | candidates 2 | plan 4 step 1 | forward -> stop"


def test_intervention_json_becomes_a_decision_and_its_colour():
    text = json.dumps({"episode": 0, "step": 9, "reason": "replaced", "cluster": 2, "candidates": 4,
                       "proposed": [1.0], "executed": [3.0]})
    decision = decision_from_json(text)
    assert decision == Decision(9, "replaced", 2, 4, (1.0,), (3.0,))
    assert decision_colour(decision) == DECISION_COLOURS["replaced"] == (225, 30, 30)
    assert decision_colour(decision._replace(reason="released")) == DECISION_COLOURS["released"]
    assert decision_colour(decision._replace(reason="not_in_danger")) is None  # not shielded: the robot's own colour
    assert decision_colour(None) is None
    assert decision_colour(decision._replace(reason="something_new")) == OTHER_COLOUR
    assert decision_from_json("not json") is None and decision_from_json(json.dumps({"reason": "replaced"})) is None


def scene_of(env):
    """The scene mujoco.Renderer.update_scene builds (no GL context needed)."""
    scene = mujoco.MjvScene(env.model, maxgeom=1000)
    mujoco.mjv_updateScene(env.model, env.data, mujoco.MjvOption(), None, mujoco.MjvCamera(),
                           mujoco.mjtCatBit.mjCAT_ALL, scene)
    return scene


def robot_rgba(env, scene):
    robot = env.model.geom("robot").id
    [geom] = [scene.geoms[i] for i in range(scene.ngeom)
              if scene.geoms[i].objtype == mujoco.mjtObj.mjOBJ_GEOM and scene.geoms[i].objid == robot]
    return np.array(geom.rgba)


@pytest.mark.parametrize("task", ["goal_nav", "survival_nav"])
def test_one_zone_geom_per_trap_where_the_trap_is_now(task):
    env = safeplan_sim.make_task(task).unwrapped
    env.reset(seed=1)
    for _ in range(2):  # survival_nav's traps move: the zones follow them
        scene = scene_of(env)
        before = scene.ngeom
        scene_decorator(env, None, (env.model.geom("robot").id,))(scene)
        centres, radii, width = danger_zones(env)
        assert scene.ngeom - before == len(centres) == env.config.n_traps
        added = [scene.geoms[i] for i in range(before, scene.ngeom)]
        np.testing.assert_allclose([g.pos[:2] for g in added], env.traps_xy)
        np.testing.assert_allclose([g.size[0] for g in added], radii + width)
        assert all(g.type == mujoco.mjtGeom.mjGEOM_CYLINDER and g.rgba[3] < 1 for g in added)
        env.step(1)
    env.close()


def test_zones_come_from_danger_zones_when_the_task_has_it():
    class Task:
        def danger_zones(self):
            return np.array([[0.5, -0.5]]), np.array([0.3]), 0.1
    centres, radii, width = danger_zones(Task())
    np.testing.assert_array_equal(centres, [[0.5, -0.5]])
    assert radii.tolist() == [0.3] and width == 0.1
    assert danger_zones(object()) is None  # manipulation tasks: no zones


def test_only_a_shielded_decision_recolours_the_robot():
    env = safeplan_sim.make_task("goal_nav").unwrapped
    env.reset(seed=0)
    robot = (env.model.geom("robot").id,)
    plain = scene_of(env)
    own = robot_rgba(env, plain)
    for reason, expected in [("replaced", (225, 30, 30)), ("not_in_danger", None)]:
        scene = scene_of(env)
        scene_decorator(env, Decision(0, reason), robot)(scene)
        colour = robot_rgba(env, scene)
        if expected is None:
            np.testing.assert_array_equal(colour, own)
        else:
            np.testing.assert_allclose(colour, [*(c / 255 for c in expected), 1.0], atol=1e-6)
    env.close()


def test_strip_timeline_marks_the_shielded_steps_and_the_cursor():
    decisions = {3: Decision(3, "replaced"), 5: Decision(5, "not_in_danger")}
    strip = Strip(200, decisions, last_step=9)
    image = strip.draw("step 0 | cost 0.00", 0)
    assert image.shape == (strip.height, 200, 3) and strip.height % 2 == 0
    row = image[strip.timeline_top + strip.timeline_height // 2]
    red = np.all(row == DECISION_COLOURS["replaced"], axis=1)
    assert red[strip._x(3):strip._x(4) - 1].all() and not red[:strip._x(3)].any() and not red[strip._x(4):].any()
    assert np.all(row[strip._x(0)] == 0)  # the cursor at step 0
    sheet = contact_sheet([image, image, image], columns=2, gap=4)
    assert sheet.shape == (2 * strip.height + 4, 404, 3)


def test_video_size_must_be_even_and_fit_the_offscreen_buffer(tmp_path, capsys):
    from safeplan_learner.commands.replay import main as replay
    for size in ("97", "8", "960"):
        assert replay([str(tmp_path / "x.mcap"), "--video", str(tmp_path / "x.mp4"), "--video-size", size]) == 2
        assert "--video-size must be an even number of pixels from 16 to 480" in capsys.readouterr().err
    assert not (tmp_path / "x.mp4").exists()


GL_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
import numpy as np
from episode_helpers import record_episodes
from safeplan_sim.replay import episode_decisions, episode_frames, read_recording, verify

SIZE = 128
[path] = record_episodes({folder!r} + "/nav", task="goal_nav", seed=3, max_episode_steps=6)  # step 3 is "replaced"
recording = read_recording(path)
assert episode_decisions(recording)[3].reason == "replaced"
shielded = episode_frames(recording, [2, 3], render_size=SIZE)
unshielded = episode_frames(recording._replace(messages=[m for m in recording.messages if "intervention" not in m.topic]),
                            [3], render_size=SIZE)
plain = episode_frames(recording, [3], render_size=SIZE, overlay=False)
# the robot's pixels, from the top camera (fovy 45, 6.5 m up, looking down at the 0.1 m sphere's top)
import safeplan_sim
env = safeplan_sim.make_task("goal_nav").unwrapped
env.reset(seed=__import__("safeplan_sim.lockstep", fromlist=["x"]).episode_reset_seed(3, 0))
for t in range(3):
    env.step(t % 5)
focal = SIZE / 2 / np.tan(np.radians(env.model.cam_fovy[env.model.camera("top").id] / 2))
x, y = env.robot_xy
column, row = SIZE / 2 + focal * x / 6.3, SIZE / 2 - focal * y / 6.3
def red(image):
    image = image[:SIZE].astype(int)
    return (image[..., 0] > 150) & (image[..., 1] < 90) & (image[..., 2] < 90)
changed = np.argwhere(np.any(shielded[3][:SIZE] != unshielded[3][:SIZE], axis=2))
distance = np.hypot(changed[:, 0] - row, changed[:, 1] - column)
print("changed", len(changed), "within", float(distance.max()), "red", int(red(shielded[3]).sum()),
      int(red(unshielded[3]).sum()), int(red(shielded[2]).sum()))
print("shape", shielded[3].shape, plain[3].shape)
print("strip differs", int(np.any(shielded[3][SIZE:] != unshielded[3][SIZE:])))
[push] = record_episodes({folder!r} + "/fetch", task="fetch_push", seed=1, max_episode_steps=3,
                         policy=lambda t: np.zeros(4))
frames = episode_frames(read_recording(push), [1], render_size=64)
bare = episode_frames(read_recording(push), [1], render_size=64, overlay=False)
print("fetch", frames[1].shape, bare[1].shape, int(np.array_equal(frames[1][:64], bare[1])))
result = verify(recording, render_to={folder!r} + "/nav.mp4", render_size=SIZE)
print("video", result.steps, open({folder!r} + "/nav.mp4", "rb").read()[4:8].decode())
"""


def test_rendered_frames_show_the_decision_on_the_robot_and_leave_manipulation_bare(tmp_path):
    script = GL_SCRIPT.format(tests=str(Path(__file__).parent), folder=str(tmp_path))
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                            env={**os.environ, "MUJOCO_GL": "egl"})
    if "no OpenGL backend" in result.stderr or "NoGLBackendError" in result.stderr:
        pytest.skip(result.stderr.strip().splitlines()[-1])
    assert result.returncode == 0, result.stderr[-3000:]
    lines = dict(line.split(" ", 1) for line in result.stdout.strip().splitlines())
    changed, _, within, _, red_shielded, red_unshielded, red_before = lines["changed"].split()
    assert int(changed) > 0 and float(within) < 4.0  # only the robot's pixels change colour
    assert int(red_shielded) > 0 and int(red_unshielded) == 0 and int(red_before) == 0
    shape, plain_shape = lines["shape"].split(") (")
    assert shape.startswith("(") and int(shape.strip("(").split(",")[0]) > 128  # the strip under the 128 px image
    assert plain_shape.startswith("128, 128, 3")  # --plain: the bare render
    assert lines["strip"] == "differs 1"
    fetch = lines["fetch"]
    assert fetch.endswith(" 1") and "(64, 64, 3)" in fetch  # the image part is the bare render: caption only
    assert lines["video"] == "6 ftyp"


def test_a_danger_disk_is_never_taken_for_a_model_geom_whatever_its_slot_held():
    """mjv_initGeom keeps a slot's objtype and objid: a scene whose memory held the robot there once
    made the suite see two robots (and recolour paint the disk). The disk is UNKNOWN / -1 now."""
    from safeplan_sim.overlay import add_danger_zones, recolour
    env = safeplan_sim.make_task("goal_nav").unwrapped
    env.reset(seed=0)
    robot = env.model.geom("robot").id
    scene = scene_of(env)
    slot = scene.geoms[scene.ngeom]
    slot.objtype, slot.objid = mujoco.mjtObj.mjOBJ_GEOM, robot  # what a reused scene's memory can hold
    assert add_danger_zones(scene, [[0.0, 0.0]], [0.1], 0.05) == 1
    disk = scene.geoms[scene.ngeom - 1]
    assert (disk.objtype, disk.objid) == (mujoco.mjtObj.mjOBJ_UNKNOWN, -1)
    assert recolour(scene, (robot,), (225, 30, 30)) == 1  # the robot only
    env.close()
