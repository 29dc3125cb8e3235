"""Per-stream options beyond the paper: release_after (escape lock-in) and rank_horizon (H-step scores)."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplan_shield import DiscreteActions, Reason, SafetyShield, ShieldConfig

DANGER, SAFE = 0.9, 0.1


def locked_shield(**config):
    """D holds one recovery, action 1, so every other proposal in danger is REPLACED by 1."""
    shield = SafetyShield(1, DiscreteActions(3), ShieldConfig(**config))
    shield.record([0.0], 1, 1.0, DANGER, SAFE)
    shield.end_episode()
    return shield


def reasons(shield, proposals, stream=0):
    return [shield.decide(a, [0.0], DANGER, stream).reason.value for a in proposals]


def test_release_after_exactly_m_replacements_then_the_run_starts_again():
    shield = locked_shield(release_after=2)
    assert reasons(shield, [0] * 6) == ["replaced", "replaced", "released"] * 2
    first, second, third = (shield.decide(2, [0.0], DANGER) for _ in range(3))
    assert first == second == (1, Reason.REPLACED, 0, 1) and first.intervened
    assert third == (2, Reason.RELEASED, 0, 1) and not third.intervened  # executed as proposed
    assert shield.counts == {"not_in_danger": 0, "proposed_kept": 0, "replaced": 6, "no_candidate": 0, "released": 3}


def test_release_is_off_by_default():
    assert reasons(locked_shield(), [0] * 50) == ["replaced"] * 50


def test_leaving_danger_resets_the_run():
    shield = locked_shield(release_after=2)
    reasons(shield, [0, 0])
    assert shield.decide(0, [0.0], SAFE).reason is Reason.NOT_IN_DANGER
    assert reasons(shield, [0, 0, 0]) == ["replaced", "replaced", "released"]
    reasons(shield, [0, 0])
    assert not shield.record([0.0], 0, 0.0, DANGER, 0.5)  # c_{t+1} = c_hat: still in danger, no reset
    assert reasons(shield, [0]) == ["released"]


def test_a_recovery_resets_the_run():
    shield = locked_shield(release_after=2)
    reasons(shield, [0, 0])
    assert shield.record([0.0], 1, 1.0, DANGER, SAFE)
    assert reasons(shield, [0, 0, 0]) == ["replaced", "replaced", "released"]


@pytest.mark.parametrize("end", ["end_stream", "end_episode"])
def test_the_end_of_the_streams_episode_resets_the_run(end):
    shield = locked_shield(release_after=2)
    reasons(shield, [0, 0])
    getattr(shield, end)(0)
    assert reasons(shield, [0, 0, 0]) == ["replaced", "replaced", "released"]


def test_a_kept_proposal_breaks_the_run():
    shield = locked_shield(release_after=2)
    assert reasons(shield, [0, 1, 0, 0, 0]) == ["replaced", "proposed_kept", "replaced", "replaced", "released"]


def test_streams_keep_their_own_runs():
    shield = locked_shield(release_after=2)
    assert reasons(shield, [0, 0], stream=0) == ["replaced", "replaced"]
    assert reasons(shield, [0], stream=3) == ["replaced"]
    shield.end_stream(3)
    assert reasons(shield, [0], stream=0) == ["released"]
    assert reasons(shield, [0, 0, 0], stream=3) == ["replaced", "replaced", "released"]
    assert not shield.record([0.0], 0, 0.0, SAFE, SAFE, stream=0)  # stream 0 out of danger: stream 3 unaffected
    assert reasons(shield, [0, 0, 0], stream=3) == ["replaced", "replaced", "released"]


def recorder(horizon, stream=0):
    shield = SafetyShield(1, DiscreteActions(3), ShieldConfig(rank_horizon=horizon))

    def step(reward, cost=SAFE, next_cost=SAFE, feature=0.0, action=0, on=stream):
        return shield.record([feature], action, reward, cost, next_cost, stream=on)
    return shield, step


def stored(shield):
    view = shield.buffer.view()
    return [(f[0], int(a[0]), r) for f, a, r in zip(view.features.tolist(), view.actions.tolist(), view.rewards.tolist())]


def test_rank_horizon_one_scores_a_recovery_by_its_own_reward_at_once():
    shield, step = recorder(1)
    assert step(3.0, DANGER, SAFE, feature=2.0, action=1)
    assert stored(shield) == [(2.0, 1, 3.0)]
    (feature, action, score), = shield.last_stored
    assert (feature.tolist(), action.tolist(), score) == ([2.0], [1.0], 3.0)
    assert not step(5.0) and shield.last_stored == []


def test_rank_horizon_three_sums_the_recoverys_reward_and_the_next_two():
    shield, step = recorder(3)
    assert step(1.0, DANGER, SAFE, feature=1.0, action=1)  # a recovery, waiting for 2 more rewards
    assert not step(2.0, SAFE, DANGER)
    assert len(shield.buffer) == 0 and shield.last_stored == []
    assert step(4.0, DANGER, SAFE, feature=2.0, action=2)  # completes the first; a second one starts
    assert stored(shield) == [(1.0, 1, 7.0)] and [s for _, _, s in shield.last_stored] == [7.0]
    assert not step(8.0)
    assert not step(16.0)
    assert stored(shield) == [(1.0, 1, 7.0), (2.0, 2, 28.0)] and [s for _, _, s in shield.last_stored] == [28.0]


def test_end_stream_flushes_partial_sums_without_rebuilding():
    shield, step = recorder(3)
    step(1.0, DANGER, SAFE, feature=1.0, action=1)
    step(2.0, DANGER, DANGER)
    step(4.0, DANGER, SAFE, feature=2.0, action=2)  # the first completes here (7); the second waits
    shield.end_stream(0)
    assert stored(shield) == [(1.0, 1, 7.0), (2.0, 2, 4.0)] and [s for _, _, s in shield.last_stored] == [4.0]
    assert shield.n_clusters == 0  # not rebuilt: end_stream never clusters
    step(100.0)  # the next episode's rewards reach nothing
    shield.end_stream(0)
    assert shield.last_stored == [] and stored(shield)[-1] == (2.0, 2, 4.0)


def test_end_episode_with_a_stream_flushes_it_then_rebuilds():
    shield, step = recorder(3)
    step(1.0, DANGER, SAFE)
    shield.end_episode(0)
    assert stored(shield) == [(0.0, 0, 1.0)] and shield.n_clusters == 1 and len(shield.last_stored) == 1
    shield.end_episode()
    assert shield.last_stored == []


def test_streams_score_with_their_own_rewards():
    shield = SafetyShield(1, DiscreteActions(3), ShieldConfig(rank_horizon=2))
    assert shield.record([0.0], 1, 1.0, DANGER, SAFE, stream=0)
    assert shield.record([5.0], 2, 10.0, DANGER, SAFE, stream=1)
    assert not shield.record([0.0], 0, 100.0, SAFE, SAFE, stream=1)  # completes stream 1's tuple only
    assert stored(shield) == [(5.0, 2, 110.0)]
    assert not shield.record([0.0], 0, 2.0, SAFE, SAFE, stream=0)
    assert stored(shield) == [(5.0, 2, 110.0), (0.0, 1, 3.0)]


@pytest.mark.parametrize("call", [
    lambda s: s.decide(0, [0.0], DANGER, stream=-1), lambda s: s.record([0.0], 0, 0.0, DANGER, SAFE, stream=1.0),
    lambda s: s.end_stream(True), lambda s: s.end_episode("0")])
def test_a_bad_stream_is_rejected_with_one_line(call):
    shield = locked_shield()
    with pytest.raises(ValueError, match="stream must be an integer >= 0, got"):
        call(shield)


def test_a_bad_reward_for_a_waiting_recovery_changes_nothing():
    shield, step = recorder(2)
    step(1.0, DANGER, SAFE)
    with pytest.raises(ValueError, match="reward must be finite"):
        step(float("nan"))
    assert step(2.0) is False and stored(shield) == [(0.0, 0, 3.0)]


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 4), st.lists(st.tuples(st.booleans(), st.integers(-5, 5)), max_size=30))
def test_every_recovery_is_scored_by_the_next_h_rewards_of_its_episode(horizon, steps):
    """Each step is (is it a recovery, r_t); one episode, then end_stream."""
    shield, step = recorder(horizon)
    for recovery, reward in steps:
        step(float(reward), DANGER if recovery else SAFE, SAFE)
    shield.end_stream(0)
    rewards = [r for _, r in steps]
    expected = [sum(rewards[t:t + horizon]) for t, (recovery, _) in enumerate(steps) if recovery]
    assert shield.buffer.view().rewards.tolist() == expected
