"""decide_batch (issue 21): K entries decided at once, exactly as K decide() calls in order.

Equal means: the same decisions (action value and type, reason, cluster, candidates, plan
fields), the same counts, the same per-stream state (run of replacements, awaiting
recoveries, danger visit, running plan) and plan_abandoned, on random shields and batches
(hypothesis), on near-ties of the batched product, and on a recorded goal_nav ppo_buffer
stream replayed call for call.
"""
import copy

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplan_shield import DiscreteActions, GridActions, Reason, RecoveryClusters, SafetyShield, ShieldConfig, ShieldDecision

DANGER, SAFE = 0.9, 0.1
RULES = ["sqrt", "pow_1_10", "cbrt", "pow_8_10", "brute_force"]


# -- comparing two shields -------------------------------------------------------------------
def same_decision(a, b) -> bool:
    if type(a.action) is not type(b.action):
        return False
    if isinstance(a.action, np.ndarray) and (a.action.dtype != b.action.dtype or not np.array_equal(a.action, b.action)):
        return False
    if not isinstance(a.action, np.ndarray) and a.action != b.action:
        return False
    return tuple(a)[1:] == tuple(b)[1:] and type(a.reason) is type(b.reason)


def assert_same_decisions(sequential, batched):
    assert len(sequential) == len(batched)
    for i, (a, b) in enumerate(zip(sequential, batched)):
        assert same_decision(a, b), (i, a, b)


def stream_state(shield) -> dict:
    """Everything a stream remembers, in comparable form."""
    def rows(entries):
        return [tuple(np.asarray(x).tobytes() if isinstance(x, np.ndarray) else x for x in entry) for entry in entries]
    return {k: (s.replaced, rows(s.pending), rows(s.visit), s.plan, s.plan_next) for k, s in shield._streams.items()}


def assert_same_state(a, b):
    assert a.counts == b.counts
    assert a.plan_abandoned == b.plan_abandoned
    assert list(a._streams) == list(b._streams) and stream_state(a) == stream_state(b)
    assert len(a.buffer) == len(b.buffer) and len(a.plans) == len(b.plans)


def decide_each(shield, proposals, features, costs, streams):
    return [shield.decide(p, f, c, s) for p, f, c, s in zip(proposals, features, costs, streams)]


# -- random shields and batches ----------------------------------------------------------------
@st.composite
def shield_and_batches(draw):
    continuous = draw(st.booleans())
    match = draw(st.sampled_from(["grid", "distance"])) if continuous else "grid"
    config = ShieldConfig(cluster_rule=draw(st.sampled_from(RULES)), seed=draw(st.integers(0, 2**16)), action_match=match,
                          match_tolerance=draw(st.sampled_from([0.1, 0.3])), release_after=draw(st.sampled_from([0, 0, 1, 2])),
                          release_prob=draw(st.sampled_from([0.0, 0.0, 0.5])), plan_horizon=draw(st.sampled_from([1, 1, 3])),
                          rank_horizon=draw(st.sampled_from([1, 2])))
    dim = draw(st.integers(1, 5))
    space = GridActions((-1.0,) * 2, (1.0,) * 2, bins=3) if continuous else DiscreteActions(4)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    n = draw(st.integers(0, 60))
    shield = SafetyShield(dim, space, config)

    def action():
        return rng.uniform(-1, 1, size=2) if continuous else int(rng.integers(0, 4))

    def feature():  # few distinct values: duplicates, equal distances and ties
        return rng.integers(-2, 3, size=dim).astype(float) + (rng.normal(scale=0.3, size=dim) if rng.random() < 0.5 else 0.0)

    for i in range(n):  # danger visits of 1-3 steps, on a few streams
        stream = int(rng.integers(0, 3))
        length = int(rng.integers(1, 4))
        for step in range(length):
            shield.record(feature(), action(), float(rng.integers(-3, 4)), DANGER, SAFE if step == length - 1 else DANGER, stream)
        if rng.random() < 0.3:
            shield.end_episode(stream)
    shield.end_episode()
    batches = []
    for _ in range(draw(st.integers(1, 6))):
        k = draw(st.integers(0, 20))
        streams = [int(s) for s in rng.integers(0, 4, size=k)]  # repeats: a stream twice in one batch
        costs = [float(c) for c in rng.choice([SAFE, 0.5, DANGER, 1.0], size=k)]
        features = np.array([feature() for _ in range(k)]).reshape(k, dim)
        proposals = np.array([action() for _ in range(k)]).reshape((k, 2) if continuous else (k,))
        between = [(feature(), action(), float(rng.integers(-3, 4)), DANGER, float(rng.choice([SAFE, DANGER])), int(rng.integers(0, 4)))
                   for _ in range(int(rng.integers(0, 3)))]
        batches.append((proposals, features, costs, streams, between, bool(rng.random() < 0.3)))
    return shield, batches


