"""Failure accounting (issue 22, item 1): one cause and one warning lead time per failure. Pure: no rclpy.

A failure is the ``failures`` flag of one task copy at one step: the transition from s_t
failed. Its cause is read from that step t alone, in this order:

* ``no_warning`` (a): c_t < c_hat. The failing step started from a safe state, so the shield
  was never asked (Algorithm 1, line 8 is false): the danger ring gave no warning.
* c_t >= c_hat and the shield decided step t (Algorithm 1, lines 8-10), by its Reason:
  ``no_candidate`` (b) NO_CANDIDATE: D or the nearest cluster held nothing, a_t executed;
  ``proposal_kept`` (c) PROPOSED_KEPT: a_t was in the cluster's candidate set A and was kept;
  ``shield_action`` (d) REPLACED or PLAN_STEP: the shield's replacement (line 10) or a
  stored plan's step was executed and failed;
  ``released`` (e) RELEASED: an opt-in release rule (beyond the paper) let a_t through.
* ``unshielded``: c_t >= c_hat and no shield was asked (PPO and the other unshielded
  algorithms, a buffer run's pretrain epochs, an evaluation with the shield off).

The warning lead time of a failure at step t is the number of consecutive steps with
c >= c_hat that end at t: the first danger step of the visit counts 1, and a ``no_warning``
failure has lead 0. A visit (and so the count) restarts at every episode end.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from safeplan_shield import Reason

FAILURE_CAUSES = ("no_warning", "no_candidate", "proposal_kept", "shield_action", "released", "unshielded")
LEAD_BINS = ("lead_0", "lead_1", "lead_2", "lead_3plus")  # failures by lead time; the last bin is lead >= 3
COLUMNS = [f"failures_{cause}" for cause in FAILURE_CAUSES] + list(LEAD_BINS) + ["lead_time_sum"]

REASON_CAUSES = {Reason.NO_CANDIDATE: "no_candidate", Reason.PROPOSED_KEPT: "proposal_kept",
                 Reason.REPLACED: "shield_action", Reason.PLAN_STEP: "shield_action", Reason.RELEASED: "released"}


def failure_cause(cost: float, reason: Reason | None, threshold: float) -> str:
    """The cause of a failure of the step taken from a state of cost c_t = ``cost``, decided by the shield with
    ``reason`` (None: no shield was asked). ValueError for a dangerous step whose reason has no cause (e.g.
    NOT_IN_DANGER, which means the shield's c_hat is not ``threshold``, or a Reason this table does not know)."""
    if not cost >= threshold:  # c_t < c_hat (NaN counts as safe, as in Algorithm 1 line 8)
        return "no_warning"
    if reason is None:
        return "unshielded"
    try:
        return REASON_CAUSES[reason]
    except KeyError:
        raise ValueError(f"a failure in danger (c_t = {cost} >= {threshold}) decided with reason {reason!r}: "
                         f"no failure cause for it (REASON_CAUSES)") from None


def lead_bin(lead: int) -> str:
    return LEAD_BINS[min(int(lead), 3)]


def lead_times(costs: Sequence[float], failed: Sequence[bool], threshold: float) -> list[int]:
    """The lead time of every failure of one episode, in step order. ``costs`` (T,): c_t of the state step t
    was taken from; ``failed`` (T,) bool: step t failed. E.g. costs [0, 0.9, 0.9, 0.9], failing at step 3,
    threshold 0.5: [3]."""
    costs, failed = np.asarray(costs, dtype=float).reshape(-1), np.asarray(failed, dtype=bool).reshape(-1)
    if costs.shape != failed.shape:
        raise ValueError(f"costs and failed must have the same length, got {costs.size} and {failed.size}")
    leads, run = [], 0
    for cost, fail in zip(costs.tolist(), failed.tolist()):
        run = run + 1 if cost >= threshold else 0
        if fail:
            leads.append(run)
    return leads


def empty_counts() -> dict:
    return dict.fromkeys(COLUMNS, 0)


class FailureCauses:
    """Failure causes and lead times over K task copies stepping together; ``epoch_counts`` returns and clears
    the totals. Every copy's open danger visit is carried from step to step and dropped at its episode's end."""

    def __init__(self, n_envs: int, danger_threshold: float):
        self.n_envs, self.threshold = int(n_envs), float(danger_threshold)
        self._run = np.zeros(self.n_envs, dtype=np.int64)  # (K,): consecutive danger steps up to the last step
        self._counts = empty_counts()

    def step(self, costs, reasons: Sequence[Reason | None], failures, ended) -> None:
        """One vectorised step t. ``costs`` (K,): c_t (of s_t, before the step); ``reasons`` K entries: the
        shield's Reason for step t, None where no shield was asked; ``failures`` (K,) bool: the transition
        from s_t failed; ``ended`` (K,) bool: the episode ended at this step (failure, time limit or cut)."""
        costs = np.asarray(costs, dtype=float).reshape(-1)
        failures, ended = np.asarray(failures, dtype=bool).reshape(-1), np.asarray(ended, dtype=bool).reshape(-1)
        if not (costs.size == failures.size == ended.size == len(reasons) == self.n_envs):
            raise ValueError(f"expected {self.n_envs} entries each, got costs {costs.size}, reasons {len(reasons)}, "
                             f"failures {failures.size}, ended {ended.size}")
        danger = costs >= self.threshold
        self._run = np.where(danger, self._run + 1, 0)
        for k in np.flatnonzero(failures).tolist():
            self.add(failure_cause(costs[k], reasons[k], self.threshold), int(self._run[k]))
        self._run[ended] = 0

    def add(self, cause: str, lead: int) -> None:
        """Count one failure of ``cause`` with warning lead time ``lead``."""
        self._counts[f"failures_{cause}"] += 1
        self._counts[lead_bin(lead)] += 1
        self._counts["lead_time_sum"] += int(lead)

    def epoch_counts(self) -> dict:
        """Totals since the last call: ``failures_<cause>`` for every cause of FAILURE_CAUSES (they sum to the
        failures), ``lead_0`` .. ``lead_3plus`` (failures by lead time) and ``lead_time_sum``."""
        counts, self._counts = self._counts, empty_counts()
        return counts


def total_failures(counts: dict) -> int:
    """The failures a counts dict holds (the sum over causes; missing columns, as in old metrics files, count 0)."""
    return int(sum(float(counts.get(f"failures_{cause}") or 0) for cause in FAILURE_CAUSES))
