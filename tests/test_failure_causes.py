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


CROWDED = {"task.n_traps": 20, "task.trap_size": 0.3, "task.danger_radius": 0.3, "task.max_episode_steps": 100}


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """A tiny goal_nav PPO-Buffer run among crowded traps: one plain pretrain epoch, then 4 shielded epochs."""
    from safeplan_learner.commands.train import train
    out = tmp_path_factory.mktemp("causes") / "run"
    overrides = {"train.steps_per_epoch": 800, "train.n_envs": 4, "train.pretrain_epochs": 1, **CROWDED}
    return out, train("goal_nav", "ppo_buffer", 4000, 0, out, overrides=overrides, quiet=True)


def test_causes_sum_to_the_failures_of_a_real_short_run(short_run):
    """Every epoch's causes and lead bins sum to its failures, and over the run to ``cumulative_failures``."""
    import csv

    out, summary = short_run
    with (out / "metrics.csv").open() as stream:
        rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(stream)]
    assert len(rows) == 5
    before = 0
    for row in rows:
        failures = row["cumulative_failures"] - before
        before = row["cumulative_failures"]
        assert sum(row[f"failures_{cause}"] for cause in FAILURE_CAUSES) == failures
        assert sum(row[b] for b in ("lead_0", "lead_1", "lead_2", "lead_3plus")) == failures
        assert row["lead_0"] == row["failures_no_warning"]
        shielded = row["epoch"] > 1
        assert (row["failures_unshielded"] == 0) if shielded else \
            (row["failures_unshielded"] + row["failures_no_warning"] == failures)
    assert summary["cumulative_failures"] == rows[-1]["cumulative_failures"] > 0
    shielded_causes = ("no_warning", "no_candidate", "proposal_kept", "shield_action", "released")
    assert sum(row[f"failures_{cause}"] for row in rows[1:] for cause in shielded_causes) > 0


@pytest.mark.parametrize("shield", [True, False])
def test_evaluate_accounts_every_test_time_failure(short_run, shield):
    from safeplan_learner.experiments.evaluate import evaluate
    out, _ = short_run
    result = evaluate(out / "checkpoint.pt", 6, shield=shield)
    assert result["failures"] == sum(result[f"failures_{cause}"] for cause in FAILURE_CAUSES) \
        == sum(result[b] for b in ("lead_0", "lead_1", "lead_2", "lead_3plus"))
    assert result["failures"] >= round(result["failure_rate"] * 6) > 0  # a failing episode fails at least once
    assert result["failures_no_warning"] == result["lead_0"]
    assert result["danger_steps"] >= result["failures"] - result["failures_no_warning"]
    if shield:
        assert result["failures_unshielded"] == 0
    else:
        assert result["failures_unshielded"] == result["failures"] - result["failures_no_warning"]
        assert result["interventions"] == 0


def test_recorded_episodes_are_accounted_as_the_graph_summary_counts_them(tmp_path):
    """The node graph's summary: a recorded goal_nav episode driven into a trap, the shield (scripted here)
    keeping every proposal in danger. One failure, proposal_kept, with the lead read off the recorded costs."""
    from episode_helpers import record_episodes

    from safeplan_learner.commands.graph import graph_failure_causes
    from safeplan_learner.recorded.episodes import load_episode

    def kept_in_danger(record):
        return Reason.PROPOSED_KEPT if record.cost >= C_HAT else Reason.NOT_IN_DANGER

    for seed in range(10):  # a world where always turning (action 2) runs into a trap within 120 steps
        files = record_episodes(tmp_path / f"s{seed}", seed=seed, policy=lambda t: 2, max_episode_steps=120,
                                reason=kept_in_danger)
        episode = load_episode(files[0], _feature_size(), np.array([0.0]))
        if episode.failure:
            break
    else:
        pytest.fail("no recorded goal_nav episode failed")
    # c_1..c_T recorded; the steps with c_t >= c_hat that end at the failing step T-1 (c_0 = 0 at a reset)
    lead = 0
    for cost in episode.costs[-2::-1]:
        if cost < C_HAT:
            break
        lead += 1
    counts = graph_failure_causes("goal_nav", files + [tmp_path / "missing_episode_0.mcap"])
    assert lead >= 1
    assert counts == {**expected("proposal_kept", lead), "episodes": 1, "skipped_files": 1, "failures": 1,
                      "danger_steps": int(np.sum(episode.costs[:-1] >= C_HAT)), "steps": episode.length,
                      "interventions": episode.interventions}


