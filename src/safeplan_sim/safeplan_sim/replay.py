"""Reading, verifying and rendering recorded episodes (no rclpy; ``safeplan replay`` wraps it).

``read_recording`` reads a file through mcap_io.read_file, which checks every CRC (chunks,
data section, summary) and that the summary and metadata agree with the data: a finished
file that fails any check is refused with one line naming it and the cause (never read in
part: it is damaged, not cut off). A file without the MCAP end (a recorder killed
mid-write leaves ``episode_*.mcap.tmp``, renamed ``*.incomplete.mcap`` at the next start)
is read up to its last CRC-checked chunk, reporting in one line the file and the byte
offset where it breaks.

Files hold typed safeplan_interfaces messages (Step, Action, Intervention, PolicyInfo;
see mcap_io). A file recorded in the old Float64MultiArray layout is refused with a
one-line error naming it (OldLayoutError), and so is any message that does not decode or
validate (non-finite values, cost outside [0, 1], another episode's or copy's message,
step indices not increasing).
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from .lockstep import episode_reset_seed, safe_default_action
from .mcap_io import DECODERS, REASON_NAMES, RawMessage, decode_raw, read_file
from .overlay import Decision, EpisodeOverlay


RecordedMessage = RawMessage  # (topic, type, log_time_ns, cdr, sequence): the serialised message, as recorded


class Recording(NamedTuple):
    path: Path
    metadata: dict  # the rosbag2 metadata (custom_data holds task, seed, copies, episode)
    messages: list[RecordedMessage]  # in log-time order
    problem: str | None  # one line when the file is truncated (the messages are those before the break)
    scene: list[RecordedMessage] = []  # the scene topics' MarkerArray messages (never decoded here), in log-time order


def read_recording(path) -> Recording:
    """Every CRC-checked message of one episode file (mcap_io.read_file): a complete file whole, or a
    ValueError naming the file and the cause when any check fails; a file without its end (a killed
    recording) up to where it breaks, with ``problem`` saying where; a ValueError when nothing is readable."""
    file = read_file(path, partial=True)
    return Recording(file.path, file.metadata, file.messages, file.problem, file.scene)


def decoded(recording: Recording, message: RecordedMessage):
    """The message's StepRecord / ActionData / InterventionData / PolicyInfoData; ValueError naming the file."""
    try:
        return decode_raw(message)
    except Exception as error:  # noqa: BLE001 - a record that does not decode is a bad file, never a crash
        text = error if isinstance(error, ValueError) else f"{type(error).__name__}: {error}"
        raise ValueError(f"{recording.path}: {message.topic} at {message.log_time_ns} ns: {text}".splitlines()[0]) from None


def _episode_checker(recording: Recording):
    """check(value, what) -> value, refusing a message of another episode or copy than the file's first."""
    custom = recording.metadata.get("custom_data") or {}
    number = lambda key: int(custom[key]) if str(custom.get(key, "")).isdigit() else None  # noqa: E731
    seen, copies = {"episode": number("episode"), "copy": number("copy")}, number("copies")

    def check(value, what: str):
        for key in ("episode", "copy"):
            if seen[key] is None:
                seen[key] = getattr(value, key)
            elif getattr(value, key) != seen[key]:
                raise ValueError(f"{recording.path}: {what} step {value.step} is for {key} {getattr(value, key)}, "
                                 f"the file's is {seen[key]}")
        if copies and (value.copy >= copies or value.episode % copies != value.copy):
            raise ValueError(f"{recording.path}: {what} step {value.step}: episode {value.episode} of copy {value.copy} "
                             f"does not fit the run's {copies} copies (copy k runs episodes k, k+K, ...)")
        return value
    return check


class Divergence(NamedTuple):
    steps: int  # env steps re-simulated
    max_obs: float  # largest |obs_recorded - obs_resimulated| over every step
    max_reward: float
    max_cost: float
    defaults: int  # steps with no recorded executed action (the sim's safe default ran)


