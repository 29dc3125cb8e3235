"""Shared trust-region machinery of TRPO, TRPO-Lagrangian and CPO (Schulman et al. 2015; Achiam et al. 2017).

The Fisher matrix H is the Hessian of the mean KL(pi_old || pi) at the current policy,
applied through Hessian-vector products; H^-1 g is solved by conjugate gradients.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.distributions import kl_divergence

from ..learning.rollout_buffer import RolloutBatch
from ..learning.networks import ActorCritic


@dataclass
class TrustRegionConfig:
    max_kl: float = 0.01  # delta of the KL trust region
    cg_iters: int = 10
    cg_damping: float = 0.1
    backtrack_iters: int = 10
    backtrack_coef: float = 0.8
    vf_lr: float = 1e-3
    vf_epochs: int = 10
    minibatch_size: int = 256


def flat(tensors) -> torch.Tensor:
    return torch.cat([t.reshape(-1) for t in tensors])


def set_flat(parameters, vector: torch.Tensor) -> None:
    offset = 0
    for p in parameters:
        p.data.copy_(vector[offset:offset + p.numel()].view_as(p))
        offset += p.numel()


def conjugate_gradient(apply_h, b: torch.Tensor, iters: int, tol: float = 1e-10) -> torch.Tensor:
    """Solve H x = b with ``iters`` CG steps (H symmetric positive definite)."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    for _ in range(iters):
        hp = apply_h(p)
        alpha = rr / (p @ hp + 1e-12)
        x += alpha * p
        r -= alpha * hp
        new_rr = r @ r
        if new_rr < tol:
            break
        p = r + (new_rr / rr) * p
        rr = new_rr
    return x


def fisher_vector_product(ac: ActorCritic, obs: torch.Tensor, damping: float):
    """v -> (H + damping I) v, H the Hessian of KL(pi_old || pi) at the current parameters."""
    params = ac.policy_parameters()
    with torch.no_grad():
        old = ac.distribution(obs)

    def apply(v: torch.Tensor) -> torch.Tensor:
        kl = kl_divergence(old, ac.distribution(obs)).mean()
        grads = flat(torch.autograd.grad(kl, params, create_graph=True))
        return flat(torch.autograd.grad(grads @ v, params)) + damping * v

    return apply, old


def surrogate(ac: ActorCritic, batch: RolloutBatch, advantages: torch.Tensor) -> torch.Tensor:
    """E[pi(a|s) / pi_old(a|s) * A] (importance-weighted advantage)."""
    return (torch.exp(ac.log_prob(batch.obs, batch.actions) - batch.logp) * advantages).mean()


def mean_kl(ac: ActorCritic, old, obs: torch.Tensor) -> float:
    with torch.no_grad():
        return float(kl_divergence(old, ac.distribution(obs)).mean())


def line_search(ac: ActorCritic, start: torch.Tensor, step: torch.Tensor, accept, cfg: TrustRegionConfig) -> tuple[int, float]:
    """Backtrack ``start + coef^k * step`` until ``accept()`` holds; restore ``start`` if it never does."""
    params = ac.policy_parameters()
    for k in range(cfg.backtrack_iters):
        set_flat(params, start + (cfg.backtrack_coef ** k) * step)
        if accept():
            return k, cfg.backtrack_coef ** k
    set_flat(params, start)
    return cfg.backtrack_iters, 0.0


def make_optimizers(ac: ActorCritic, cfg: TrustRegionConfig) -> dict:
    return {"vf": torch.optim.Adam(ac.critic_parameters(), lr=cfg.vf_lr)}
