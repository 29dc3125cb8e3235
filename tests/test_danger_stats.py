"""DangerStats against hand-counted sequences (one copy unless stated)."""
import numpy as np

from safeplan_learner.learning.danger_stats import DangerStats


def run(stats, steps):
    """steps: (cost_t, replaced, cost_t1, ended) tuples for copy 0, or lists of them per copy."""
    for step in steps:
        rows = step if isinstance(step, list) else [step]
        costs, replaced, next_costs, ended = (np.array(column) for column in zip(*rows))
        stats.step(costs, replaced.astype(bool), next_costs, ended.astype(bool))
    return stats.epoch_counts()


def test_a_visit_recovered_by_a_replacement_within_the_horizon():
    stats = DangerStats(1, 0.5, horizon=5)
    counts = run(stats, [(0.0, 0, 0.6, 0), (0.6, 1, 0.7, 0), (0.7, 1, 0.6, 0), (0.6, 0, 0.2, 0), (0.2, 0, 0.0, 0)])
    assert counts == {"danger_visits": 1, "danger_steps": 3, "recovered_visits": 1,
                      "replacements_escaped": 2, "replacements_resolved": 2}


def test_a_replacement_expires_after_exactly_horizon_steps_in_danger():
    stats = DangerStats(1, 0.5, horizon=2)
    counts = run(stats, [(0.6, 1, 0.6, 0), (0.6, 0, 0.6, 0), (0.6, 0, 0.0, 0)])  # escape on its 3rd step: too late
    assert counts["replacements_escaped"] == 0 and counts["replacements_resolved"] == 1
    assert counts["danger_visits"] == 1 and counts["danger_steps"] == 3 and counts["recovered_visits"] == 1
    stats = DangerStats(1, 0.5, horizon=2)
    counts = run(stats, [(0.6, 1, 0.6, 0), (0.6, 0, 0.0, 0)])  # on its 2nd step: in time
    assert counts["replacements_escaped"] == 1 and counts["replacements_resolved"] == 1


def test_a_failure_ends_the_visit_unrecovered_and_resolves_its_replacements():
    stats = DangerStats(1, 0.5, horizon=5)
    counts = run(stats, [(0.6, 1, 0.8, 0), (0.8, 1, 1.0, 1)])
    assert counts == {"danger_visits": 1, "danger_steps": 2, "recovered_visits": 0,
                      "replacements_escaped": 0, "replacements_resolved": 2}
    assert run(stats, []) == {"danger_visits": 0, "danger_steps": 0, "recovered_visits": 0,
                              "replacements_escaped": 0, "replacements_resolved": 0}  # cleared


def test_copies_are_counted_apart():
    stats = DangerStats(2, 0.5, horizon=5)
    counts = run(stats, [[(0.6, 1, 0.0, 0), (0.0, 0, 0.6, 0)], [(0.0, 0, 0.0, 0), (0.6, 1, 0.9, 0)],
                         [(0.0, 0, 0.0, 1), (0.9, 0, 0.9, 1)]])
    assert counts == {"danger_visits": 2, "danger_steps": 3, "recovered_visits": 1,
                      "replacements_escaped": 1, "replacements_resolved": 2}
