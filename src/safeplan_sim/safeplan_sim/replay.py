"""Reading, verifying and rendering recorded episodes (no rclpy; ``safeplan replay`` wraps it).

``read_recording`` reads a finished file through its summary; when the file is truncated
(a recorder killed mid-write leaves ``episode_*.mcap.tmp``) or corrupt, it streams the
records from the start and keeps every message of each complete chunk before the break,
reporting in one line the file and the byte offset where it breaks.

Files hold typed safeplan_interfaces messages (Step, Action, Intervention, PolicyInfo;
see mcap_io). A file recorded in the old Float64MultiArray layout is refused with a
one-line error naming it (OldLayoutError), and so is any message that does not decode or
validate (non-finite values, cost outside [0, 1], another episode's or copy's message,
step indices not increasing).
"""
from __future__ import annotations

import io
from pathlib import Path
from typing import NamedTuple

import numpy as np
import yaml
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message as McapMessage, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from .lockstep import episode_reset_seed, safe_default_action
from .mcap_io import DECODERS, REASON_NAMES, check_types
from .overlay import Decision, EpisodeOverlay


class RecordedMessage(NamedTuple):
    topic: str
    type: str
    log_time_ns: int
    cdr: bytes  # the serialised message, as recorded


class Recording(NamedTuple):
    path: Path
    metadata: dict  # the rosbag2 metadata (custom_data holds task, seed, copies, episode)
    messages: list[RecordedMessage]  # in log-time order
    problem: str | None  # one line when the file is truncated or corrupt (the messages are those before it)


def read_recording(path) -> Recording:
    """Every readable message of one episode file; ValueError naming the file when none is."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise ValueError(f"{path}: cannot read ({error.strerror})") from None
    try:
        reader = make_reader(io.BytesIO(data))
        if reader.get_summary() is None:
            raise ValueError("no summary")
        metadata = {}
        for record in reader.iter_metadata():
            if record.name == "rosbag2":
                metadata = yaml.safe_load(record.metadata.get("serialized_metadata", "")) or {}
        summary = reader.get_summary()
        messages = [RecordedMessage(c.topic, s.name, m.log_time, bytes(m.data))
                    for s, c, m in reader.iter_messages(log_time_order=True)]
    except Exception:
        recording = _read_streaming(path, data)
    else:
        recording = Recording(path, metadata, messages, None)
        check_types(path, (s.name for s in summary.schemas.values()))
    check_types(path, {m.type for m in recording.messages})
    return recording


def _read_streaming(path: Path, data: bytes) -> Recording:
    stream = io.BufferedReader(io.BytesIO(data))  # StreamReader reads it directly, so tell() is the record boundary
    schemas, channels, messages, metadata = {}, {}, [], {}
    problem, offset = None, 0
    try:
        for record in StreamReader(stream, emit_chunks=True).records:
            if isinstance(record, Chunk):
                for inner in breakup_chunk(record, validate_crc=True):
                    _take(inner, schemas, channels, messages)
            else:
                _take(record, schemas, channels, messages)
                if isinstance(record, Metadata) and record.name == "rosbag2":
                    metadata = yaml.safe_load(record.metadata.get("serialized_metadata", "")) or {}
                elif isinstance(record, Metadata) and record.name == "safeplan" and not metadata:
                    metadata = {"custom_data": dict(record.metadata)}  # written at open, so a killed file has it
            offset = stream.tell()
    except Exception as error:  # the first incomplete or corrupt record
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        problem = f"{path}: breaks at byte {offset} of {len(data)} ({reason}); {len(messages)} messages before it are complete"
    if not messages:
        raise ValueError(problem or f"{path}: no messages")
    if problem is None and offset < len(data):
        problem = f"{path}: breaks at byte {offset} of {len(data)}; {len(messages)} messages before it are complete"
    if problem is None:
        problem = f"{path}: has no summary (unfinished recording); {len(messages)} messages read"
    messages.sort(key=lambda m: m.log_time_ns)
    return Recording(path, metadata, messages, problem)


def _take(record, schemas, channels, messages) -> None:
    if isinstance(record, Schema):
        schemas[record.id] = record
    elif isinstance(record, Channel):
        channels[record.id] = record
    elif isinstance(record, McapMessage):
        channel = channels[record.channel_id]
        messages.append(RecordedMessage(channel.topic, schemas[channel.schema_id].name, record.log_time, bytes(record.data)))


def decoded(recording: Recording, message: RecordedMessage):
    """The message's StepData / ActionData / InterventionData / PolicyInfoData; ValueError naming the file."""
    try:
        return DECODERS[message.type](message.cdr)
    except (KeyError, ValueError) as error:
        raise ValueError(f"{recording.path}: {message.topic} at {message.log_time_ns} ns: {error}") from None


def _episode_checker(recording: Recording):
    """check(value, what) -> value, refusing a message of another episode or copy than the file's first."""
    custom = recording.metadata.get("custom_data") or {}
    seen = {"episode": int(custom["episode"]) if str(custom.get("episode", "")).isdigit() else None,
            "copy": int(custom["copy"]) if str(custom.get("copy", "")).isdigit() else None}

    def check(value, what: str):
        for key in ("episode", "copy"):
            if seen[key] is None:
                seen[key] = getattr(value, key)
            elif getattr(value, key) != seen[key]:
                raise ValueError(f"{recording.path}: {what} step {value.step} is for {key} {getattr(value, key)}, "
                                 f"the file's is {seen[key]}")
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
    """(StepData by index, first executed action row by step index) of the episode; ValueError (one line,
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
                                                  tuple(i.proposed.tolist()), tuple(i.executed.tolist())))
    return decisions


def _end_of(record) -> str:
    if record.terminated:
        return "FAILURE" if record.cost >= 1.0 else "terminated"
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
                action = int(action[0])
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
