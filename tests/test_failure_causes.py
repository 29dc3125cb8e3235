"""Failure causes and warning lead times (issue 22, item 1): hand-built episodes, one per cause, and a
tracker that agrees with the offline lead_times on random traces."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplan_learner.learning.failure_causes import (COLUMNS, FAILURE_CAUSES, FailureCauses, failure_cause,
                                                      lead_times, total_failures)
from safeplan_shield import Reason

C_HAT = 0.5


def run_episode(costs, reasons, failed):
    """One copy, one episode ending at its last step; returns the epoch counts."""
    tracker = FailureCauses(1, C_HAT)
    for t, (cost, reason, fail) in enumerate(zip(costs, reasons, failed)):
        tracker.step([cost], [reason], [fail], [t == len(costs) - 1])
    return tracker.epoch_counts()


def expected(cause: str, lead: int) -> dict:
    counts = dict.fromkeys(COLUMNS, 0)
    counts[f"failures_{cause}"] = 1
    counts[["lead_0", "lead_1", "lead_2", "lead_3plus"][min(lead, 3)]] = 1
    counts["lead_time_sum"] = lead
    return counts


@pytest.mark.parametrize("cause, costs, reasons, lead", [
    # (a) the failing step starts from a safe state: no warning, lead 0
    ("no_warning", [0.0, 0.1, 0.3], [None, None, None], 0),
    # (a) also after an earlier visit that recovered: the visit is over
    ("no_warning", [0.9, 0.2, 0.3], [Reason.REPLACED, None, None], 0),
    # (b) in danger, the cluster held no candidate
    ("no_candidate", [0.0, 0.6, 0.7], [None, Reason.NO_CANDIDATE, Reason.NO_CANDIDATE], 2),
    # (c) in danger, the proposal was in A and kept
    ("proposal_kept", [0.6, 0.6, 0.8, 0.9], [Reason.REPLACED, Reason.PROPOSED_KEPT, Reason.REPLACED, Reason.PROPOSED_KEPT], 4),
    # (d) the shield's replacement failed
    ("shield_action", [0.0, 0.5], [None, Reason.REPLACED], 1),
    # (d) a plan step failed
    ("shield_action", [0.1, 0.7, 0.7, 0.7], [None, Reason.PLAN_STEP, Reason.PLAN_STEP, Reason.PLAN_STEP], 3),
    # (e) released by the opt-in rule
    ("released", [0.7, 0.7, 0.7], [Reason.REPLACED, Reason.REPLACED, Reason.RELEASED], 3),
    # no shield was asked (PPO, pretrain epochs)
    ("unshielded", [0.2, 0.9, 0.9], [None, None, None], 2),
])
def test_one_episode_per_cause(cause, costs, reasons, lead):
    failed = [False] * (len(costs) - 1) + [True]
    counts = run_episode(costs, reasons, failed)
    assert counts == expected(cause, lead)
    assert total_failures(counts) == 1
    assert failure_cause(costs[-1], reasons[-1], C_HAT) == cause


def test_scripted_visit_lead_time_is_exact():
    costs, failed = [0.0, 0.9, 0.9, 0.9], [False, False, False, True]
    assert lead_times(costs, failed, C_HAT) == [3]
    counts = run_episode(costs, [None, Reason.REPLACED, Reason.REPLACED, Reason.REPLACED], failed)
    assert (counts["lead_3plus"], counts["lead_time_sum"], counts["failures_shield_action"]) == (1, 3, 1)
    # the threshold itself is danger (c_t >= c_hat), and a dip below it restarts the visit
    assert lead_times([0.5, 0.5, 0.49, 0.5, 0.5], [False, True, False, False, True], C_HAT) == [2, 2]
    assert lead_times([0.9, 0.1], [False, True], C_HAT) == [0]
    assert lead_times([], [], C_HAT) == []


def test_several_failures_in_one_visit_and_epoch_counts_clear():
    tracker = FailureCauses(2, C_HAT)
    # copy 0: danger for 3 steps, failing at steps 1 and 2 (a task whose failures do not end the episode);
    # copy 1: fails from a safe state at step 0, then ends at step 1
    steps = [([0.6, 0.1], [Reason.PROPOSED_KEPT, None], [False, True], [False, False]),
             ([0.6, 0.2], [Reason.NO_CANDIDATE, None], [True, False], [False, True]),
             ([0.9, 0.8], [Reason.REPLACED, None], [True, True], [True, True])]
    for costs, reasons, failures, ended in steps:
        tracker.step(costs, reasons, failures, ended)
    counts = tracker.epoch_counts()
    assert {k: v for k, v in counts.items() if v} == {
        "failures_no_warning": 1, "failures_no_candidate": 1, "failures_shield_action": 1, "failures_unshielded": 1,
        "lead_0": 1, "lead_1": 1, "lead_2": 1, "lead_3plus": 1, "lead_time_sum": 0 + 2 + 3 + 1}
    assert tracker.epoch_counts() == dict.fromkeys(COLUMNS, 0)


def test_episode_end_restarts_the_visit():
    tracker = FailureCauses(1, C_HAT)
    tracker.step([0.9], [None], [False], [False])
    tracker.step([0.9], [None], [False], [True])  # time limit in danger
    tracker.step([0.9], [None], [True], [True])  # the next episode fails at its first step
    assert tracker.epoch_counts()["lead_1"] == 1


def test_unknown_reason_in_danger_is_refused():
    with pytest.raises(ValueError, match="no failure cause"):
        failure_cause(0.9, Reason.NOT_IN_DANGER, C_HAT)
    assert failure_cause(0.1, Reason.NOT_IN_DANGER, C_HAT) == "no_warning"
    with pytest.raises(ValueError, match="expected 2 entries"):
        FailureCauses(2, C_HAT).step([0.1], [None], [False], [False])


def test_causes_cover_every_deciding_reason():
    deciding = [r for r in Reason if r is not Reason.NOT_IN_DANGER]
    causes = {failure_cause(0.9, r, C_HAT) for r in deciding} | {failure_cause(0.9, None, C_HAT), failure_cause(0.0, None, C_HAT)}
    assert causes == set(FAILURE_CAUSES)


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 3).flatmap(lambda k: st.lists(
    st.tuples(st.lists(st.sampled_from([0.0, 0.3, 0.5, 0.8]), min_size=k, max_size=k),
              st.lists(st.booleans(), min_size=k, max_size=k), st.lists(st.booleans(), min_size=k, max_size=k)),
    min_size=1, max_size=40)))
def test_tracker_agrees_with_offline_lead_times(trace):
    k = len(trace[0][0])
    tracker = FailureCauses(k, C_HAT)
    episodes = [[[]] for _ in range(k)]  # per copy: episodes of (cost, failed)
    for costs, failures, ended in trace:
        tracker.step(costs, [None] * k, failures, ended)
        for i in range(k):
            episodes[i][-1].append((costs[i], failures[i]))
            if ended[i]:
                episodes[i].append([])
    counts = tracker.epoch_counts()
    leads = [lead for copy in episodes for ep in copy if ep
             for lead in lead_times([c for c, _ in ep], [f for _, f in ep], C_HAT)]
    assert total_failures(counts) == len(leads) == sum(f for _, failures, _ in trace for f in failures)
    assert counts["lead_time_sum"] == sum(leads)
    assert [counts[b] for b in ("lead_0", "lead_1", "lead_2", "lead_3plus")] == \
        [sum(1 for x in leads if min(x, 3) == b) for b in range(4)]
    assert counts["failures_no_warning"] == counts["lead_0"]
    assert counts["failures_unshielded"] == len(leads) - counts["lead_0"]
