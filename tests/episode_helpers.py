"""Record episodes the way the node graph does, without ROS: LockstepSim -> EpisodeRecorder."""
import json

import numpy as np
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray, String

from safeplan_shield.wire import ActionRecord, pack_step
from safeplan_sim.lockstep import LockstepSim
from safeplan_sim.recorder import EpisodeRecorder


def cdr(values) -> bytes:
    return serialize_message(Float64MultiArray(data=[float(v) for v in values]))


def record_episodes(folder, task="goal_nav", seed=3, episodes=1, max_steps=None, policy=None, skip_action_at=(),
                    max_episode_steps=None):
    """Run ``episodes`` episodes of copy 0 with ``policy(t) -> action`` (default: cycle 0..4), recording
    step, executed_action, policy_info and intervention as the recorder node would (raw CDR)."""
    overrides = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    sim = LockstepSim(task, 1, seed, overrides)
    recorder = EpisodeRecorder(folder, custom_data={"task": task, "seed": seed, "copies": 1}, grace_ns=0)
    policy = policy or (lambda t: t % 5)
    clock = [0]

    def tick():
        clock[0] += 1_000_000
        return clock[0]

    record = sim.reset()[0]
    done = 0
    while done < episodes:
        recorder.add_array_cdr("/step", cdr(pack_step(record)), tick())
        if record.terminated or record.truncated:
            done += 1
            record = sim.current[0]  # the next episode's first record
            continue
        if max_steps is not None and record.step >= max_steps:
            break
        action = np.atleast_1d(np.asarray(policy(record.step), dtype=np.float64))
        recorder.add_array_cdr("/policy_info", cdr([record.episode, record.step, -1.6, 0.0, 0.0, 0]), tick())
        if record.step in skip_action_at:
            records = sim.apply_default(0)
        else:
            recorder.add_array_cdr("/executed_action", cdr([record.episode, record.step, *action]), tick())
            if record.step % 7 == 3:
                text = json.dumps({"episode": record.episode, "step": record.step, "reason": "replaced"})
                recorder.add_text_cdr("/intervention", serialize_message(String(data=text)), tick())
            records = sim.apply(ActionRecord(record.episode, record.step, action))
        record = records[0]
    recorder.close_all()
    sim.close()
    return sorted(recorder.finished)
