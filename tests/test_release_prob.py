"""release_prob (beyond the paper): a replacement lets the proposal through when a hashed draw falls under p."""
import numpy as np
import pytest

from safeplan_shield import DiscreteActions, Reason, SafetyShield, ShieldConfig
from safeplan_shield.core.shield import release_draw


def shield_with(prob, seed=0):
    shield = SafetyShield(2, DiscreteActions(5), ShieldConfig(release_prob=prob, seed=seed))
    for feature, action in ([0, 0], 1), ([0, 1], 1), ([10, 10], 3), ([10, 11], 3):
        shield.record(feature, action, 0.5, cost=0.7, next_cost=0.1)
    shield.end_episode()
    return shield


def test_the_draw_is_a_pure_function_of_seed_feature_and_proposal_and_uniform():
    feature, proposed = np.array([0.25, 0.5], np.float32), np.array([2.0])
    assert release_draw(0, feature, proposed) == release_draw(0, feature.copy(), proposed.copy())
    assert release_draw(0, feature, proposed) != release_draw(1, feature, proposed)
    assert release_draw(0, feature, proposed) != release_draw(0, feature, np.array([4.0]))
    draws = np.array([release_draw(0, np.array([i, 0.0], np.float32), proposed) for i in range(4000)])
    assert 0.0 <= draws.min() and draws.max() < 1.0
    assert abs(draws.mean() - 0.5) < 0.02 and abs((draws < 0.2).mean() - 0.2) < 0.02


def test_a_replacement_is_released_exactly_when_its_draw_is_under_p():
    shield = shield_with(0.3)
    decisions = []
    for i in range(300):
        feature = np.array([0.0, i / 300.0], np.float32)
        decision = shield.decide(0, feature, cost=0.9, stream=i % 3)  # 0 is never in A = {1}: always replaced first
        expected_release = release_draw(0, feature, np.array([0.0])) < 0.3
        assert decision.reason is (Reason.RELEASED if expected_release else Reason.REPLACED)
        assert decision.action == (0 if expected_release else 1)
        assert not (decision.reason is Reason.RELEASED and decision.intervened)
        decisions.append(decision.reason)
    assert 60 <= decisions.count(Reason.RELEASED) <= 120
    assert shield.counts["released"] == decisions.count(Reason.RELEASED)


def test_kept_and_safe_decisions_are_never_released_and_p_zero_is_the_paper():
    shield = shield_with(0.99)
    for i in range(50):
        feature = [0.0, i / 50.0]
        assert shield.decide(1, feature, cost=0.9).reason is Reason.PROPOSED_KEPT
        assert shield.decide(0, feature, cost=0.1).reason is Reason.NOT_IN_DANGER
    paper = shield_with(0.0)
    assert all(paper.decide(0, [0.0, i / 50.0], cost=0.9).reason is Reason.REPLACED for i in range(50))


@pytest.mark.parametrize("bad", [-0.1, 1.0, float("nan"), float("inf"), "0.2", True])
def test_bad_release_probabilities_are_rejected_in_one_line(bad):
    with pytest.raises(ValueError, match=r"release_prob must be a finite number in \[0, 1\)"):
        ShieldConfig(release_prob=bad).validate()
