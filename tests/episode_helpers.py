"""Record episodes the way the node graph does, without a ROS graph: LockstepSim -> batches -> EpisodeRecorder.

Each vectorised step becomes the batches the live topics carry (StepBatch, ActionBatch,
InterventionBatch, PolicyInfoBatch, built with safeplan_shield.messaging.messages); each batch is
split by copy and each copy's message serialised with rclpy, exactly as the recorder node
does, then handed to the core with its (copy, episode, step).
"""
import numpy as np
from rclpy.serialization import serialize_message

from safeplan_shield.messaging import messages as m
from safeplan_shield.core.shield import Reason
from safeplan_sim.lockstep import LockstepSim, is_final
from safeplan_sim.recorder import EpisodeRecorder


def store(recorder, topic, items, now, steps=False):
    for item in items:  # what RecorderNode's callback does with one batch
        recorder.add(topic, item.copy, item.episode, item.step, serialize_message(item), now,
                     steps and (item.terminated or item.truncated))


def record_episodes(folder, task="goal_nav", seed=3, episodes=1, max_steps=None, policy=None, skip_action_at=(),
                    max_episode_steps=None, copies=1, recorder=None, reason=None, replacement=None):
    """Run until ``episodes`` episodes have ended (over all copies) with ``policy(t) -> action`` (default:
    cycle 0..4), recording step, proposed/executed action, policy_info and intervention (replaced at
    steps 3, 10, 17, ...) as the recorder node would. ``skip_action_at``: step indices whose executed
    batch never comes (the sim's safe default runs). ``reason(step record) -> Reason`` replaces the
    intervention pattern (a REPLACED one still carries cluster 0, 2 candidates). ``replacement``: the action the
    shield executes at REPLACED steps (default: the proposal itself). Returns the finished files, sorted."""
    overrides = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    sim = LockstepSim(task, copies, seed, overrides)
    recorder = recorder or EpisodeRecorder(folder, custom_data={"task": task, "seed": seed, "copies": copies}, grace_ns=0)
    policy = policy or (lambda t: t % 5)
    clock = [0]

    def tick():
        clock[0] += 1_000_000
        return clock[0]

    batch, done = sim.reset(), 0
    while True:
        store(recorder, "/step", m.step_batch_message(batch).steps, tick(), steps=True)
        done += sum(is_final(r) for r in batch)
        if done >= episodes or (max_steps is not None and batch[0].step >= max_steps):
            break
        actions = [m.ActionRecord(r.episode, r.step, np.atleast_1d(np.asarray(policy(r.step), dtype=np.float64)), r.copy)
                   for r in batch]
        store(recorder, "/policy_info", m.policy_info_batch_message(
            [m.PolicyInfoRecord(r.episode, r.step, -1.6, 0.0, 0.0, 0, r.copy) for r in batch]).infos, tick())
        store(recorder, "/proposed_action", m.action_batch_message(actions).actions, tick())
        if batch[0].step in skip_action_at:
            batch = sim.apply_default()
            continue
        reasons = [reason(r) if reason is not None else Reason.REPLACED if r.step % 7 == 3 else Reason.NOT_IN_DANGER
                   for r in batch]
        executed = [a._replace(action=np.atleast_1d(np.asarray(replacement, dtype=np.float64)))
                    if replacement is not None and why is Reason.REPLACED else a for a, why in zip(actions, reasons)]
        store(recorder, "/executed_action", m.action_batch_message(executed).actions, tick())
        store(recorder, "/intervention", m.intervention_batch_message(
            [m.InterventionRecord(r.episode, r.step, reason, 0 if reason is Reason.REPLACED else -1,
                                  2 if reason is Reason.REPLACED else 0, a.action, e.action, r.copy)
             for r, a, e, reason in zip(batch, actions, executed, reasons)]).interventions, tick())
        batch = sim.apply(executed)
        assert batch is not None, sim.dropped
    recorder.close_all()
    sim.close()
    return sorted(recorder.finished)
