"""Failure causes of recorded episodes (issue 22): the node graph's counterpart of the trainer's columns. No rclpy.

An episode file (``episodes.load_episode``'s rules: complete, valid) holds the states s_0..s_T
with c_t, and, from a shield node, one Intervention per decided step t with its Reason. Its
failure is the transition from s_{T-1} (terminated with c_T >= 1, as ``EpisodeRollout.failure``).
Each step t is fed to ``FailureCauses`` with c_t and the reason of step t's Intervention: none
recorded (no shield node, or the sim's safe default ran) or NOT_IN_DANGER (the shield saw a safe
state) counts as "no shield was asked", so such a failure in danger is ``unshielded``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from safeplan_shield import Reason
from safeplan_sim.mcap_io import REASON_NAMES, decode_message, read_file

from ..learning.failure_causes import FailureCauses


def episode_trace(path) -> tuple[np.ndarray, list, np.ndarray]:
    """(costs (T,): c_t of s_0..s_{T-1}, reasons: T entries, Reason or None, failed (T,) bool) of one complete
    episode file. ValueError (one line) for a file ``mcap_io`` refuses or one without contiguous steps and a
    final step; ``episodes.load_episode`` validates the rest (sizes, actions) for training."""
    costs, reasons, failed, _ = _trace(path)
    return costs, reasons, failed


def _trace(path) -> tuple[np.ndarray, list, np.ndarray, int]:
    """``episode_trace`` plus the episode's shield replacements (REPLACED decisions, as EpisodeRollout counts)."""
    file = read_file(Path(path))
    steps, reasons = {}, {}
    for raw in file.messages:
        value, topic = decode_message(file.path, raw), raw.topic.rsplit("/", 1)[-1]
        if topic == "step":
            steps[value.step] = value
        elif topic == "intervention":
            reasons.setdefault(value.step, Reason(REASON_NAMES[value.reason]))
    final = max(steps, default=-1)
    if sorted(steps) != list(range(final + 1)) or not (steps[final].terminated or steps[final].truncated):
        raise ValueError(f"{file.path}: not a complete episode (steps 0..T with a final step)")
    costs = np.array([steps[t].cost for t in range(final)], dtype=float)
    failed = np.zeros(final, dtype=bool)
    if final and steps[final].failed:
        failed[-1] = True
    shown = [reasons.get(t) for t in range(final)]
    replaced = sum(r is Reason.REPLACED for r in shown)
    return costs, [None if r is Reason.NOT_IN_DANGER else r for r in shown], failed, replaced


def count_episodes(paths, danger_threshold: float) -> dict:
    """FailureCauses' counts over the episode files ``paths``, plus ``danger_steps`` (steps taken from a state
    with c_t >= c_hat), ``failures`` (their sum over the causes), ``episodes`` (the files counted), ``steps``
    and ``interventions`` (shield replacements) in them, and ``skipped_files`` (those ``episode_trace``
    refused): every count over the same set of episodes."""
    causes, danger_steps, episodes, skipped = FailureCauses(1, danger_threshold), 0, 0, 0
    steps = interventions = 0
    for path in paths:
        try:
            costs, reasons, failed, replaced = _trace(path)
        except ValueError:
            skipped += 1
            continue
        episodes += 1
        steps, interventions = steps + costs.size, interventions + replaced
        danger_steps += int(np.sum(costs >= danger_threshold))
        for t in range(costs.size):
            causes.step(costs[t:t + 1], reasons[t:t + 1], failed[t:t + 1], [t == costs.size - 1])
    counts = causes.epoch_counts()
    failures = sum(v for k, v in counts.items() if k.startswith("failures_"))
    return {"episodes": episodes, "skipped_files": skipped, "steps": steps, "failures": failures,
            "interventions": interventions, "danger_steps": danger_steps, **counts}