@settings(max_examples=200, deadline=None)
@given(shield_and_batches())
def test_a_batch_decides_and_leaves_the_shield_exactly_as_the_calls_in_order(case):
    sequential, batches = case
    batched = copy.deepcopy(sequential)
    for proposals, features, costs, streams, between, rebuild in batches:
        assert_same_decisions(decide_each(sequential, proposals, features, costs, streams),
                              batched.decide_batch(proposals, features, costs, streams))
        assert_same_state(sequential, batched)
        for shield in (sequential, batched):  # the steps' records, and sometimes an episode end
            for record in between:
                shield.record(*record)
            if rebuild:
                shield.end_episode(0)
        assert_same_state(sequential, batched)


def test_streams_default_to_the_entry_index_and_an_empty_batch_decides_nothing():
    shield = locked_shield(release_after=1)
    twin = copy.deepcopy(shield)
    assert shield.decide_batch([], np.empty((0, 1)), []) == []
    decisions = shield.decide_batch([0, 0, 2], [[0.0], [0.0], [0.0]], [DANGER] * 3)
    assert_same_decisions([twin.decide(0, [0.0], DANGER, 0), twin.decide(0, [0.0], DANGER, 1), twin.decide(2, [0.0], DANGER, 2)],
                          decisions)
    assert_same_state(shield, twin)
    assert [d.reason for d in decisions] == [Reason.REPLACED, Reason.REPLACED, Reason.REPLACED]
    assert [d.reason for d in shield.decide_batch([0, 0], [[0.0], [0.0]], [DANGER] * 2, [5, 5])] == [Reason.REPLACED, Reason.RELEASED]


def locked_shield(**config):
    """D holds one recovery, action 1, so every other proposal in danger is REPLACED by 1."""
    shield = SafetyShield(1, DiscreteActions(3), ShieldConfig(**config))
    shield.record([0.0], 1, 1.0, DANGER, SAFE)
    shield.end_episode()
    return shield


@pytest.mark.parametrize("form", ["int list", "int64 array", "int32 column", "float array", "python floats", "arrays of one"])
def test_discrete_proposals_in_every_form_decide_as_decide_does(form):
    values = [0, 1, 2, 1]
    proposals = {"int list": values, "int64 array": np.array(values), "int32 column": np.array(values, np.int32)[:, None],
                 "float array": np.array(values, float), "python floats": [float(v) for v in values],
                 "arrays of one": [np.array([v]) for v in values]}[form]
    shield, features = mixture_shield(DiscreteActions(3), 4)
    twin = copy.deepcopy(shield)
    costs = np.array([DANGER, SAFE, DANGER, DANGER])
    assert_same_decisions(decide_each(twin, proposals, features, costs, range(4)), shield.decide_batch(proposals, features, costs))
    assert_same_state(shield, twin)