def _custom(recording: Recording, key: str) -> str:
    value = (recording.metadata.get("custom_data") or {}).get(key)
    if value in (None, ""):
        raise ValueError(f"{recording.path}: recorded without {key!r} in its metadata, so it cannot be re-simulated")
    return value


def episode_steps(recording: Recording, feature_dim: int):
    """(StepRecord by index, first executed action row by step index) of the episode; ValueError (one line,
    naming the file) when a record is malformed, of another episode, or the step indices do not increase."""
    steps, executed, check, last = {}, {}, _episode_checker(recording), -1
    for message in recording.messages:
        topic = message.topic.rsplit("/", 1)[-1]
        if topic == "step":
            record = check(decoded(recording, message), "step")
            if record.step <= last:
                raise ValueError(f"{recording.path}: step records out of order (step {record.step} after {last})")
            if record.feature.size != feature_dim:
                raise ValueError(f"{recording.path}: step {record.step}: feature must have {feature_dim} values, "
                                 f"got {record.feature.size}")
            last = record.step
            steps[record.step] = record
        elif topic == "executed_action":
            action = check(decoded(recording, message), "executed_action")
            executed.setdefault(action.step, action.action)
    return steps, executed


def validate(recording: Recording) -> int:
    """Decode and check every message (see episode_steps); the number of step records. ValueError naming the file."""
    check, last = _episode_checker(recording), -1
    for message in recording.messages:
        value = check(decoded(recording, message), message.topic.rsplit("/", 1)[-1])
        if message.type.endswith("/Step"):
            if value.step <= last:
                raise ValueError(f"{recording.path}: step records out of order (step {value.step} after {last})")
            last = value.step
    return last + 1


def episode_decisions(recording: Recording) -> dict[int, Decision]:
    """The shield's decision (the recorded Intervention) by step index; the first one of a step wins."""
    decisions, check = {}, _episode_checker(recording)
    for message in recording.messages:
        if message.topic.rsplit("/", 1)[-1] == "intervention":
            i = check(decoded(recording, message), "intervention")
            decisions.setdefault(i.step, Decision(i.step, REASON_NAMES[i.reason], i.cluster, i.candidates,
                                                  tuple(i.proposed.tolist()), tuple(i.executed.tolist()),
                                                  i.plan_id, i.plan_step))
    return decisions


def _end_of(record) -> str:
    if record.terminated:
        return "FAILURE" if record.failed else "terminated"
    return "truncated" if record.truncated else ""


def resimulate(recording: Recording, on_frame=None, render_size: int | None = None, overlay: bool = True,
               render_steps=None) -> Divergence:
    """Re-simulate the recorded actions from the recorded reset seed; compare every step.

    With ``on_frame(step, image, env)`` every state s_0 .. s_T (or those in ``render_steps``)
    is also rendered offscreen (at ``render_size`` when given), with the danger zones and
    the shield's decisions drawn over it unless ``overlay`` is False (safeplan_sim.overlay)."""
    from .registry import make_task
    task, seed = _custom(recording, "task"), int(_custom(recording, "seed"))
    episode = int(_custom(recording, "episode"))
    overrides = {} if render_size is None else {"render_size": int(render_size)}
    env = make_task(task, render_mode="rgb_array" if on_frame else None, **overrides).unwrapped
    steps, executed = episode_steps(recording, env.feature_size)
    if 0 not in steps:
        raise ValueError(f"{recording.path}: no step 0 recorded")
    painter = None
    try:
        if on_frame and overlay:
            last = 0
            while last + 1 in steps:
                last += 1
            painter = EpisodeOverlay(env, episode_decisions(recording), last)

        def render(t, end=""):
            if render_steps is not None and t not in render_steps:
                return
            image = painter.frame(t, steps[t].cost, end) if painter else env.render()
            on_frame(t, image, env)

        obs, info = env.reset(seed=episode_reset_seed(seed, episode))
        for t, record in steps.items():
            if record.obs.shape != obs.shape:
                raise ValueError(f"{recording.path}: step {t}: observation must have {obs.size} values for {task}, "
                                 f"got {record.obs.size}")
        max_obs = float(np.max(np.abs(obs - steps[0].obs)))
        max_reward = max_cost = 0.0
        defaults, t = 0, 0
        if on_frame:
            render(0, _end_of(steps[0]) if 1 not in steps else "")
        while t + 1 in steps:
            action = executed.get(t)
            if action is None:
                defaults += 1
                action = safe_default_action(env)
            elif hasattr(env.action_space, "n"):
                if not (action.size == 1 and float(action[0]).is_integer() and 0 <= action[0] < env.action_space.n):
                    raise ValueError(f"{recording.path}: executed_action step {t}: {action.tolist()} is not one of "
                                     f"the {env.action_space.n} discrete actions")
                action = int(action[0])
            elif action.shape != env.action_space.shape:
                raise ValueError(f"{recording.path}: executed_action step {t}: {action.size} values, the task takes "
                                 f"{int(np.prod(env.action_space.shape))}")
            obs, reward, terminated, truncated, info = env.step(action)
            record = steps[t + 1]
            max_obs = max(max_obs, float(np.max(np.abs(obs - record.obs))))
            max_reward = max(max_reward, abs(reward - record.reward))
            max_cost = max(max_cost, abs(info["cost"] - record.cost))
            t += 1
            if on_frame:
                render(t, _end_of(record) if (terminated or truncated or t + 1 not in steps) else "")
            if terminated or truncated:
                break
    finally:
        if painter is not None:
            painter.close()
        env.close()
    return Divergence(t, max_obs, max_reward, max_cost, defaults)


