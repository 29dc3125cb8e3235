"""A policy update that leaves NaN weights is refused (fail closed): nothing of that epoch is saved."""
import numpy as np
import pytest
import torch

from episode_helpers import record_episodes
from safeplan_learner.algos.registry import resolve
from safeplan_learner.commands.train import train
from safeplan_learner.learning import trainer as trainer_module
from safeplan_learner.learning.trainer import CHECKPOINT, UpdateDiverged, read_metrics
from safeplan_learner.recorded.episodes import load_episode
from safeplan_learner.recorded.rollout_learner import RolloutLearner


def poison_update_number(monkeypatch, number):
    """PPO's update, except that its ``number``-th call (1 = the first) leaves the policy's first weight NaN."""
    module, calls = trainer_module.BACKBONES["ppo"], []
    real = module.update

    def update(ac, *args, **kwargs):
        stats = real(ac, *args, **kwargs)
        calls.append(1)
        if len(calls) == number:
            with torch.no_grad():
                dict(ac.named_parameters())["pi.0.weight"][0, 0] = float("nan")
        return stats
    monkeypatch.setattr(module, "update", update)


def test_training_stops_at_a_diverged_update_and_keeps_the_last_sound_checkpoint(tmp_path, monkeypatch):
    poison_update_number(monkeypatch, 2)
    overrides = {"train.n_envs": 1, "train.steps_per_epoch": 100}
    with pytest.raises(UpdateDiverged, match=r"goal_nav ppo seed 0, epoch 2: the ppo update left non-finite weights "
                                             r"\(pi.0.weight; its KL: .*\); no checkpoint of it was written; the last "
                                             r"checkpoint is epoch 1's"):
        train("goal_nav", "ppo", 300, 0, tmp_path, overrides=overrides, quiet=True)
    saved = torch.load(tmp_path / CHECKPOINT, weights_only=True)
    assert saved["epoch"] == 1 and all(torch.isfinite(v).all() for v in saved["ac"].values())
    assert [int(row["epoch"]) for row in read_metrics(tmp_path / "metrics.csv")] == [1]


def test_the_graph_learner_keeps_its_weights_when_an_update_diverges(tmp_path, monkeypatch):
    [path] = record_episodes(tmp_path / "episodes", max_episode_steps=40)
    learner = RolloutLearner("goal_nav", resolve("ppo_lag", {"train.n_envs": 1, "lagrange.initial_multiplier": 1.0}), 0,
                             tmp_path / "learner")
    episode = load_episode(path, learner.feature_dim, learner.default_action)
    before = {k: v.clone() for k, v in learner.ac.state_dict().items()}
    multiplier = learner.lagrange.multiplier
    poison_update_number(monkeypatch, 1)
    with pytest.raises(UpdateDiverged, match=r"^epoch 1: the ppo update left non-finite weights .* the weights of "
                                             r"epoch 0 are kept$"):
        learner.update([episode])
    assert learner.epoch == 0 and learner.env_steps == 0 and learner.lagrange.multiplier == multiplier
    assert all(torch.equal(before[k], v) for k, v in learner.ac.state_dict().items())
    row = learner.update([episode])  # the next update starts from the sound weights
    assert row["epoch"] == 1 and np.isfinite(row["kl"])
    assert learner.lagrange.multiplier < multiplier  # a sound update does move it (cost below the limit)
