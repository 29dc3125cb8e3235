"""Learner core: GAE, PPO's objective, the Lagrange multiplier, the CPO step, the trainer."""
import math

import numpy as np
import pytest
import torch

from safeplan_learner.algos.cpo import cpo_step
from safeplan_learner.algos.lagrange import Lagrange, LagrangeConfig
from safeplan_learner.algos.ppo import ppo_clip_loss
from safeplan_learner.learning.rollout_buffer import RolloutBuffer, gae


def test_gae_matches_a_hand_computation_with_truncated_and_terminated_steps():
    # step 0: ordinary; step 1: truncated (bootstrap V(final) = 0.9); step 2: terminated.
    rewards = np.array([[1.0], [2.0], [3.0]])
    values = np.array([[0.5], [0.6], [0.7]])
    next_values = np.array([[0.6], [0.9], [123.0]])  # the terminated row's value must be ignored
    terminated = np.array([[False], [False], [True]])
    truncated = np.array([[False], [True], [False]])
    adv, ret = gae(rewards, values, next_values, terminated, truncated, gamma=0.9, lam=0.8)
    # d2 = 3 - 0.7; d1 = 2 + 0.9 * 0.9 - 0.6 (episode cut: no A2 carried); d0 = 1 + 0.9 * 0.6 - 0.5, A0 = d0 + 0.72 * A1
    np.testing.assert_allclose(adv[:, 0], [1.04 + 0.72 * 2.21, 2.21, 2.3])
    np.testing.assert_allclose(ret, adv + values)


def test_rollout_buffer_links_next_values_and_bootstraps_only_truncated_steps():
    buffer = RolloutBuffer(3, 1, obs_dim=1, action_shape=(), gamma=0.9, lam=0.8)
    for t, (r, v, term, trunc) in enumerate([(1.0, 0.5, False, False), (2.0, 0.6, False, True), (3.0, 0.7, True, False)]):
        buffer.add(np.zeros((1, 1)), np.zeros(1), np.zeros(1), [r], [0.0], [v], [0.0], [term], [trunc])
    buffer.set_bootstrap(1, 0, 0.9, 0.0)
    batch = buffer.finish(np.array([55.0]), np.array([0.0]))
    np.testing.assert_allclose(batch.advantages.numpy(), [1.04 + 0.72 * 2.21, 2.21, 2.3], rtol=1e-6)


def test_ppo_clipped_objective_on_a_hand_example():
    logp_old = torch.log(torch.tensor([0.5, 0.5]))
    logp = torch.log(torch.tensor([0.75, 0.25]))  # ratios 1.5 and 0.5
    advantages = torch.tensor([1.0, -1.0])
    # min(1.5 * 1, 1.2 * 1) = 1.2 and min(0.5 * -1, 0.8 * -1) = -0.8 -> mean 0.2
    assert float(ppo_clip_loss(logp, logp_old, advantages, 0.2)) == pytest.approx(-0.2)


def test_lagrange_multiplier_rises_above_the_limit_and_falls_below_it():
    lagrange = Lagrange(LagrangeConfig(cost_limit=5.0, lagrangian_lr=0.1))
    assert [round(lagrange.update(c), 6) for c in (8.0, 8.0, 2.0, 0.0, 6.0)] == [0.3, 0.6, 0.3, 0.0, 0.1]


def quadratic_problem(seed):
    rng = np.random.default_rng(seed)
    m = rng.normal(size=(3, 3))
    h = m @ m.T + 0.5 * np.eye(3)
    return torch.tensor(h), torch.tensor(rng.normal(size=3)), torch.tensor(rng.normal(size=3))


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("c", [-0.3, -0.01, 0.05])
def test_cpo_step_satisfies_the_trust_region_and_the_linearised_constraint(seed, c):
    h, g, b = quadratic_problem(seed)
    delta = 0.05
    hinv = lambda v: torch.linalg.solve(h, v)  # noqa: E731
    x, case = cpo_step(g, b, c, delta, hinv)
    s = float(b @ hinv(b))
    if c > 0 and 2 * delta - c * c / s < 0:
        assert case == 0 and float(b @ x) < 0  # pure recovery
        return
    assert 0.5 * float(x @ h @ x) <= delta * (1 + 1e-6)
    assert c + float(b @ x) <= 1e-6
    # No sampled feasible point beats it.
    rng = np.random.default_rng(100 + seed)
    chol = torch.linalg.cholesky(hinv(torch.eye(3, dtype=torch.float64)))
    best = -math.inf
    for _ in range(20000):
        u = rng.normal(size=3)
        u *= rng.uniform() ** (1 / 3) / np.linalg.norm(u)
        y = math.sqrt(2 * delta) * (chol @ torch.tensor(u))
        if c + float(b @ y) <= 0:
            best = max(best, float(g @ y))
    assert float(g @ x) >= best - 1e-3


def test_cpo_recovers_when_the_constraint_cannot_be_met():
    h, g, b = quadratic_problem(0)
    x, case = cpo_step(g, b, 10.0, 0.01, lambda v: torch.linalg.solve(h, v))
    assert case == 0 and 0.5 * float(x @ h @ x) == pytest.approx(0.01, rel=1e-6) and float(b @ x) < 0


