"""failure_memory (beyond the paper, issue 22 item 3): (b, a) pairs that led from danger to a failure
are remembered in F, and a proposal that would be kept because it is in A is replaced when F holds it.

Exact behaviour on hand-built buffers (discrete, grid, distance, brute force), which rows enter F,
the cap, save/load (validated as D is), the config checks, decide_batch = decide with the option
on, and that the default (0 = off) decides a recorded training stream exactly as before.
"""
import copy
import json

import numpy as np
import pytest

from safeplan_shield import BufferFileError, DiscreteActions, GridActions, Reason, SafetyShield, ShieldConfig

DANGER, SAFE, FAILED = 0.9, 0.1, 1.0


def two_action_shield(**config):
    """D at b = 0: action 1 (reward 1.0) and action 2 (reward 0.5); at b = 10: action 3 only. Two clusters."""
    shield = SafetyShield(1, DiscreteActions(5), ShieldConfig(**config))
    for feature, action, reward in ([0.0], 1, 1.0), ([0.1], 2, 0.5), ([10.0], 3, 1.0), ([10.1], 3, 0.2):
        shield.record(feature, action, reward, DANGER, SAFE, stream=0)
    shield.end_episode(0)
    return shield


def fail(shield, rows, stream=1):
    """An episode on ``stream`` whose danger visit executes ``rows`` [(feature, action)] and fails at its last."""
    for i, (feature, action) in enumerate(rows):
        shield.record(feature, action, 0.0, DANGER, FAILED if i == len(rows) - 1 else DANGER, stream=stream)
    shield.end_episode(stream, failed=True)


def test_a_kept_proposal_is_replaced_after_its_b_a_failed():
    shield = two_action_shield(failure_memory=1)
    c = shield.decide(2, [0.05], DANGER).cluster
    assert shield.decide(2, [0.05], DANGER) == (2, Reason.PROPOSED_KEPT, c, 2)
    fail(shield, [([0.05], 2)])
    assert len(shield.failures) == 1
    c = shield.decide(2, [0.05], DANGER).cluster  # (the rebuild may renumber the clusters)
    assert shield.decide(2, [0.05], DANGER) == (1, Reason.REPLACED, c, 2)  # A's best action that has not failed here
    assert shield.decide(1, [0.05], DANGER) == (1, Reason.PROPOSED_KEPT, c, 2)  # another action: kept as before
    assert shield.decide(4, [0.05], DANGER) == (1, Reason.REPLACED, c, 2)  # not in A: Algorithm 2 as before
    assert shield.decide(2, [0.05], SAFE).reason is Reason.NOT_IN_DANGER  # F only acts in danger
    other = shield.decide(3, [10.0], DANGER)  # the other cluster holds no F entry
    assert other.reason is Reason.PROPOSED_KEPT and other.cluster != c
    summary = shield.summary()
    assert summary["failure_memory"] == 1 and summary["failure_vetoes"] == 2 and summary["failure_unvetoed"] == 0
    assert summary["replaced"] == 3 and summary["proposed_kept"] == 4


def test_when_every_action_of_a_has_failed_the_proposal_is_kept():
    shield = two_action_shield(failure_memory=2)
    fail(shield, [([0.0], 1), ([0.1], 2)])  # both of A's actions failed in their cluster
    c = shield.decide(2, [0.05], DANGER).cluster
    assert shield.decide(2, [0.05], DANGER) == (2, Reason.PROPOSED_KEPT, c, 2)
    assert shield.decide(1, [0.05], DANGER) == (1, Reason.PROPOSED_KEPT, c, 2)
    assert shield.failure_unvetoed == 3 and shield.failure_vetoes == 0


def test_a_replacement_that_failed_is_not_chosen_for_a_vetoed_proposal():
    shield = SafetyShield(1, DiscreteActions(5), ShieldConfig(failure_memory=3))
    for action, reward in (1, 3.0), (2, 2.0), (0, 1.0):
        shield.record([0.0], action, reward, DANGER, SAFE)
    shield.end_episode(0)
    fail(shield, [([0.0], 1), ([0.0], 2)])
    c = shield.decide(4, [0.0], DANGER).cluster
    assert shield.decide(2, [0.0], DANGER) == (0, Reason.REPLACED, c, 3)  # 1 (the best) and 2 failed here
    assert shield.decide(4, [0.0], DANGER) == (1, Reason.REPLACED, c, 3)  # not in A: the paper's best, F or not
    assert shield.replacement_vetoes == 0