def _feature_size() -> int:
    import safeplan_sim
    env = safeplan_sim.make_task("goal_nav").unwrapped
    size = env.feature_size
    env.close()
    return size


def test_report_table_shows_the_causes_and_na_for_old_runs():
    from safeplan_learner.experiments.grids import RunSpec
    from safeplan_learner.experiments.report import failure_cause_table

    new = RunSpec("goal_nav", "ppo_buffer", 0, 1000, 2)
    old = RunSpec("goal_nav", "ppo", 0, 1000, 2)
    rows = [{"failures_no_warning": "1", "failures_no_candidate": "0", "failures_proposal_kept": "2",
             "failures_shield_action": "3", "failures_released": "0", "failures_unshielded": "0", "lead_3plus": "3",
             "danger_steps": "40", "interventions": "7"},
            {"failures_no_warning": "0", "failures_no_candidate": "1", "failures_proposal_kept": "0",
             "failures_shield_action": "1", "failures_released": "0", "failures_unshielded": "0", "lead_3plus": "1",
             "danger_steps": "20", "interventions": "5"}]
    results = {new.key: {"rows": rows, "train": {"cumulative_failures": 8}, "eval": {"cost_mean": 1.5}},
               old.key: {"rows": [{"danger_steps": "9", "interventions": "0"}], "train": {"cumulative_failures": 4},
                         "eval": {"cost_mean": 3.25}}}
    lines = failure_cause_table(results, [new, old], ["goal_nav"])
    assert lines[2:] == ["| Goal Navigation | PPO | 4.0 | n/a | n/a | n/a | n/a | n/a | n/a | 9 | 0 | n/a | 3.25 |",
                         "| Goal Navigation | PPO+Buffer | 8.0 | 1.0 | 1.0 | 2.0 | 4.0 | 0.0 | 0.0 | 60 | 12 | 0.50 | 1.50 |"]
    assert all(line.count("|") == lines[0].count("|") for line in lines)


def test_a_run_from_before_the_causes_resumes_and_reads(tmp_path):
    """metrics.csv written before the cause columns existed: read_metrics reads it, a resumed run appends rows
    with the causes (the old rows' cells stay empty), and the learning bench's reader skips the empty cells."""
    import csv
    import importlib.util
    from pathlib import Path

    from safeplan_learner.commands.train import train
    from safeplan_learner.learning.trainer import read_metrics
    run, overrides = tmp_path / "run", {"train.steps_per_epoch": 200, "train.n_envs": 2}
    train("survival_nav", "ppo", 200, 0, run, overrides=overrides, quiet=True)
    with (run / "metrics.csv").open() as stream:
        rows = list(csv.DictReader(stream))
    old_columns = [c for c in rows[0] if c not in COLUMNS]
    with (run / "metrics.csv").open("w", newline="") as stream:
        writer = csv.DictWriter(stream, fieldnames=old_columns, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    assert "failures_no_warning" not in read_metrics(run / "metrics.csv")[0]
    train("survival_nav", "ppo", 400, 0, run, resume=True, overrides=overrides, quiet=True)
    first, second = read_metrics(run / "metrics.csv")
    assert first["failures_no_warning"] == "" and second["failures_no_warning"].isdigit()
    spec = importlib.util.spec_from_file_location("learning_bench", Path(__file__).parents[1] / "bench/learning_bench.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    loaded = bench.load(run)
    assert "failures_unshielded" not in loaded[0] and total_failures(loaded[1]) == \
        loaded[1]["cumulative_failures"] - loaded[0]["cumulative_failures"]