@pytest.mark.parametrize("features_as", ["float32", "float64", "lists"])
@pytest.mark.parametrize("match", ["grid", "distance"])
def test_continuous_proposals_and_feature_forms_decide_as_decide_does(features_as, match):
    space = GridActions((-1.0, -1.0), (1.0, 1.0), bins=4)
    shield, features = mixture_shield(space, 12, action_match=match)
    twin = copy.deepcopy(shield)
    proposals = np.random.default_rng(3).uniform(-1, 1, size=(12, 2))
    features = {"float32": features.astype(np.float32), "float64": features, "lists": features.tolist()}[features_as]
    costs = [DANGER] * 12
    batched = shield.decide_batch(list(proposals), features, costs)
    assert_same_decisions(decide_each(twin, proposals, features, costs, range(12)), batched)
    assert {d.reason for d in batched} <= {Reason.REPLACED, Reason.PROPOSED_KEPT} and len({d.reason for d in batched}) == 2


def mixture_shield(space, queries, dim=3, n=400, **config):
    """A shield over a 4-mode mixture, and ``queries`` query features near its tuples."""
    rng = np.random.default_rng(11)
    means = rng.normal(scale=3.0, size=(4, dim))
    features = means[rng.integers(0, 4, n)] + rng.normal(size=(n, dim))
    shield = SafetyShield(dim, space, ShieldConfig(**config))
    for i, feature in enumerate(features):
        action = int(rng.integers(0, space.n)) if isinstance(space, DiscreteActions) else rng.uniform(-1, 1, size=space.dim)
        shield.record(feature, action, float(rng.normal()), DANGER, SAFE)
    shield.end_episode()
    return shield, features[rng.integers(0, n, queries)] + rng.normal(scale=0.2, size=(queries, dim))


# -- near-ties of the batched product ------------------------------------------------------------
def tie_shield(dim=2):
    """Two clusters, at -e_0 and +e_0: every b with b_0 = 0 is exactly as near to both."""
    shield = SafetyShield(dim, DiscreteActions(3))  # sqrt rule: 2 clusters for 4 tuples
    for sign, action in ((-1.0, 0), (1.0, 1)):
        for _ in range(2):
            shield.record(np.eye(dim)[0] * sign, action, 1.0, DANGER, SAFE)
    shield.end_episode()
    assert shield.n_clusters == 2 and sorted(shield._clusters.cluster_centers_[:, 0]) == [-1.0, 1.0]
    return shield


def test_exact_and_near_ties_are_looked_up_alone_and_found_as_decide_finds_them(monkeypatch):
    shield = tie_shield()
    twin = copy.deepcopy(shield)
    alone = []
    original = RecoveryClusters.nearest
    monkeypatch.setattr(RecoveryClusters, "nearest", lambda self, feature: alone.append(1) or original(self, feature))
    rng = np.random.default_rng(5)
    features = np.column_stack([rng.choice([0.0, 1e-7, -1e-7, 0.5, -0.5], size=64), rng.uniform(-1, 1, size=64)])
    proposals = rng.integers(0, 3, size=64)
    batched = shield.decide_batch(proposals, features, [DANGER] * 64)
    tied = int(np.sum(np.abs(features[:, 0]) < 0.1))
    assert len(alone) == tied  # only the (near-)tied rows went to nearest() alone
    alone.clear()
    assert_same_decisions(decide_each(twin, proposals, features, [DANGER] * 64, range(64)), batched)
    assert len(alone) == 64
    assert {d.cluster for d in batched} == {0, 1}


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 70), st.sampled_from(["sqrt", "cbrt", "pow_8_10"]))
def test_batched_clusters_equal_single_lookups_on_duplicated_and_collapsed_centres(seed, dim, rule):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 300))
    base = rng.integers(-2, 3, size=(int(rng.integers(1, 6)), dim)).astype(float)  # few distinct points
    features = base[rng.integers(0, base.shape[0], n)] * float(rng.choice([1.0, 1e-3, 100.0]))
    shield = SafetyShield(dim, DiscreteActions(2), ShieldConfig(cluster_rule=rule, seed=seed, feature_low=-1e4, feature_high=1e4))
    for feature in features:
        shield.record(feature, int(rng.integers(0, 2)), 0.0, DANGER, SAFE)
    shield.end_episode()
    queries = np.concatenate([features[rng.integers(0, n, 8)], (features[:8] + features[-8:]) / 2.0])  # on and between points
    twin = copy.deepcopy(shield)
    proposals = rng.integers(0, 2, size=len(queries))
    assert_same_decisions(decide_each(twin, proposals, queries, [DANGER] * len(queries), range(len(queries))),
                          shield.decide_batch(proposals, queries, [DANGER] * len(queries)))


