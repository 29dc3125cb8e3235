"""Danger-visit statistics of a rollout: what the shield's decisions achieved (issue 10).

A danger visit is a run of consecutive steps with c_t >= c_hat in one task copy. It ends
when a step leaves danger (c_{t+1} < c_hat, a recovery) or when the episode ends (a
failure, a time limit or the epoch's cut). A replacement "escapes" when its copy leaves
danger within ``horizon`` steps of it (the replaced step itself counts as the first).
"""
from __future__ import annotations

import numpy as np


class DangerStats:
    """Per-copy counters over K task copies; ``epoch_counts`` returns and clears the totals."""

    def __init__(self, n_envs: int, danger_threshold: float, horizon: int = 5):
        self.n_envs, self.threshold, self.horizon = int(n_envs), float(danger_threshold), int(horizon)
        self._visit_length = np.zeros(self.n_envs, dtype=np.int64)
        self._pending: list[list[int]] = [[] for _ in range(self.n_envs)]  # steps left per open replacement
        self._clear()

    def _clear(self) -> None:
        self.visits = self.visit_steps = self.recovered_visits = 0
        self.escaped = self.resolved = 0

    def step(self, costs: np.ndarray, replaced: np.ndarray, next_costs: np.ndarray, ended: np.ndarray) -> None:
        """One vectorised step. All (K,): c_t, whether a_t was replaced, c_{t+1} (of the step's own
        next state, before any reset), and whether the episode ended at this step."""
        for k in range(self.n_envs):
            in_danger = costs[k] >= self.threshold
            left = in_danger and next_costs[k] < self.threshold
            if in_danger:
                self._visit_length[k] += 1
            if replaced[k]:
                self._pending[k].append(self.horizon)
            pending = self._pending[k]
            if pending:
                if left:
                    self.escaped += len(pending)
                    self.resolved += len(pending)
                    pending.clear()
                else:
                    pending[:] = [steps - 1 for steps in pending]
                    expired = sum(1 for steps in pending if steps <= 0)
                    if expired or ended[k]:
                        self.resolved += expired + (len(pending) - expired if ended[k] else 0)
                        pending[:] = [] if ended[k] else [steps for steps in pending if steps > 0]
            if in_danger and (left or ended[k]):
                self.visits += 1
                self.visit_steps += int(self._visit_length[k])
                self.recovered_visits += int(left)
                self._visit_length[k] = 0
            elif ended[k]:
                self._visit_length[k] = 0

    def epoch_counts(self) -> dict:
        """Totals since the last call: danger_visits, danger_steps, recovered_visits,
        replacements_escaped and replacements_resolved (escaped or not, decided)."""
        counts = {"danger_visits": self.visits, "danger_steps": self.visit_steps, "recovered_visits": self.recovered_visits,
                  "replacements_escaped": self.escaped, "replacements_resolved": self.resolved}
        self._clear()
        return counts