def test_with_failure_veto_all_a_replacement_that_failed_here_is_redirected():
    shield = SafetyShield(1, DiscreteActions(5), ShieldConfig(failure_memory=3, failure_veto="all"))
    for action, reward in (1, 3.0), (2, 2.0), (0, 1.0):
        shield.record([0.0], action, reward, DANGER, SAFE)
    shield.end_episode(0)
    c = shield.decide(4, [0.0], DANGER).cluster
    assert shield.decide(4, [0.0], DANGER) == (1, Reason.REPLACED, c, 3)  # nothing failed yet: the paper's best
    fail(shield, [([0.0], 1)])
    c = shield.decide(4, [0.0], DANGER).cluster
    assert shield.decide(4, [0.0], DANGER) == (2, Reason.REPLACED, c, 3)  # 1 failed here: the next best, 2
    assert shield.replacement_vetoes == 2 and shield.summary()["replacement_vetoes"] == 2
    fail(shield, [([0.0], 2), ([0.0], 0)])  # every action of A has failed here: A's best after all
    c = shield.decide(4, [0.0], DANGER).cluster
    assert shield.decide(4, [0.0], DANGER) == (1, Reason.REPLACED, c, 3) and shield.replacement_vetoes == 2
    assert shield.decide(3, [5.0], SAFE).reason is Reason.NOT_IN_DANGER


def test_failure_veto_is_kept_or_all():
    assert ShieldConfig().failure_veto == "kept"
    with pytest.raises(ValueError, match="failure_veto must be one of kept, all; got 'both'"):
        ShieldConfig(failure_veto="both").validate()


def test_which_rows_enter_f_the_last_n_dangerous_steps_of_the_failed_visit():
    shield = two_action_shield(failure_memory=2)
    stream = 3
    shield.record([0.0], 4, 0.0, DANGER, SAFE, stream)  # a visit that recovered: never blamed
    shield.record([0.0], 4, 0.0, SAFE, DANGER, stream)
    for action in (1, 2, 0):
        shield.record([0.0], action, 0.0, DANGER, DANGER, stream)
    shield.record([0.0], 3, 0.0, DANGER, FAILED, stream)
    assert shield.record_failure(stream) == 2
    assert shield.failures.actions[:, 0].tolist() == [0.0, 3.0]  # the last two, in the order they ran
    assert shield.record_failure(stream) == 0  # moved, not copied
    shield.record([0.0], 1, 0.0, SAFE, FAILED, 4)  # a failure from a safe step: no danger step to blame
    assert shield.record_failure(4) == 0 and len(shield.failures) == 2
    assert two_action_shield().record_failure(0) == 0  # off: a no-op


def test_f_takes_effect_at_the_next_rebuild_and_is_capped_oldest_out():
    shield = two_action_shield(failure_memory=1, failure_capacity=2)
    shield.record([0.05], 2, 0.0, DANGER, FAILED, stream=1)
    shield.record_failure(1)
    assert shield.decide(2, [0.05], DANGER).reason is Reason.PROPOSED_KEPT  # not yet: labelled at the rebuild
    shield.end_episode(1)
    assert shield.decide(2, [0.05], DANGER).reason is Reason.REPLACED
    fail(shield, [([10.0], 3)])
    fail(shield, [([10.0], 0)])
    assert shield.failures.actions[:, 0].tolist() == [3.0, 0.0]  # the first failure left
    assert shield.decide(2, [0.05], DANGER).reason is Reason.PROPOSED_KEPT


def test_end_episode_failed_needs_a_stream():
    with pytest.raises(ValueError, match="needs the stream"):
        two_action_shield(failure_memory=1).end_episode(failed=True)


