"""Multi-step recovery plans (plan_horizon > 1, beyond the paper): exact tests and properties."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplan_shield import DiscreteActions, GridActions, Reason, SafetyShield, ShieldConfig
from safeplan_shield.core.persistence import BufferFileError
from safeplan_shield.core.shield import CONFIG_LIMITS

DANGER, SAFE = 0.9, 0.1


def visit(shield, rows, stream=0):
    """Record one danger visit of (feature, action, reward) rows that ends in a recovery."""
    for i, (feature, action, reward) in enumerate(rows):
        shield.record(feature, action, reward, DANGER, SAFE if i == len(rows) - 1 else DANGER, stream=stream)


def four_plan_shield(**config):
    """Plans 0-1 start near 0, plans 2-3 near 10 (sqrt(4) = 2 plan clusters, and 2 one-step clusters).

    plan 0: actions 1, 2, 3 from b = 0.0, return 3;  plan 1: actions 4, 0 from 0.1, return 4 (best near 0);
    plan 2: actions 0, 0, 0 from 10.0, return 0;     plan 3: action 2 from 10.1, return 0 (ties plan 2).
    """
    shield = SafetyShield(1, DiscreteActions(5), ShieldConfig(plan_horizon=3, **config))
    visit(shield, [([0.0], 1, 1.0), ([0.2], 2, 1.0), ([0.4], 3, 1.0)])
    visit(shield, [([0.1], 4, 5.0), ([0.3], 0, -1.0)])
    visit(shield, [([10.0], 0, 0.0), ([10.2], 0, 0.0), ([10.4], 0, 0.0)])
    visit(shield, [([10.1], 2, 0.0)])
    shield.end_episode()
    return shield


def plan_fields(decision):
    return (decision.action, decision.reason, decision.plan_id, decision.plan_step)


# -- configuration -------------------------------------------------------------------------
def test_plan_horizon_is_validated_and_bounded():
    assert ShieldConfig().plan_horizon == 1 and CONFIG_LIMITS["plan_horizon"] == (1, None)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="plan_horizon must be an integer >= 1"):
            ShieldConfig(plan_horizon=bad).validate()


def test_default_shield_has_no_plan_reason_in_its_counts():
    assert "plan_step" not in SafetyShield(1, DiscreteActions(3)).counts
    assert SafetyShield(1, DiscreteActions(3), ShieldConfig(plan_horizon=2)).counts["plan_step"] == 0


def test_decisions_without_plans_still_equal_plain_four_tuples():
    shield = SafetyShield(1, DiscreteActions(3))
    decision = shield.decide(2, [0.0], DANGER)
    assert decision == (2, Reason.NO_CANDIDATE, -1, 0) and not decision != (2, Reason.NO_CANDIDATE, -1, 0)
    assert (decision.plan_id, decision.plan_step, decision.intervened) == (-1, -1, False)


# -- storage ---------------------------------------------------------------------------------
@pytest.mark.parametrize("length", [1, 2, 3, 4, 5])
def test_a_recovering_visit_stores_its_last_h_actions_start_feature_and_return(length):
    shield = SafetyShield(1, DiscreteActions(5), ShieldConfig(plan_horizon=3))
    shield.record([0.9], 0, 7.0, SAFE, SAFE)  # not in danger: never part of a plan
    rows = [([0.1 * i], i % 5, float(i + 1)) for i in range(length)]
    visit(shield, rows)
    kept = min(3, length)
    plans = shield.plans.view()
    assert len(shield.plans) == 1 and plans.lengths.tolist() == [kept]
    assert plans.actions[0, :kept, 0].tolist() == [float(i % 5) for i in range(length - kept, length)]
    assert plans.actions[0, kept:].tolist() == [[0.0]] * (3 - kept)  # padding
    assert plans.features[0].tolist() == [np.float32(0.1 * (length - kept))]
    assert plans.returns.tolist() == [float(sum(range(length - kept + 1, length + 1)))]
    # the one-step tuple is stored exactly as before
    assert shield.buffer.view().actions.tolist() == [[float((length - 1) % 5)]]
    assert shield.buffer.view().rewards.tolist() == [float(length)]


def test_visits_are_per_stream_and_unfinished_visits_store_nothing():
    shield = SafetyShield(1, DiscreteActions(5), ShieldConfig(plan_horizon=3))
    shield.record([0.0], 1, 1.0, DANGER, DANGER, stream=0)
    shield.record([5.0], 2, 2.0, DANGER, DANGER, stream=1)
    shield.record([0.1], 3, 3.0, DANGER, SAFE, stream=0)
    shield.end_episode(1)  # stream 1's visit never recovered
    plans = shield.plans.view()
    assert plans.lengths.tolist() == [2] and plans.actions[0, :2, 0].tolist() == [1.0, 3.0]
    assert plans.returns.tolist() == [4.0] and shield.last_stored_plans == []
    shield.record([5.1], 4, 1.0, DANGER, SAFE, stream=1)
    assert shield.last_stored_plans == [1] and shield.plans.view().lengths.tolist() == [2, 1]


def test_a_bad_step_in_danger_changes_nothing():
    shield = SafetyShield(1, DiscreteActions(5), ShieldConfig(plan_horizon=3))
    shield.record([0.0], 1, 1.0, DANGER, DANGER)
    with pytest.raises(ValueError):
        shield.record([0.0], 7, 1.0, DANGER, SAFE)  # action outside Discrete(5)
    with pytest.raises(ValueError):
        shield.record([0.0], 1, float("nan"), DANGER, SAFE)
    shield.record([0.1], 2, 1.0, DANGER, SAFE)
    assert shield.plans.view().actions[0, :2, 0].tolist() == [1.0, 2.0]


# -- acting on plans -----------------------------------------------------------------------
def test_plan_clusters_are_the_two_groups():
    shield = four_plan_shield()
    index = shield._plan_index
    assert index.labels[0] == index.labels[1] != index.labels[2] == index.labels[3]


def test_a_proposal_that_starts_a_plan_of_its_cluster_is_kept():
    shield = four_plan_shield()
    near = shield._plan_index.labels[0]
    assert shield.decide(1, [0.05], DANGER) == (1, Reason.PROPOSED_KEPT, near, 2)
    assert shield.decide(4, [0.05], DANGER) == (4, Reason.PROPOSED_KEPT, near, 2)


def test_the_best_plan_runs_step_by_step_then_runs_out():
    shield = four_plan_shield()
    near = int(shield._plan_index.labels[1])
    first = shield.decide(0, [0.05], DANGER)
    assert first == (4, Reason.PLAN_STEP, near, 2, 1, 0, True) and first.intervened
    second = shield.decide(0, [0.2], DANGER)  # the proposal is the plan's action: no intervention
    assert second == (0, Reason.PLAN_STEP, near, 2, 1, 1, False) and not second.intervened
    # plan 1 has 2 steps: the third dangerous step falls back to Algorithm 2 over D
    # (D near 0: (0.4, a=3, r=1) and (0.3, a=0, r=-1); proposal 1 is not there -> 3)
    third = shield.decide(1, [0.3], DANGER)
    assert plan_fields(third) == (3, Reason.REPLACED, -1, -1)
    assert shield.plan_abandoned == {"danger_ended": 0, "ran_out": 1, "left_cluster": 0, "episode_ended": 0,
                                     "buffer_loaded": 0}
    assert plan_fields(shield.decide(0, [0.05], DANGER)) == (4, Reason.PLAN_STEP, 1, 0)  # a new plan starts
    assert shield.counts["plan_step"] == 3 and shield.counts["replaced"] == 1


def test_ranking_takes_the_largest_return_and_the_lowest_id_on_ties():
    shield = four_plan_shield()
    assert plan_fields(shield.decide(0, [0.0], DANGER)) == (4, Reason.PLAN_STEP, 1, 0)  # return 4 beats 3
    assert plan_fields(shield.decide(1, [10.05], DANGER, stream=1)) == (0, Reason.PLAN_STEP, 2, 0)  # 0 = 0: plan 2


def test_danger_ending_abandons_the_plan_at_record_and_at_decide():
    shield = four_plan_shield()
    shield.decide(0, [0.05], DANGER)
    shield.record([0.05], 4, 0.0, DANGER, SAFE)
    assert shield.plan_abandoned["danger_ended"] == 1
    assert plan_fields(shield.decide(0, [0.05], DANGER)) == (4, Reason.PLAN_STEP, 1, 0)  # starts afresh
    assert plan_fields(shield.decide(2, [0.05], SAFE)) == (2, Reason.NOT_IN_DANGER, -1, -1)
    assert shield.plan_abandoned["danger_ended"] == 2
    assert plan_fields(shield.decide(0, [0.05], DANGER)) == (4, Reason.PLAN_STEP, 1, 0)


def test_leaving_the_plan_cluster_abandons_it_and_falls_back_to_one_step():
    shield = four_plan_shield()
    shield.decide(0, [0.05], DANGER)
    # D near 10: (10.4, a=0, r=0) stored before (10.1, a=2, r=0): the tie goes to action 0
    fallback = shield.decide(1, [10.05], DANGER)
    assert plan_fields(fallback) == (0, Reason.REPLACED, -1, -1)
    assert shield.plan_abandoned["left_cluster"] == 1
    assert plan_fields(shield.decide(1, [10.05], DANGER)) == (0, Reason.PLAN_STEP, 2, 0)


def test_episode_end_and_streams():
    shield = four_plan_shield()
    shield.decide(0, [0.05], DANGER, stream=0)
    assert plan_fields(shield.decide(1, [10.0], DANGER, stream=1)) == (0, Reason.PLAN_STEP, 2, 0)
    assert plan_fields(shield.decide(3, [0.2], DANGER, stream=0)) == (0, Reason.PLAN_STEP, 1, 1)
    shield.end_episode(1)
    assert shield.plan_abandoned["episode_ended"] == 1
    assert plan_fields(shield.decide(3, [10.0], DANGER, stream=1)) == (0, Reason.PLAN_STEP, 2, 0)  # afresh
    assert plan_fields(shield.decide(1, [0.3], DANGER, stream=0)) == (3, Reason.REPLACED, -1, -1)  # ran out


def test_brute_force_plan_clusters_are_distinct_start_features():
    shield = four_plan_shield(cluster_rule="brute_force")
    assert shield._plan_index.labels.tolist() == [0, 1, 2, 3]
    assert plan_fields(shield.decide(0, [0.0], DANGER)) == (1, Reason.PLAN_STEP, 0, 0)  # plan 0 alone at 0.0
    assert plan_fields(shield.decide(3, [0.04], DANGER)) == (2, Reason.PLAN_STEP, 0, 1)
    # nearest start is now 0.1 (plan 1's own cluster): plan 0 is left; D's nearest tuple (0.3, a=0) decides
    assert plan_fields(shield.decide(3, [0.09], DANGER)) == (0, Reason.REPLACED, -1, -1)
    assert shield.plan_abandoned["left_cluster"] == 1


def test_continuous_plans_match_by_grid_bucket():
    shield = SafetyShield(1, GridActions((-1.0,), (1.0,), 10), ShieldConfig(plan_horizon=2))
    visit(shield, [([0.0], [0.55], 1.0), ([0.1], [-0.35], 1.0)])
    shield.end_episode()
    assert shield.decide([0.51], [0.0], DANGER).reason is Reason.PROPOSED_KEPT  # bucket 7, as 0.55
    replaced = shield.decide([0.25], [0.0], DANGER)  # bucket 6
    assert replaced.reason is Reason.PLAN_STEP and replaced.action.tolist() == [0.55] and replaced.intervened


# -- persistence -------------------------------------------------------------------------------
def plan_arrays(shield):
    return [array.copy() for array in shield.plans.view()]


def test_plans_round_trip_through_the_buffer_file(tmp_path):
    shield = four_plan_shield()
    path = shield.save(tmp_path / "buffer.npz")
    loaded = SafetyShield(1, DiscreteActions(5), ShieldConfig(plan_horizon=3))
    loaded.load(path)
    for saved, read in zip(plan_arrays(shield), plan_arrays(loaded)):
        assert saved.dtype == read.dtype and np.array_equal(saved, read)
    for feature, proposal in (([0.05], 0), ([0.05], 1), ([10.05], 1)):
        assert plan_fields(loaded.decide(proposal, feature, DANGER, stream=7)) == \
            plan_fields(shield.decide(proposal, feature, DANGER, stream=7))


def test_a_longer_horizon_pads_loaded_plans_and_a_default_shield_ignores_them(tmp_path):
    path = four_plan_shield().save(tmp_path / "buffer.npz")
    longer = SafetyShield(1, DiscreteActions(5), ShieldConfig(plan_horizon=4))
    longer.load(path)
    assert longer.plans.view().actions.shape == (4, 4, 1) and longer.plans.view().lengths.tolist() == [3, 2, 3, 1]
    default = SafetyShield(1, DiscreteActions(5))
    with pytest.warns(UserWarning, match="ignoring 4 stored plans"):
        default.load(path)
    assert len(default.buffer) == 4 and len(default.plans) == 0


def test_a_version_1_file_loads_as_no_plans(tmp_path):
    import json
    path = four_plan_shield().save(tmp_path / "buffer.npz")
    with np.load(path) as data:
        arrays = {name: data[name] for name in ("meta", "features", "actions", "rewards", "centers")}
    meta = json.loads(str(arrays["meta"]))
    meta["version"] = 1
    del meta["plan_horizon"]
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "v1.npz", **arrays)
    shield = SafetyShield(1, DiscreteActions(5), ShieldConfig(plan_horizon=3))
    shield.load(tmp_path / "v1.npz")
    assert len(shield.buffer) == 4 and len(shield.plans) == 0
    assert shield.decide(1, [0.05], DANGER).reason is Reason.REPLACED  # one-step rule only


@pytest.mark.parametrize("name, value, message", [
    ("plan_lengths", np.array([3, 2, 7, 1]), "plan lengths outside [1, 3]"),
    ("plan_returns", np.array([3.0, np.nan, 0.0, 0.0]), "plan arrays contain NaN or Inf"),
    ("plan_actions", np.zeros((4, 2, 1)), "inconsistent plan array shapes"),
    ("plan_actions", np.full((4, 3, 1), 9.0), "plan actions outside Discrete(5)"),
    ("plan_features", None, "bad plan section (missing plan_features"),
])
def test_a_corrupt_plan_section_is_one_line_naming_the_file_and_changes_nothing(tmp_path, name, value, message):
    shield = four_plan_shield()
    path = shield.save(tmp_path / "buffer.npz")
    with np.load(path) as data:
        arrays = {key: data[key] for key in data.files}
    if value is None:
        del arrays[name]
    else:
        arrays[name] = value
    np.savez(tmp_path / "bad.npz", **arrays)
    target = four_plan_shield()
    target.record([3.0], 1, 1.0, DANGER, SAFE)  # something not in the file, to show nothing is replaced
    before, buffer_before = plan_arrays(target), len(target.buffer)
    with pytest.raises(BufferFileError) as error:
        target.load(tmp_path / "bad.npz")
    text = str(error.value)
    assert "\n" not in text and text.startswith(str(tmp_path / "bad.npz")) and message in text
    assert all(np.array_equal(a, b) for a, b in zip(before, plan_arrays(target))) and len(target.plans) == 5
    assert len(target.buffer) == buffer_before == 5


# -- properties ------------------------------------------------------------------------------
def random_stream(seed, steps, n_actions=4):
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        yield (int(rng.integers(n_actions)), rng.uniform(-1, 1, 2).round(2), float(rng.choice([0.2, 0.7, 0.9])),
               float(rng.choice([0.2, 0.7, 0.9])), round(float(rng.normal()), 2), bool(rng.random() < 0.1),
               int(rng.integers(2)))


def run(shield, seed, steps):
    """Drive a shield (two streams); returns every (stream, proposal, feature, cost, decision, D-fallback, next_cost)."""
    log = []
    for proposal, feature, cost, next_cost, reward, episode_end, stream in random_stream(seed, steps):
        fallback = shield.query_recovery_action(np.array([float(proposal)]), feature.astype(np.float32))
        decision = shield.decide(proposal, feature, cost, stream=stream)
        shield.record(feature, decision.action, reward, cost, next_cost, stream=stream)
        log.append((stream, proposal, feature, cost, decision, fallback, next_cost))
        if episode_end:
            shield.end_episode(stream)
    return log


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_plan_horizon_1_decides_and_stores_exactly_as_the_default_shield(seed):
    default = SafetyShield(2, DiscreteActions(4))
    explicit = SafetyShield(2, DiscreteActions(4), ShieldConfig(plan_horizon=1))
    planning = SafetyShield(2, DiscreteActions(4), ShieldConfig(plan_horizon=3))
    a, b = run(default, seed, 150), run(explicit, seed, 150)
    assert [tuple(entry[4]) for entry in a] == [tuple(entry[4]) for entry in b]
    assert default.counts == explicit.counts and len(explicit.plans) == 0
    for x, y in zip(default.buffer.view(), explicit.buffer.view()):
        assert np.array_equal(x, y)
    # with plans on, the executed actions differ, but D is still built by the one-step rule alone
    log = run(planning, seed, 150)
    recoveries = [(entry[2], entry[4].action) for entry in log if entry[3] >= 0.5 > entry[6]]
    assert planning.buffer.view().actions[:, 0].tolist() == [float(action) for _, action in recoveries]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 4), st.sampled_from(["sqrt", "brute_force"]))
def test_every_executed_action_is_the_proposal_a_plan_step_or_the_one_step_fallback(seed, horizon, rule):
    shield = SafetyShield(2, DiscreteActions(4), ShieldConfig(plan_horizon=horizon, cluster_rule=rule))
    running = {0: None, 1: None}  # stream -> (plan, step) of its last PLAN_STEP while the plan runs
    for stream, proposal, feature, cost, decision, fallback, next_cost in run(shield, seed, 200):
        if decision.reason is Reason.PLAN_STEP:
            plan, step = decision.plan_id, decision.plan_step
            assert cost >= 0.5  # never out of danger
            assert 0 <= step < shield.plans.view().lengths[plan]  # never past its length
            assert decision.action == shield.plans.view().actions[plan, step, 0]
            assert decision.intervened == (decision.action != proposal)
            assert step == 0 or running[stream] == (plan, step - 1)  # steps follow one another
            running[stream] = (plan, step)
        else:
            running[stream] = None
            assert decision.plan_id == decision.plan_step == -1
            if decision.reason is Reason.REPLACED:
                assert decision == fallback
            else:
                assert decision.action == proposal
        if next_cost < 0.5:
            running[stream] = None  # danger ended: the plan was abandoned


# -- plans found elsewhere (the fleet) -----------------------------------------------------
def test_add_plan_stores_a_validated_plan_that_is_followed_after_the_rebuild():
    shield = SafetyShield(1, DiscreteActions(5), ShieldConfig(plan_horizon=3))
    assert shield.add_plan([0.5], [[2], [4]], 1.5) == 0 and shield.last_stored_plans == []
    plans = shield.plans.view()
    assert (plans.features.tolist(), plans.actions.tolist(), plans.lengths.tolist(), plans.returns.tolist()) == (
        [[0.5]], [[[2.0], [4.0], [0.0]]], [2], [1.5])
    assert shield.decide(0, [0.5], DANGER).reason is Reason.NO_CANDIDATE  # not indexed before the rebuild
    shield.end_episode()
    assert plan_fields(shield.decide(0, [0.5], DANGER, stream=1)) == (2, Reason.PLAN_STEP, 0, 0)
    assert plan_fields(shield.decide(0, [0.5], DANGER, stream=1)) == (4, Reason.PLAN_STEP, 0, 1)
    assert shield.add_plan([0.25], [3], -1.0) == 1  # (L,) actions with action_dim 1


@pytest.mark.parametrize("feature, actions, plan_return, message", [
    ([2.0], [[1]], 0.0, r"feature must lie in \[0, 1\]"),
    ([0.0, 0.0], [[1]], 0.0, r"feature must have shape \(1,\)"),
    ([0.5], [[1], [5]], 0.0, r"actions\[1\]"),
    ([0.5], [[1], [2], [3], [4]], 0.0, r"a plan needs 1..3 actions, got 4"),
    ([0.5], np.zeros((0, 1)), 0.0, r"a plan needs 1..3 actions, got 0"),
    ([0.5], [[1, 2]], 0.0, r"actions must have shape \(L, 1\), got \(1, 2\)"),
    ([0.5], [[1]], float("nan"), r"plan_return"),
])
def test_add_plan_refuses_a_bad_plan_and_changes_nothing(feature, actions, plan_return, message):
    shield = SafetyShield(1, DiscreteActions(5), ShieldConfig(plan_horizon=3, feature_low=0.0, feature_high=1.0))
    with pytest.raises(ValueError, match=message):
        shield.add_plan(feature, actions, plan_return)
    assert len(shield.plans) == 0


def test_add_plan_is_refused_with_plans_off():
    with pytest.raises(ValueError, match=r"plans are off \(plan_horizon is 1\)"):
        SafetyShield(1, DiscreteActions(5)).add_plan([0.5], [[1]], 0.0)