@pytest.mark.parametrize("space", ["discrete", "continuous"])
def test_fast_sampling_log_probs_match_torch_distributions(space):
    import gymnasium as gym

    from safeplan_learner.learning.networks import ActorCritic
    action_space = gym.spaces.Discrete(5) if space == "discrete" else gym.spaces.Box(-1, 1, (3,))
    ac = ActorCritic(4, action_space)
    obs = np.random.default_rng(0).normal(size=(6, 4)).astype(np.float32)
    actions, logp, v, vc = ac.act_and_evaluate(obs, torch.Generator().manual_seed(0))
    reference, v_ref, vc_ref = ac.evaluate(obs, actions)
    np.testing.assert_allclose(logp, reference, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(v, v_ref, rtol=1e-6)
    # act() (evaluation) skips the value heads and makes the very same draws
    assert np.array_equal(ac.act(obs, torch.Generator().manual_seed(0)), actions)
    assert not np.array_equal(ac.act(obs, torch.Generator().manual_seed(1)), actions)


@pytest.mark.parametrize("space", ["discrete", "continuous"])
def test_numpy_mirror_samples_log_probs_and_values_like_torch(space):
    """The trainer acts through NumpyActorCritic: its stacked pass and log-probs agree with torch's networks."""
    import gymnasium as gym

    from safeplan_learner.learning.networks import ActorCritic, NumpyActorCritic
    action_space = gym.spaces.Discrete(5) if space == "discrete" else gym.spaces.Box(-1, 1, (3,))
    ac = ActorCritic(4, action_space)
    mirror = NumpyActorCritic(ac)
    obs = np.random.default_rng(0).normal(size=(6, 4))
    actions, logp, v, vc = mirror.sample(obs, np.random.default_rng(1))
    assert actions.shape == ((6,) if space == "discrete" else (6, 3))
    reference, v_ref, vc_ref = ac.evaluate(obs, actions)
    np.testing.assert_allclose(logp, reference, atol=1e-5)
    np.testing.assert_allclose(mirror.log_prob(obs, actions), logp, atol=1e-12)
    np.testing.assert_allclose(v, v_ref, atol=1e-5)
    np.testing.assert_allclose(vc, vc_ref, atol=1e-5)
    np.testing.assert_allclose(mirror.values(obs)[0], v, atol=1e-12)


@pytest.mark.parametrize("cost_critic", [False, True])
def test_ppo_fits_the_cost_critic_only_when_asked(cost_critic):
    import gymnasium as gym

    from safeplan_learner.algos import ppo
    from safeplan_learner.learning.networks import ActorCritic
    from safeplan_learner.learning.rollout_buffer import RolloutBatch
    torch.manual_seed(0)
    ac = ActorCritic(4, gym.spaces.Discrete(3))
    n = 64
    g = torch.Generator().manual_seed(0)
    batch = RolloutBatch(torch.randn(n, 4, generator=g), torch.randint(0, 3, (n,), generator=g).float(),
                         torch.full((n,), -1.1), torch.randn(n, generator=g), torch.randn(n, generator=g),
                         torch.randn(n, generator=g), torch.randn(n, generator=g), torch.zeros(n), torch.zeros(n))
    before = {name: p.detach().clone() for name, p in ac.named_parameters()}
    cfg = ppo.PPOConfig(update_epochs=2, minibatch_size=32, target_kl=1e9)
    ppo.update(ac, ppo.make_optimizers(ac, cfg), batch, cfg, torch.Generator().manual_seed(0), cost_critic=cost_critic)
    moved = {name for name, p in ac.named_parameters() if not torch.equal(p, before[name])}
    assert {name.split(".")[0] for name in moved} == ({"pi", "v", "vc"} if cost_critic else {"pi", "v"})


def test_fear_replay_checkpoints_hold_only_its_filled_rows_and_restore_exactly():
    """Issue 24: a checkpoint held all 100,000 preallocated rows (0.35 s per save); now the filled ones."""
    from safeplan_learner.algos.fear import Replay
    rng = np.random.default_rng(0)
    for added in (0, 3, 7, 12):  # empty, partly filled, full, wrapped past its 7 rows
        replay = Replay(7, 2, 1)
        for _ in range(added):
            replay.add(rng.normal(size=2), rng.normal(size=1), rng.normal(), rng.normal(size=2), float(rng.integers(2)))
        state = replay.state()
        assert state["obs"].shape == (min(added, 7), 2) and state["count"] == min(added, 7)
        restored = Replay(7, 2, 1)
        restored.load(state)
        for name in Replay.ARRAYS:
            assert np.array_equal(getattr(restored, name), getattr(replay, name))
        assert (restored.pos, restored.count) == (replay.pos, replay.count)
    old_format = {**{k: torch.from_numpy(getattr(replay, k).copy()) for k in Replay.ARRAYS}, "pos": 5, "count": 7}
    restored = Replay(7, 2, 1)
    restored.load(old_format)  # every row, as checkpoints before issue 24 held them
    assert np.array_equal(restored.obs, replay.obs) and (restored.pos, restored.count) == (5, 7)
    with pytest.raises(ValueError, match="does not fit a buffer of 7 rows"):
        Replay(7, 2, 1).load({**replay.state(), "count": 9})
    with pytest.raises(ValueError, match="replay obs of shape"):
        Replay(7, 3, 1).load(replay.state())
