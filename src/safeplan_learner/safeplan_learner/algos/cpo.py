"""CPO (Achiam et al. 2017): a trust-region step that also keeps the linearised cost constraint.

Step problem (their eq. 10), with g the reward-surrogate gradient, b the cost-surrogate
gradient, H the Fisher matrix and c = J_c - cost_limit (per step):

    max_x g.x   s.t.   0.5 x.H.x <= delta,   c + b.x <= 0

solved in closed form through its dual: x = (1/lambda) H^-1 (g - nu b), nu = max(0, (lambda c + r) / s). When no x in the
trust region can satisfy the constraint, the step is the pure recovery
x = -sqrt(2 delta / s) H^-1 b.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..learning.rollout_buffer import RolloutBatch
from ..learning.networks import ActorCritic
from .ppo import fit_critics, normalise
from .trust_region import (TrustRegionConfig, conjugate_gradient, fisher_vector_product, flat, line_search, make_optimizers,
                           mean_kl, surrogate)

__all__ = ["CPOConfig", "cpo_step", "make_optimizers", "update"]
EPS = 1e-8


@dataclass
class CPOConfig(TrustRegionConfig):
    cost_limit: float = 5.0  # allowed cost per episode


def cpo_step(g: torch.Tensor, b: torch.Tensor, c: float, delta: float, hinv) -> tuple[torch.Tensor, int]:
    """Closed-form CPO step and its case (0 infeasible recovery ... 4 unconstrained). ``hinv(v)`` = H^-1 v.

    With q = g.H^-1.g, r = g.H^-1.b, s = b.H^-1.b, the dual optimum gives
    nu = max(0, (lambda c + r) / s) and x = (v - nu w) / lambda, v = H^-1 g, w = H^-1 b.
    """
    v = hinv(g)
    q = float(g @ v)
    if float(b @ b) <= EPS and c < 0:
        return math.sqrt(2 * delta / (q + EPS)) * v, 4
    w = hinv(b)
    r, s = float(g @ w), float(b @ w)
    A, B = q - r * r / s, 2 * delta - c * c / s
    if c < 0 and B < 0:  # the whole trust region is feasible
        return math.sqrt(2 * delta / (q + EPS)) * v, 3
    if B < 0:  # c >= 0: no feasible point in the trust region
        return -math.sqrt(2 * delta / (s + EPS)) * w, 0
    case = 2 if c < 0 else 1
    # lambda ranges where nu > 0 (Lambda_a: lambda c + r > 0) and nu = 0 (Lambda_b).
    boundary = -r / c if c != 0 else (math.inf if r > 0 else 0.0)
    if c < 0:
        range_a, range_b = (0.0, max(boundary, 0.0)), (max(boundary, 0.0), math.inf)
    else:
        range_a, range_b = (max(boundary, 0.0), math.inf), (0.0, max(boundary, 0.0))
    clamp = lambda x, bounds: max(bounds[0], min(bounds[1], x))  # noqa: E731
    lam_a = clamp(math.sqrt(max(A, 0.0) / B) if B > 0 else math.inf, range_a)
    lam_b = clamp(math.sqrt(q / (2 * delta)), range_b)
    dual_a = -0.5 * (A / (lam_a + EPS) + B * lam_a) + r * c / (s + EPS)
    dual_b = -0.5 * (q / (lam_b + EPS) + 2 * delta * lam_b)
    lam = lam_a if dual_a >= dual_b else lam_b
    nu = max(0.0, lam * c + r) / (s + EPS)
    return (v - nu * w) / (lam + EPS), case


def update(ac: ActorCritic, optimizers: dict, batch: RolloutBatch, cfg: CPOConfig, generator: torch.Generator,
           mean_episode_cost: float = 0.0, mean_episode_length: float = 1.0) -> dict:
    params = ac.policy_parameters()
    advantages = normalise(batch.advantages)
    cost_advantages = batch.cost_advantages - batch.cost_advantages.mean()
    reward_surrogate = surrogate(ac, batch, advantages)
    g = flat(torch.autograd.grad(reward_surrogate, params))
    cost_surrogate = surrogate(ac, batch, cost_advantages)
    b = flat(torch.autograd.grad(cost_surrogate, params))
    c = (mean_episode_cost - cfg.cost_limit) / max(mean_episode_length, 1.0)
    apply_h, old = fisher_vector_product(ac, batch.obs, cfg.cg_damping)
    step, case = cpo_step(g, b, c, cfg.max_kl, lambda vec: conjugate_gradient(apply_h, vec, cfg.cg_iters))
    start = flat(params).detach().clone()
    base_reward, base_cost = float(reward_surrogate.detach()), float(cost_surrogate.detach())

    def accept() -> bool:
        with torch.no_grad():
            kl_ok = mean_kl(ac, old, batch.obs) <= cfg.max_kl
            cost_ok = float(surrogate(ac, batch, cost_advantages)) - base_cost <= max(-c, 0.0)
            reward_ok = case <= 1 or float(surrogate(ac, batch, advantages)) >= base_reward
            return kl_ok and cost_ok and reward_ok

    backtracks, scale = line_search(ac, start, step, accept, cfg)
    stats = {"kl": mean_kl(ac, old, batch.obs), "cpo_case": case, "backtracks": backtracks, "step_scale": scale}
    stats["vf_loss"] = fit_critics(ac, optimizers["vf"], batch, cfg.vf_epochs, cfg.minibatch_size, generator)
    return stats