def test_continuous_actions_match_by_bucket_or_distance():
    space = GridActions((-1.0,), (1.0,), bins=4)
    for match, failed, vetoed, spared in (("grid", 0.6, 0.55, 0.45), ("distance", 0.6, 0.55, 0.2)):
        shield = SafetyShield(1, space, ShieldConfig(failure_memory=1, action_match=match, match_tolerance=0.1))
        shield.record([0.0], [0.6], 1.0, DANGER, SAFE)
        shield.record([0.0], [-0.6], 0.5, DANGER, SAFE)
        shield.record([0.0], [0.2], 0.1, DANGER, SAFE)
        shield.end_episode(0)
        fail(shield, [([0.0], [failed])])
        decision = shield.decide([vetoed], [0.0], DANGER)
        assert decision.reason is Reason.REPLACED and decision.action.tolist() == [-0.6], match
        assert shield.decide([spared], [0.0], DANGER).reason is Reason.PROPOSED_KEPT, match


def test_brute_force_uses_the_nearest_stored_tuple_as_the_neighbourhood():
    shield = SafetyShield(1, DiscreteActions(5), ShieldConfig(cluster_rule="brute_force", failure_memory=1))
    for feature, action, reward in ([0.0], 1, 1.0), ([0.0], 2, 0.5), ([5.0], 2, 1.0):
        shield.record(feature, action, reward, DANGER, SAFE)
    shield.end_episode(0)
    fail(shield, [([0.4], 2)])  # nearest stored tuple: row 0 (b = 0)
    assert shield.decide(2, [0.2], DANGER) == (1, Reason.REPLACED, 0, 2)
    assert shield.decide(2, [4.0], DANGER).reason is Reason.PROPOSED_KEPT  # nearest is row 2: no F entry there


# -- config --------------------------------------------------------------------------------------
@pytest.mark.parametrize("field, bad", [("failure_memory", -1), ("failure_memory", 1.5), ("failure_memory", True),
                                        ("failure_capacity", 0), ("failure_capacity", "8")])
def test_bad_values_are_refused_in_one_line(field, bad):
    with pytest.raises(ValueError, match=f"{field} must be an integer >= "):
        ShieldConfig(**{field: bad}).validate()


def test_off_by_default_and_absent_from_the_summary():
    shield = two_action_shield()
    assert ShieldConfig().failure_memory == 0
    fail(shield, [([0.05], 2)])
    assert len(shield.failures) == 0 and "failure_memory" not in shield.summary()
    assert shield.decide(2, [0.05], DANGER).reason is Reason.PROPOSED_KEPT


# -- persistence ---------------------------------------------------------------------------------
def test_save_load_round_trip_keeps_f_and_its_decisions(tmp_path):
    shield = two_action_shield(failure_memory=1)
    fail(shield, [([0.05], 2)])
    fail(shield, [([10.0], 3)])
    path = shield.save(tmp_path / "buffer.npz")
    restored = SafetyShield(1, DiscreteActions(5), ShieldConfig(failure_memory=1))
    restored.load(path)
    np.testing.assert_array_equal(restored.failures.features, shield.failures.features)
    np.testing.assert_array_equal(restored.failures.actions, shield.failures.actions)
    queries = [(a, [f]) for a in range(5) for f in np.linspace(-1, 11, 25)]
    assert [restored.decide(a, f, DANGER) for a, f in queries] == [shield.decide(a, f, DANGER) for a, f in queries]
    with np.load(path) as data:
        assert json.loads(str(data["meta"]))["version"] == 3 and data["failure_actions"].tolist() == [[2.0], [3.0]]
    with pytest.warns(UserWarning, match="ignoring 2 stored failures"):
        SafetyShield(1, DiscreteActions(5)).load(path)
    small = SafetyShield(1, DiscreteActions(5), ShieldConfig(failure_memory=1, failure_capacity=1))
    with pytest.warns(UserWarning, match="kept the newest 1 of 2"):
        small.load(path)
    assert small.failures.actions.tolist() == [[3.0]]


def rewrite(path, tmp_path, **changes):
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays.update(changes)
    for name in [k for k, v in changes.items() if v is None]:
        del arrays[name]
    np.savez(tmp_path / "edited.npz", **arrays)
    return tmp_path / "edited.npz"


