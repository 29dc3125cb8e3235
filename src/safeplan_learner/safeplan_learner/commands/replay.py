"""``safeplan replay FILE.mcap``: republish a recorded episode, verify it against a re-simulation, render it.

    safeplan replay FILE.mcap [--fast] [--delay S] [--verify] [--video out.mp4 [--video-size PX] [--plain]] [--publish] [--ros-args ...]

Without --verify or --video the episode is republished on its recorded topics with the
recorded types (one copy's safeplan_interfaces Step / Action / Intervention / PolicyInfo,
and the scene's visualization_msgs/MarkerArray on ``scene`` and ``scene_static`` when the
file has them, the latter transient local as the sim offers it; the recorded CDR bytes
unchanged, as ``ros2 bag play`` would), at the recorded rate, or as fast as possible with --fast;
--publish republishes as well when --verify / --video is given. Remap topics with
``--ros-args -r /robot0/step:=/step``. A truncated file (a recorder killed mid-write)
replays up to its last CRC-checked chunk, with a one-line warning naming where it breaks;
a finished file that fails any CRC or consistency check is refused (exit 2), never read in part.
A file recorded in the old Float64MultiArray layout (before safeplan_interfaces), or one
whose records do not validate, is refused with a one-line error naming it (exit 2).
The video shows the shield's decisions: the robot coloured by the recorded intervention
reason (replaced red, proposed_kept amber, released magenta, no_candidate grey), the
danger zones of navigation tasks, and under each frame a caption (step, cost, reason,
cluster, candidates, proposed -> executed action), a timeline of the episode's
decisions and a legend; --plain renders the bare scene.
Exit codes: 0 done, 1 --verify found a divergence, 2 bad input.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

VERIFY_TOLERANCE = 1e-9


ACK_TIMEOUT_S = 10.0  # replay waits this long at most for reliable readers to acknowledge the last messages


def publish(recording, fast: bool, ros_args: list[str], start_delay: float = 1.0) -> tuple[int, float]:
    """Republish every message on its topic; returns (messages, seconds)."""
    import rclpy
    from rclpy.duration import Duration
    from safeplan_interfaces.msg import Action, Intervention, PolicyInfo, Step
    from visualization_msgs.msg import MarkerArray

    from safeplan_shield.messaging.messages import QUEUE_DEPTH
    from safeplan_shield.nodes.ros_env import keep_dds_local
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    # as the sim offers scene_static: a late subscriber still gets the static markers
    static_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    types = {f"safeplan_interfaces/msg/{t.__name__}": t for t in (Step, Action, Intervention, PolicyInfo)}
    types["visualization_msgs/msg/MarkerArray"] = MarkerArray
    messages = sorted([*recording.messages, *recording.scene], key=lambda m: m.log_time_ns)
    keep_dds_local()
    rclpy.init(args=["safeplan_replay", *ros_args])
    node = rclpy.create_node("safeplan_replay")
    try:
        publishers = {}
        for message in messages:
            if message.topic not in publishers:
                if message.type not in types:
                    raise ValueError(f"{recording.path}: cannot republish type {message.type} on {message.topic}")
                qos = static_qos if message.topic.rsplit("/", 1)[-1] == "scene_static" else QUEUE_DEPTH
                publishers[message.topic] = node.create_publisher(types[message.type], message.topic, qos)
        time.sleep(start_delay)  # let subscribers discover the publishers
        started = time.monotonic()
        first = messages[0].log_time_ns if messages else 0
        for message in messages:
            if not fast:
                wait = (message.log_time_ns - first) / 1e9 - (time.monotonic() - started)
                if wait > 0:
                    time.sleep(wait)
            publishers[message.topic].publish(message.cdr)
        # Reliable readers still owed messages would lose them when the node goes (as `ros2 bag play
        # --wait-for-all-acked`): wait for every acknowledgement, at most ACK_TIMEOUT_S in all.
        deadline = time.monotonic() + ACK_TIMEOUT_S
        for publisher in publishers.values():
            publisher.wait_for_all_acked(Duration(seconds=max(0.0, deadline - time.monotonic())))
        return len(messages), time.monotonic() - started
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    argv = argv[:len(argv) - len(ros_args)]
    parser = argparse.ArgumentParser(prog="safeplan replay", description=__doc__.splitlines()[0])
    parser.add_argument("file", help="an episode .mcap written by recorder_node (or its .tmp if the recorder was killed)")
    parser.add_argument("--fast", action="store_true", help="publish as fast as possible instead of at the recorded rate")
    parser.add_argument("--delay", type=float, default=1.0, metavar="S",
                        help="seconds to wait for subscribers to discover the publishers before publishing (as ros2 bag "
                             "play's --delay; default 1)")
    parser.add_argument("--verify", action="store_true", help="re-simulate the recorded actions; report the largest divergence")
    parser.add_argument("--video", metavar="OUT.mp4", help="render the episode offscreen to an mp4 (MUJOCO_GL=egl)")
    parser.add_argument("--video-size", type=int, metavar="PX", help="square render size of the video, even, 16-480 (default: the task's render_size)")
    parser.add_argument("--plain", action="store_true", help="video without the danger zones, decisions and caption")
    parser.add_argument("--publish", action="store_true", help="also republish when --verify or --video is given")
    args = parser.parse_args(argv)
    if args.video_size is not None and not (16 <= args.video_size <= 480 and args.video_size % 2 == 0):
        print(f"safeplan replay: --video-size must be an even number of pixels from 16 to 480 (H.264), got {args.video_size}",
              file=sys.stderr)
        return 2
    if args.video:  # before anything imports mujoco, which reads MUJOCO_GL once
        os.environ.setdefault("MUJOCO_GL", "egl")
    from safeplan_sim.replay import read_recording, validate, verify
    try:
        if args.video and Path(args.video).exists():
            raise ValueError(f"{args.video} already exists; choose another --video path (nothing was overwritten)")
        recording = read_recording(args.file)
        validate(recording)
    except ValueError as error:
        print(f"safeplan replay: {error}", file=sys.stderr)
        return 2
    if recording.problem:
        print(f"safeplan replay: warning: {recording.problem}", file=sys.stderr)
    code = 0
    try:
        if args.verify or args.video:
            result = verify(recording, render_to=args.video, render_size=args.video_size, overlay=not args.plain)
            print(f"verify: {result.steps} steps re-simulated from the recorded seed; largest state divergence "
                  f"{result.max_obs:.3g} (reward {result.max_reward:.3g}, cost {result.max_cost:.3g}); "
                  f"{result.defaults} safe-default steps")
            if args.video:
                print(f"video: {args.video} ({result.steps + 1} frames)")
            if args.verify and max(result.max_obs, result.max_reward, result.max_cost) > VERIFY_TOLERANCE:
                code = 1
        if args.publish or not (args.verify or args.video):
            count, seconds = publish(recording, args.fast, ros_args, max(0.0, args.delay))
            topics = len({m.topic for m in (*recording.messages, *recording.scene)})
            print(f"replayed {count} messages on {topics} topics in {seconds:.2f} s")
    except (ValueError, RuntimeError) as error:
        print(f"safeplan replay: {str(error).splitlines()[0]}", file=sys.stderr)
        return 2
    except Exception as error:  # noqa: BLE001 - one line naming the file, never a traceback
        text = str(error).strip().splitlines()[0] if str(error).strip() else ""
        print(f"safeplan replay: {args.file}: {type(error).__name__}: {text}", file=sys.stderr)
        return 2
    return code