# -- bad entries ----------------------------------------------------------------------------------
@pytest.mark.parametrize("as_arrays", [False, True], ids=["lists", "arrays"])
@pytest.mark.parametrize("entry, field", [
    ({"proposal": 3}, "action"), ({"proposal": True}, "action"), ({"proposal": 1.5}, "action"), ({"proposal": np.nan}, "action"),
    ({"proposal": -1}, "action"), ({"feature": [np.nan]}, "feature"), ({"feature": [2e3]}, "feature"),
    ({"feature": [-np.inf]}, "feature"), ({"feature": [0.0, 0.0]}, "feature"), ({"cost": np.inf}, "cost"),
    ({"cost": np.nan}, "cost"), ({"cost": [0.5, 0.5]}, "cost"), ({"stream": -1}, "stream"), ({"stream": 1.0}, "stream"),
])
def test_a_batch_with_a_bad_entry_raises_decides_messages_and_changes_nothing(entry, field, as_arrays):
    shield = locked_shield(release_after=2, plan_horizon=2)
    before = copy.deepcopy(shield)
    proposals, features, costs, streams = [0, 0, 0], [[0.0], [0.0], [0.0]], [DANGER, DANGER, DANGER], [0, 1, 2]
    proposals[1] = entry.get("proposal", 0)
    features[1] = entry.get("feature", [0.0])
    costs[1] = entry.get("cost", DANGER)
    streams[1] = entry.get("stream", 1)
    if as_arrays:  # the entries as an array holds them (True in an int array is 1, 1.0 a float stream id, ...)
        proposals, costs, streams = (np.array(c) if len({np.shape(x) for x in c}) == 1 else c for c in (proposals, costs, streams))
        features = np.array(features) if len({len(f) for f in features}) == 1 else features
    sequential, expected = copy.deepcopy(shield), []
    try:
        for i in range(3):
            expected.append(sequential.decide(proposals[i], features[i], costs[i], streams[i]))
    except ValueError as error:
        assert field in str(error) and i == (0 if entry == {"stream": 1.0} and as_arrays else 1)  # (an array of floats)
        with pytest.raises(ValueError) as refused:
            shield.decide_batch(proposals, features, costs, streams)
        assert str(refused.value) == f"entry {i}: {error}"
        assert_same_state(shield, before)
    else:  # the array made the entry valid (True -> 1): decided as decide decides the array's entries
        assert as_arrays and entry == {"proposal": True}
        assert_same_decisions(expected, shield.decide_batch(proposals, features, costs, streams))
        assert_same_state(shield, sequential)


def test_mismatched_lengths_are_refused():
    with pytest.raises(ValueError, match="as many proposals, costs and streams as features"):
        locked_shield().decide_batch([0, 1], [[0.0]] * 3, [DANGER] * 3)


# -- a recorded stream: goal_nav, ppo_buffer, 16 copies --------------------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Every shield call of a short goal_nav ppo_buffer run (1 recording pretrain epoch, then 1
    shielded epoch, 16 copies; a wide danger radius so that many steps are in danger), in order."""
    from call_log import logged
    from safeplan_learner.commands.train import train
    calls, shields = [], []

    def logged_batch(self, proposals, features, costs, streams=None):
        """The trainer decides a step's copies with one decide_batch: logged as its K decide() calls."""
        shields.append(self)
        ids = list(range(len(costs))) if streams is None else list(streams)
        for proposal, feature, cost, stream in zip(proposals, features, costs, ids):
            calls.append(("decide", (np.array(proposal, copy=True), np.array(feature, copy=True), cost),
                          {"stream": int(stream)}))
        return original_batch(self, proposals, features, costs, streams)

    original_batch = SafetyShield.decide_batch
    with pytest.MonkeyPatch.context() as patch:
        for name in ("decide", "record", "end_episode", "end_stream"):
            patch.setattr(SafetyShield, name, logged(SafetyShield, name, calls, shields))
        patch.setattr(SafetyShield, "decide_batch", logged_batch)
        train("goal_nav", "ppo_buffer", 3200, 0, tmp_path_factory.mktemp("run") / "run", quiet=True,
              overrides={"train.steps_per_epoch": 1600, "train.n_envs": 16, "train.record_during_pretrain": True,
                         "task.danger_radius": 0.8})
    shield = shields[0]
    assert all(s is shield for s in shields)
    return shield.feature_dim, shield.action_space, shield.config, calls, dict(shield.counts)