@pytest.mark.parametrize("changes, message", [
    ({"failure_actions": np.full((1, 1), 7.0)}, "failure actions outside Discrete"),
    ({"failure_features": np.full((1, 1), np.nan, np.float32)}, "failure arrays contain NaN or Inf"),
    ({"failure_features": np.zeros((2, 1), np.float32)}, "inconsistent failure array shapes"),
    ({"failure_actions": np.array([[1 + 1j]])}, "failure arrays must hold real numbers"),
    ({"failure_features": None}, "bad failure section"),
])
def test_bad_failure_sections_are_refused_in_one_line_and_change_nothing(tmp_path, changes, message):
    shield = two_action_shield(failure_memory=1)
    fail(shield, [([0.05], 2)])
    bad = rewrite(shield.save(tmp_path / "b.npz"), tmp_path, **changes)
    target = two_action_shield(failure_memory=1)
    fail(target, [([10.0], 3)])
    with pytest.raises(BufferFileError, match=message) as info:
        target.load(bad)
    assert "\n" not in str(info.value)
    assert target.failures.actions.tolist() == [[3.0]] and target.decide(3, [10.0], DANGER).reason is Reason.PROPOSED_KEPT


def test_failures_outside_the_bounds_are_dropped_on_load_and_version_2_files_hold_none(tmp_path):
    shield = two_action_shield(failure_memory=1)
    fail(shield, [([0.05], 2)])
    path = shield.save(tmp_path / "b.npz")
    far = rewrite(path, tmp_path, failure_features=np.array([[5000.0]], np.float32))
    target = SafetyShield(1, DiscreteActions(5), ShieldConfig(failure_memory=1))
    with pytest.warns(UserWarning, match="dropped 1 stored failures"):
        target.load(far)
    assert len(target.failures) == 0
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
    meta["version"] = 2
    old = rewrite(path, tmp_path, meta=np.array(json.dumps(meta)), failure_features=None, failure_actions=None)
    target.load(old)
    assert len(target.failures) == 0 and len(target.buffer) == 4


# -- decide_batch = decide ---------------------------------------------------------------------------
def random_shield(rng, rule, continuous, match, veto="kept"):
    space = GridActions((-1.0, -1.0), (1.0, 1.0), bins=3) if continuous else DiscreteActions(4)
    shield = SafetyShield(2, space, ShieldConfig(cluster_rule=rule, failure_memory=2, action_match=match,
                                                 match_tolerance=0.3, seed=int(rng.integers(0, 1000)),
                                                 failure_veto=veto))
    action = (lambda: rng.uniform(-1, 1, size=2)) if continuous else (lambda: int(rng.integers(0, 4)))
    feature = lambda: rng.integers(-2, 3, size=2).astype(float) * 0.3  # noqa: E731 (few values: shared clusters)
    for episode in range(40):
        stream = int(rng.integers(0, 3))
        for step in range(int(rng.integers(1, 4))):
            shield.record(feature(), action(), float(rng.integers(-3, 4)), DANGER, SAFE if rng.random() < 0.5 else DANGER, stream)
        shield.end_episode(stream, failed=bool(rng.random() < 0.5))
    return shield, action, feature


@pytest.mark.parametrize("veto", ["kept", "all"])
@pytest.mark.parametrize("rule", ["sqrt", "pow_8_10", "brute_force"])
@pytest.mark.parametrize("space", ["discrete", "grid", "distance"])
def test_decide_batch_decides_as_decide_with_failure_memory_on(rule, space, veto):
    rng = np.random.default_rng(7)
    shield, action, feature = random_shield(rng, rule, space != "discrete", "distance" if space == "distance" else "grid",
                                            veto)
    assert len(shield.failures) and shield._failure_index.vetoes
    twin = copy.deepcopy(shield)
    reasons = set()
    for _ in range(30):
        k = int(rng.integers(1, 12))
        proposals = [action() for _ in range(k)]
        features = np.array([feature() for _ in range(k)])
        costs = [float(c) for c in rng.choice([SAFE, DANGER], size=k)]
        streams = [int(s) for s in rng.integers(0, 4, size=k)]
        one_by_one = [shield.decide(p, f, c, s) for p, f, c, s in zip(proposals, features, costs, streams)]
        batched = twin.decide_batch(proposals, features, costs, streams)
        for a, b in zip(one_by_one, batched):
            assert tuple(a)[1:] == tuple(b)[1:] and np.array_equal(a.action, b.action) and type(a.action) is type(b.action)
        reasons |= {d.reason for d in one_by_one}
        assert shield.counts == twin.counts and shield.failure_vetoes == twin.failure_vetoes
        assert shield.replacement_vetoes == twin.replacement_vetoes
    assert shield.failure_vetoes > 0 and Reason.PROPOSED_KEPT in reasons
    assert (shield.replacement_vetoes > 0) == (veto == "all")