def verify(recording: Recording, render_to=None, fps: int | None = None, render_size: int | None = None,
           overlay: bool = True) -> Divergence:
    """Re-simulate the recorded actions from the recorded reset seed; compare every step.

    With ``render_to`` (a .mp4 path) the re-simulated episode is also rendered offscreen,
    frame by frame into the video (see ``resimulate`` for ``render_size`` and ``overlay``)."""
    if not render_to:
        return resimulate(recording)
    with VideoWriter(render_to, fps) as video:
        return resimulate(recording, lambda t, image, env: video.append(image, env), render_size, overlay)


def episode_frames(recording: Recording, steps, render_size: int | None = None, overlay: bool = True) -> dict[int, np.ndarray]:
    """The rendered frames (with the overlays) of the given step indices, for stills and contact sheets."""
    wanted, frames = set(int(s) for s in steps), {}

    def keep(t, image, env):
        if t in wanted:
            frames[t] = image

    resimulate(recording, keep, render_size, overlay, render_steps=wanted)
    return frames


class VideoWriter:
    """Frames (H, W, 3) uint8 -> an H.264 .mp4 (imageio-ffmpeg), written to a temporary name and
    renamed when the ``with`` block ends without an error (removed when it raises)."""

    def __init__(self, path, fps: int | None = None):
        self.path, self.fps, self._writer, self.frames = Path(path), fps, None, 0
        self._temporary = self.path.with_name(f".{self.path.name}.tmp.mp4")

    def append(self, frame: np.ndarray, env=None) -> None:
        if self._writer is None:
            import imageio.v2 as imageio
            fps = self.fps or (int(round(1.0 / env.dt)) if env is not None else 25)
            self._writer = imageio.get_writer(self._temporary, fps=fps, codec="libx264", macro_block_size=1)
        self._writer.append_data(frame)
        self.frames += 1

    def __enter__(self):
        return self

    def __exit__(self, kind, value, traceback):
        if self._writer is not None:
            self._writer.close()
        if kind is None and self._writer is not None:
            self._temporary.replace(self.path)
        else:
            self._temporary.unlink(missing_ok=True)


def write_video(path, frames, fps: int) -> Path:
    """Frames (H, W, 3) uint8 -> an H.264 .mp4 (imageio-ffmpeg), written to a temporary name and renamed."""
    with VideoWriter(path, fps) as video:
        for frame in frames:
            video.append(frame)
    return Path(path)
