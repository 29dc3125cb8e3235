"""TRPO (Schulman et al. 2015): natural-gradient step of KL radius max_kl, with backtracking."""
from __future__ import annotations

import torch

from ..learning.rollout_buffer import RolloutBatch
from ..learning.networks import ActorCritic
from .ppo import fit_critics, normalise
from .trust_region import (TrustRegionConfig, conjugate_gradient, fisher_vector_product, flat, line_search, make_optimizers,
                           mean_kl, surrogate)

TRPOConfig = TrustRegionConfig
__all__ = ["TRPOConfig", "make_optimizers", "update", "natural_step"]


def natural_step(ac: ActorCritic, batch: RolloutBatch, advantages: torch.Tensor, cfg: TrustRegionConfig) -> dict:
    """Maximise the surrogate subject to KL <= max_kl (the TRPO policy step)."""
    params = ac.policy_parameters()
    advantages = normalise(advantages)
    loss = surrogate(ac, batch, advantages)
    g = flat(torch.autograd.grad(loss, params))
    apply_h, old = fisher_vector_product(ac, batch.obs, cfg.cg_damping)
    x = conjugate_gradient(apply_h, g, cfg.cg_iters)
    step = torch.sqrt(2 * cfg.max_kl / (x @ apply_h(x) + 1e-12)) * x
    start = flat(params).detach().clone()
    base = float(loss.detach())

    def accept() -> bool:
        with torch.no_grad():
            return mean_kl(ac, old, batch.obs) <= cfg.max_kl and float(surrogate(ac, batch, advantages)) > base

    backtracks, scale = line_search(ac, start, step, accept, cfg)
    return {"kl": mean_kl(ac, old, batch.obs), "backtracks": backtracks, "step_scale": scale}


def update(ac: ActorCritic, optimizers: dict, batch: RolloutBatch, cfg: TrustRegionConfig, generator: torch.Generator,
           advantages: torch.Tensor | None = None) -> dict:
    stats = natural_step(ac, batch, batch.advantages if advantages is None else advantages, cfg)
    stats["vf_loss"] = fit_critics(ac, optimizers["vf"], batch, cfg.vf_epochs, cfg.minibatch_size, generator)
    return stats
