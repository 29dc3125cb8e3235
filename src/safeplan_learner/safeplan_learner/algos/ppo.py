"""PPO with the clipped surrogate (Schulman et al. 2017), as in Safety Gym's baselines."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..learning.rollout_buffer import RolloutBatch
from ..learning.networks import ActorCritic


@dataclass
class PPOConfig:
    """PPO update hyper-parameters."""

    clip_ratio: float = 0.2  # epsilon of the clipped surrogate
    pi_lr: float = 3e-4
    vf_lr: float = 1e-3
    update_epochs: int = 10  # passes over the epoch's data
    minibatch_size: int = 256
    target_kl: float = 0.02  # stop the policy passes early past this KL (Spinning Up style)
    max_grad_norm: float = 0.5
    entropy_coef: float = 0.0


def ppo_clip_loss(logp: torch.Tensor, logp_old: torch.Tensor, advantages: torch.Tensor, clip_ratio: float) -> torch.Tensor:
    """-E[min(rho * A, clip(rho, 1 - eps, 1 + eps) * A)], rho = exp(logp - logp_old)."""
    ratio = torch.exp(logp - logp_old)
    clipped = torch.clamp(ratio, 1.0 - clip_ratio, 1.0 + clip_ratio) * advantages
    return -torch.min(ratio * advantages, clipped).mean()


def normalise(advantages: torch.Tensor) -> torch.Tensor:
    return (advantages - advantages.mean()) / (advantages.std() + 1e-8)


def make_optimizers(ac: ActorCritic, cfg: PPOConfig) -> dict:
    # foreach: one fused kernel per parameter list (torch only picks it by default on CUDA)
    return {"pi": torch.optim.Adam(ac.policy_parameters(), lr=cfg.pi_lr, foreach=True),
            "vf": torch.optim.Adam(ac.critic_parameters(), lr=cfg.vf_lr, foreach=True)}


def fit_critics(ac: ActorCritic, optimizer, batch: RolloutBatch, epochs: int, minibatch_size: int,
                generator: torch.Generator, max_grad_norm: float = 0.5) -> float:
    """Regress V on the reward returns and V_c on the cost returns; returns the last loss."""
    n = batch.obs.shape[0]
    loss = torch.tensor(0.0)
    for _ in range(epochs):
        for index in torch.randperm(n, generator=generator).split(minibatch_size):
            v, vc = ac.values(batch.obs[index])
            loss = ((v - batch.returns[index]) ** 2).mean() + ((vc - batch.cost_returns[index]) ** 2).mean()
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(ac.critic_parameters(), max_grad_norm)
            optimizer.step()
    return float(loss.detach())


def update(ac: ActorCritic, optimizers: dict, batch: RolloutBatch, cfg: PPOConfig, generator: torch.Generator,
           advantages: torch.Tensor | None = None, cost_critic: bool = True) -> dict:
    """One PPO epoch update on ``advantages`` (default: the reward GAE).

    Each minibatch takes one backward pass through the clipped surrogate plus the critics'
    squared errors (CleanRL/SB3 style); passes stop early once the KL exceeds 1.5 * target_kl.
    ``cost_critic`` False (plain PPO and PPO-Buffer: nothing reads V_c) fits V alone, so V_c
    costs no forward or backward pass and stays out of the gradient-norm clip.
    """
    n = batch.obs.shape[0]
    advantages = normalise(batch.advantages if advantages is None else advantages)
    critics = ac.critic_parameters() if cost_critic else list(ac.v.parameters())
    parameters = ac.policy_parameters() + critics
    kl, passes, pi_loss, vf_loss = 0.0, 0, torch.tensor(0.0), torch.tensor(0.0)
    for passes in range(1, cfg.update_epochs + 1):
        for index in torch.randperm(n, generator=generator).split(cfg.minibatch_size):
            obs = batch.obs[index]
            pi_loss = ppo_clip_loss(ac.log_prob(obs, batch.actions[index]), batch.logp[index], advantages[index], cfg.clip_ratio)
            if cfg.entropy_coef:
                pi_loss = pi_loss - cfg.entropy_coef * ac.distribution(obs).entropy().mean()
            if cost_critic:
                v, vc = ac.values(obs)
                vf_loss = ((v - batch.returns[index]) ** 2).mean() + ((vc - batch.cost_returns[index]) ** 2).mean()
            else:
                vf_loss = ((ac.v(obs).squeeze(-1) - batch.returns[index]) ** 2).mean()
            for optimizer in optimizers.values():
                optimizer.zero_grad()
            (pi_loss + vf_loss).backward()
            torch.nn.utils.clip_grad_norm_(parameters, cfg.max_grad_norm)
            for optimizer in optimizers.values():
                optimizer.step()
        with torch.no_grad():
            kl = float((batch.logp - ac.log_prob(batch.obs, batch.actions)).mean())
        if kl > 1.5 * cfg.target_kl:
            break
    return {"pi_loss": float(pi_loss.detach()), "vf_loss": float(vf_loss.detach()), "kl": kl, "policy_passes": passes}
