"""The Lagrange multiplier of PPO-Lagrangian and TRPO-Lagrangian (Ray et al. 2019, Safety Gym).

lambda <- max(0, lambda + lr * (J_c - cost_limit)), with J_c the epoch's mean episode
cost; the policy then follows the penalised advantage (A - lambda * A_c) / (1 + lambda).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class LagrangeConfig:
    cost_limit: float = 5.0  # allowed cost per episode (sum of c(s) over an episode)
    lagrangian_lr: float = 0.05
    initial_multiplier: float = 0.0


class Lagrange:
    def __init__(self, cfg: LagrangeConfig):
        self.cfg = cfg
        self.multiplier = float(cfg.initial_multiplier)

    def update(self, mean_episode_cost: float) -> float:
        """One dual ascent step; returns the new multiplier (never negative)."""
        self.multiplier = max(0.0, self.multiplier + self.cfg.lagrangian_lr * (mean_episode_cost - self.cfg.cost_limit))
        return self.multiplier

    def penalised(self, advantages: torch.Tensor, cost_advantages: torch.Tensor) -> torch.Tensor:
        return (advantages - self.multiplier * cost_advantages) / (1.0 + self.multiplier)