def replay(recorded, batched: bool, all_in_danger: bool = False, **config):
    """Replay the recorded calls on a fresh shield; a step's decide calls (consecutive) go to one
    decide_batch when ``batched``. ``all_in_danger``: every step also decides all 16 copies at
    c_t = 0.9 on the features and executed actions of that step's records, before them."""
    dim, space, base, calls, _ = recorded
    shield = SafetyShield(dim, space, ShieldConfig(**{**base.__dict__, **config}))
    decisions, pending = [], []

    def flush():
        if pending:
            if batched:
                decisions.extend(shield.decide_batch(*(list(column) for column in zip(*pending))))
            else:
                decisions.extend(shield.decide(*entry) for entry in pending)
            pending.clear()

    for i, (name, args, kwargs) in enumerate(calls):
        if name == "decide":
            pending.append((*args, kwargs["stream"]))
            continue
        flush()
        if all_in_danger and name == "record" and kwargs["stream"] == 0:
            step = [c for c in calls[i:i + 16] if c[0] == "record"]
            pending.extend((c[1][1], c[1][0], DANGER, c[2]["stream"]) for c in step)
            flush()
        getattr(shield, name)(*args, **kwargs)
    flush()
    return shield, decisions


def test_the_recorded_stream_has_batches_of_several_copies(recorded):
    calls = recorded[3]
    sizes, run = [], 0
    for name, _, _ in calls:
        if name == "decide":
            run += 1
        elif run:
            sizes.append(run)
            run = 0
    assert len(calls) > 3200 and sum(sizes) > 200 and max(sizes) >= 4


@pytest.mark.parametrize("config", [{}, {"release_after": 2}, {"release_prob": 0.3}, {"plan_horizon": 3}, {"rank_horizon": 3},
                                    {"cluster_rule": "brute_force"}, {"cluster_rule": "pow_8_10"}],
                         ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()) or "trained")
@pytest.mark.parametrize("all_in_danger", [False, True], ids=["as recorded", "all 16 copies in danger"])
def test_the_recorded_goal_nav_stream_decides_the_same_batched(recorded, config, all_in_danger):
    sequential, one_by_one = replay(recorded, False, all_in_danger, **config)
    batched, in_batches = replay(recorded, True, all_in_danger, **config)
    assert_same_decisions(one_by_one, in_batches)
    assert_same_state(sequential, batched)
    assert {d.reason for d in one_by_one} >= {Reason.REPLACED, Reason.PROPOSED_KEPT}
    if not config and not all_in_danger:  # the replay is the run: its shield decided the same
        assert sequential.counts == recorded[4]


# -- decide()'s own fast paths accept and refuse what the validators do ------------------------------
def outcome(call):
    try:
        value = call()
    except ValueError as error:
        return "refused", str(error)
    return "accepted", (np.asarray(value).dtype.str, np.asarray(value).tobytes())


EDGES = [0.0, -0.0, 1.0, -1.0, np.nan, np.inf, -np.inf, 1.0 + 1e-7, 1.0 + 2e-6, -1.0 - 1e-7, -1.0 - 2e-6, 3e38, 1e39, 0.5]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from(EDGES) | st.floats(-1.5, 1.5), min_size=0, max_size=5), st.sampled_from([np.float64, np.float32, list]))
def test_the_feature_fast_path_accepts_and_refuses_exactly_what_finite_feature_does(values, kind):
    from safeplan_shield.core.buffer import finite_feature
    shield = SafetyShield(3, DiscreteActions(2), ShieldConfig(feature_low=-1.0, feature_high=1.0))
    with np.errstate(over="ignore"):
        value = values if kind is list else np.array(values, dtype=kind)
        assert outcome(lambda: shield._feature(value)) == outcome(lambda: finite_feature(value, 3, (-1.0, 1.0)))