# -- a recorded training stream ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Every shield call of a short goal_nav ppo_buffer run with failure_memory 3 (1 recording pretrain
    epoch, 1 shielded epoch, 16 copies, a wide danger radius), and the run's counts. release_prob 0.3
    adds releases to the mix. D of so short a run holds one action ("forward"), and with one action
    in A a veto has nothing to replace the proposal with: it is kept (counted in failure_unvetoed)."""
    from call_log import logged
    from safeplan_learner.commands.train import train
    calls, shields = [], []

    with pytest.MonkeyPatch.context() as patch:
        for name in ("decide_batch", "record", "end_episode", "end_stream", "record_failure"):
            patch.setattr(SafetyShield, name, logged(SafetyShield, name, calls, shields))
        train("goal_nav", "ppo_buffer", 3200, 0, tmp_path_factory.mktemp("run") / "run", quiet=True,
              overrides={"train.steps_per_epoch": 1600, "train.n_envs": 16, "train.record_during_pretrain": True,
                         "task.danger_radius": 0.8, "shield.failure_memory": 3, "shield.release_prob": 0.3})
    shield = shields[0]
    return shield.feature_dim, shield.action_space, shield.config, calls, shield.summary()


def replay(recorded, batched=True, failures=True, **config):
    dim, space, base, calls, _ = recorded
    shield = SafetyShield(dim, space, ShieldConfig(**{**base.__dict__, **config}))
    decisions = []
    for name, args, kwargs in calls:
        if name == "record_failure" and not failures:
            continue
        if name == "decide_batch" and not batched:
            decisions.extend(shield.decide(*entry) for entry in zip(*args))
        else:
            result = getattr(shield, name)(*args, **kwargs)
            decisions.extend(result if name == "decide_batch" else [])
    return shield, decisions


def test_the_trainer_tells_the_shield_its_failures_and_the_replay_is_the_run(recorded):
    calls, summary = recorded[3], recorded[4]
    assert sum(name == "record_failure" for name, _, _ in calls) > 0
    shield, decisions = replay(recorded)
    assert shield.summary() == summary and summary["failure_memory"] > 0
    sequential, one_by_one = replay(recorded, batched=False)
    assert [tuple(d) for d in one_by_one] == [tuple(d) for d in decisions]
    assert sequential.summary() == summary


def test_off_the_recorded_stream_decides_as_the_paper_whatever_failures_are_reported(recorded):
    """failure_memory 0: record_failure calls change nothing; the decisions are those of a shield
    that was never told (the paper's), call for call. With it on, each veto turns one kept proposal
    into a replacement (or, under release_prob, a release) and changes nothing else."""
    told, told_decisions = replay(recorded, failure_memory=0, release_prob=0.0)
    paper, paper_decisions = replay(recorded, failures=False, failure_memory=0, release_prob=0.0)
    assert [tuple(d) for d in told_decisions] == [tuple(d) for d in paper_decisions]
    assert told.summary() == paper.summary() and "failure_memory" not in paper.summary()
    remembered, plain = replay(recorded)[0].summary(), replay(recorded, failure_memory=0)[0].summary()
    assert remembered["failure_unvetoed"] > 0  # F matched kept proposals; in so short a run A held only those actions
    assert plain["proposed_kept"] - remembered["proposed_kept"] == remembered["failure_vetoes"]
    assert (remembered["replaced"] + remembered["released"]) - (plain["replaced"] + plain["released"]) == \
        remembered["failure_vetoes"]


def test_the_default_trainer_never_reports_failures(tmp_path):
    from safeplan_learner.commands.train import train
    reported = []
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(SafetyShield, "record_failure", lambda self, stream=0: reported.append(stream) or 0)
        train("goal_nav", "ppo_buffer", 1600, 0, tmp_path / "run", quiet=True,
              overrides={"train.steps_per_epoch": 800, "train.n_envs": 8, "task.danger_radius": 0.8})
    assert reported == []