@pytest.mark.parametrize("action", [2, np.int64(2), np.int32(0), np.int64(5), np.int64(-1), True, np.True_, 2.0, np.uint8(1)])
@pytest.mark.parametrize("cost", [0.9, np.float64(0.9), np.float64(0.1), np.float64(np.nan), np.float32(0.9), float("inf"), 1])
def test_decides_integer_and_cost_fast_paths_give_what_the_validators_give(action, cost):
    from safeplan_shield.core.buffer import finite_scalar

    def validated():  # decide as it was: the validators on every input, then Algorithm 2
        proposed = reference.action_space.validate(action)
        if finite_scalar(cost, "cost") < 0.5:
            return ShieldDecision(int(proposed[0]), Reason.NOT_IN_DANGER, -1, 0)
        return reference.query_recovery_action(proposed, np.zeros(1, np.float32))

    shield, reference = locked_shield(), locked_shield()
    try:
        expected = validated()
    except ValueError as error:
        with pytest.raises(ValueError) as refused:
            shield.decide(action, [0.0], cost)
        assert str(refused.value) == str(error)
        return
    decision = shield.decide(action, [0.0], cost)
    assert same_decision(decision, expected) and type(decision.action) is int


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["sqrt", "cbrt", "pow_8_10", "pow_1_10"]), st.integers(0, 3))
def test_the_discrete_fast_path_decides_as_algorithm_2s_general_path(seed, rule, rebuilds):
    """decide() of a discrete k-means shield (no plans, no release) answers from per-cluster
    tables; the general path (query_recovery_action) must give the same, rebuild after rebuild
    (full fits and incremental ones: refit_rows 8) and after a reload."""
    rng = np.random.default_rng(seed)
    dim = int(rng.integers(1, 4))
    shield = SafetyShield(dim, DiscreteActions(5), ShieldConfig(cluster_rule=rule, seed=seed, refit_rows=8))

    def compare():
        for _ in range(12):
            feature = rng.integers(-2, 3, size=dim) + rng.normal(scale=0.3, size=dim)
            action, cost = int(rng.integers(0, 5)), float(rng.choice([SAFE, 0.5, DANGER]))
            general = (ShieldDecision(action, Reason.NOT_IN_DANGER, -1, 0) if cost < 0.5 else
                       shield.query_recovery_action(np.array([float(action)]), np.asarray(feature, np.float32)))
            assert same_decision(shield.decide(action, feature, cost), general)

    compare()  # nothing indexed yet
    for _ in range(rebuilds + 1):
        for _ in range(int(rng.integers(1, 30))):
            shield.record(rng.integers(-2, 3, size=dim).astype(float), int(rng.integers(0, 5)), float(rng.integers(-2, 3)), DANGER, SAFE)
        compare()  # new tuples not indexed until the rebuild
        shield.end_episode()
        compare()


def test_the_discrete_fast_path_after_a_reload_and_a_failed_reload(tmp_path):
    shield, features = mixture_shield(DiscreteActions(4), 40)
    path = shield.save(tmp_path / "buffer.npz")
    loaded = SafetyShield(3, DiscreteActions(4))
    loaded.load(path)
    proposals = list(range(4)) * 10
    assert_same_decisions(decide_each(shield, proposals, features, [DANGER] * 40, [0] * 40),
                          decide_each(loaded, proposals, features, [DANGER] * 40, [0] * 40))
    (tmp_path / "bad.npz").write_bytes(b"not a buffer")
    with pytest.raises(Exception):
        loaded.load(tmp_path / "bad.npz")
    general = [loaded.query_recovery_action(np.array([float(p)]), np.asarray(f, np.float32)) for p, f in zip(proposals, features)]
    assert_same_decisions(general, decide_each(loaded, proposals, features, [DANGER] * 40, [0] * 40))
