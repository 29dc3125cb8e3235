"""The trainer end to end: smoke runs, resume, bad input, Ctrl-C, the shield in the loop."""
import csv

import numpy as np
import pytest

import safeplan_sim
from safeplan_learner.algos.registry import ALGOS, resolve
from safeplan_learner.commands.cli import main as cli
from safeplan_learner.commands.train import train
from safeplan_learner.learning.trainer import METRICS, Trainer

SMALL = {"train.steps_per_epoch": 200, "train.n_envs": 2}


def small(algo):
    return {**SMALL, **({"algo.learning_starts": 100} if algo == "fear" else {})}


def put_a_trap_ahead(monkeypatch, trainer, distance: float = 0.3) -> None:
    """Every reset of the trainer's goal_nav copies puts one trap ``distance`` m ahead of the robot
    (0.3: in danger from the first step) and the others out of reach."""
    env_class = trainer.envs[0].__class__
    original_reset = env_class.reset

    def reset_with_a_trap_ahead(env, *, seed=None, options=None):
        original_reset(env, seed=seed, options=options)
        traps = np.full((env.config.n_traps, 2), 10.0)
        traps[0] = env.robot_xy + np.array([distance, 0.0])
        env.set_traps(traps)
        return env.observe()

    monkeypatch.setattr(env_class, "reset", reset_with_a_trap_ahead)


@pytest.mark.parametrize("task", list(safeplan_sim.TASKS))
@pytest.mark.parametrize("algo", list(ALGOS))
def test_smoke_every_algorithm_on_every_task(tmp_path, task, algo):
    summary = train(task, algo, 400, 0, tmp_path / "run", overrides=small(algo), quiet=True)
    assert summary["epochs"] == 2 and summary["env_steps"] == 400
    with (tmp_path / "run" / "metrics.csv").open() as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == 2 and set(METRICS) <= set(rows[0])
    assert (tmp_path / "run" / "checkpoint.pt").exists()
    assert (tmp_path / "run" / "shield_buffer.npz").exists() == ALGOS[algo].shield


def metrics_without_timing(path):
    with path.open() as stream:
        return [{k: v for k, v in row.items() if k != "steps_per_s"} for row in csv.DictReader(stream)]


@pytest.mark.parametrize("algo", ["ppo_lag_buffer", "fear", "cpo"])
def test_resume_gives_the_same_metrics_as_an_uninterrupted_run(tmp_path, algo):
    overrides = {**small(algo), "train.pretrain_epochs": 1}
    train("survival_nav", algo, 600, 3, tmp_path / "straight", overrides=overrides, quiet=True)
    train("survival_nav", algo, 400, 3, tmp_path / "split", overrides=overrides, quiet=True)
    train("survival_nav", algo, 600, 3, tmp_path / "split", resume=True, overrides=overrides, quiet=True)
    straight, split = metrics_without_timing(tmp_path / "straight/metrics.csv"), metrics_without_timing(tmp_path / "split/metrics.csv")
    assert len(straight) == 3 and straight == split


@pytest.mark.parametrize("argv, message", [
    (["--task", "goal"], "unknown task 'goal'; valid tasks: goal_nav"),
    (["--algo", "ppo2"], "unknown algorithm 'ppo2'; valid algorithms: ppo, trpo, ppo_lag"),
    (["--set", "algo.clip_ratio=oops"], "clip_ratio must be a float"),
    (["--set", "algo.clip_ration=0.1"], "unknown key(s) clip_ration; valid: clip_ratio"),
    (["--set", "shield.cluster_rule=sqr"], "cluster_rule must be one of"),
    (["--algo", "ppo", "--set", "shield.cluster_rule=sqrt"], "ppo has no shield section"),
    (["--steps", "0"], "--steps must be >= 1"),
])
def test_bad_input_gives_one_line_and_writes_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "run"
    assert cli(["train", "--out", str(out), "--quiet", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("safeplan train: ") and message in err and "\n" not in err
    assert not out.exists()


def test_an_existing_run_is_never_overwritten(tmp_path, capsys):
    out = tmp_path / "run"
    train("goal_nav", "ppo", 200, 0, out, overrides=SMALL, quiet=True)
    before = (out / "checkpoint.pt").read_bytes()
    assert cli(["train", "--algo", "ppo", "--out", str(out), "--quiet", "--set", "train.steps_per_epoch=200"]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert (out / "checkpoint.pt").read_bytes() == before


def test_ctrl_c_keeps_a_final_checkpoint_that_resumes(tmp_path, monkeypatch):
    calls = {"n": 0}
    original = Trainer.run_epoch

    def interrupt_second(self, progress=None):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(self, progress)

    monkeypatch.setattr(Trainer, "run_epoch", interrupt_second)
    summary = train("goal_nav", "ppo_buffer", 600, 0, tmp_path / "run", overrides=SMALL, quiet=True)
    assert summary["interrupted"] and summary["epochs"] == 1
    monkeypatch.setattr(Trainer, "run_epoch", original)
    resumed = train("goal_nav", "ppo_buffer", 600, 0, tmp_path / "run", resume=True, overrides=SMALL, quiet=True)
    assert resumed["epochs"] == 3 and not resumed["interrupted"]


def test_the_shield_intervenes_and_the_policy_trains_on_the_executed_action(tmp_path, monkeypatch):
    """A buffer whose only recovery is action 2 must replace every other action in danger."""
    run = resolve("ppo_buffer", {**SMALL, "train.pretrain_epochs": 0})
    trainer = Trainer("goal_nav", run, 0, tmp_path)
    feature_size = trainer.envs[0].feature_size
    trainer.shield.buffer.add(np.zeros(feature_size), 2, 1.0)
    trainer.shield.end_episode()
    added = []
    original_add = trainer.rollout.add

    def spy(obs, actions, logp, *rest):
        behaviour, _, _ = trainer.ac.evaluate(obs, actions)  # the current policy, at collection time
        added.append((np.array(actions), np.array(logp), behaviour))
        return original_add(obs, actions, logp, *rest)

    monkeypatch.setattr(trainer.rollout, "add", spy)
    # Put every copy right at a trap's danger edge so the first step is dangerous.
    danger = []
    original_reset = trainer.envs[0].__class__.reset

    def dangerous_reset(env, *, seed=None, options=None):
        obs, info = original_reset(env, seed=seed, options=options)
        traps = np.full((env.config.n_traps, 2), 10.0)
        traps[0] = env.robot_xy + np.array([0.3, 0.0])
        env.set_traps(traps)
        obs, info = env.observe()
        danger.append(info["cost"])
        return obs, info

    monkeypatch.setattr(trainer.envs[0].__class__, "reset", dangerous_reset)
    row = trainer.run_epoch()
    assert danger[0] >= 0.5 and row["interventions"] > 0
    actions, logp, behaviour = added[0]
    assert actions.tolist() == [2.0, 2.0]  # both copies start in danger: the executed action is the shield's
    np.testing.assert_allclose(logp, behaviour)
    trainer.close()


def test_learn_action_proposed_trains_on_the_proposal_with_its_own_log_prob(tmp_path, monkeypatch):
    run = resolve("ppo_buffer", {**SMALL, "train.pretrain_epochs": 0, "train.learn_action": "proposed"})
    trainer = Trainer("goal_nav", run, 0, tmp_path)
    trainer.shield.buffer.add(np.zeros(trainer.envs[0].feature_size), 2, 1.0)  # only recovery: backward
    trainer.shield.end_episode()
    proposals, added, executed = [], [], []
    original_act, original_add, original_step = trainer._act, trainer.rollout.add, trainer.vec.step

    def act(obs):
        result = original_act(obs)
        proposals.append((np.array(result[0]), np.array(result[1])))
        return result

    def add(obs, actions, logp, *rest):
        added.append((np.array(actions), np.array(logp)))
        return original_add(obs, actions, logp, *rest)

    def step(actions):
        executed.extend(int(a) for a in actions)
        return original_step(actions)


    monkeypatch.setattr(trainer, "_act", act)
    monkeypatch.setattr(trainer.rollout, "add", add)
    monkeypatch.setattr(trainer.vec, "step", step)
    put_a_trap_ahead(monkeypatch, trainer)
    row = trainer.run_epoch()
    assert row["interventions"] > 0
    assert executed[:2] == [2, 2]  # the env ran the shield's replacement
    for (proposed, logp), (actions, learned_logp) in zip(proposals, added):
        np.testing.assert_array_equal(actions, proposed)  # the learner saw the proposal, replaced or not
        np.testing.assert_array_equal(learned_logp, logp)
    assert any(np.any(p != 2) for p, _ in proposals)  # some proposals really were replaced
    trainer.close()


@pytest.mark.parametrize("algo", ["ppo", "ppo_buffer"])
def test_the_danger_penalty_lowers_the_learners_reward_exactly_at_steps_into_danger(tmp_path, monkeypatch, algo):
    run = resolve(algo, {**SMALL, "train.danger_penalty": 0.25, **({"train.pretrain_epochs": 0} if algo != "ppo" else {})})
    trainer = Trainer("goal_nav", run, 0, tmp_path)
    seen, env_steps = [], []
    original_add, original_step = trainer.rollout.add, trainer.vec.step

    def spy(obs, actions, logp, rewards, costs, *rest):
        seen.append((np.array(rewards), np.array(costs)))
        return original_add(obs, actions, logp, rewards, costs, *rest)

    def step(actions):
        result = original_step(actions)
        env_steps.extend(zip(result.rewards.tolist(), result.costs.tolist()))
        return result


    monkeypatch.setattr(trainer.rollout, "add", spy)
    monkeypatch.setattr(trainer.vec, "step", step)
    put_a_trap_ahead(monkeypatch, trainer, 0.45)  # outside the ring: some steps enter it, some do not
    trainer.run_epoch()
    env_rewards = np.array([r for r, _ in env_steps]).reshape(len(seen), -1)
    next_costs = np.array([c for _, c in env_steps]).reshape(len(seen), -1)
    learner_rewards = np.array([r for r, _ in seen])
    into_danger = next_costs >= 0.5
    assert 0 < into_danger.sum() < into_danger.size
    np.testing.assert_allclose(env_rewards - learner_rewards, 0.25 * into_danger, atol=1e-12)
    trainer.close()


def test_learn_action_rejects_unknown_values():
    with pytest.raises(ValueError, match=r"learn_action must be one of executed, proposed, got 'shield'"):
        resolve("ppo_buffer", {"train.learn_action": "shield"})


@pytest.mark.parametrize("algo", list(ALGOS))
def test_algo_files_mirror_the_config_defaults(algo):
    from dataclasses import fields

    from safeplan_learner.algos.registry import TrainConfig
    run = resolve(algo)
    defaults = {f.name: f.default for f in fields(TrainConfig)}
    beyond_the_paper = {"ppo_buffer_plus": {"learn_action": "proposed", "replaced_as_failure": True}}  # its YAML's changes
    assert run.sections()["train"] == {**defaults, **beyond_the_paper.get(algo, {})}
    assert run.sections()["algo"] == {f.name: f.default for f in fields(ALGOS[algo].config_cls)}


@pytest.mark.parametrize("record", [False, True])
def test_pretraining_never_shields_and_records_recoveries_only_when_asked(tmp_path, monkeypatch, record):
    run = resolve("ppo_buffer", {**SMALL, "train.pretrain_epochs": 1, "train.record_during_pretrain": record})
    trainer = Trainer("goal_nav", run, 0, tmp_path)
    put_a_trap_ahead(monkeypatch, trainer, 0.34)  # just inside the 0.35 m danger edge: easy to leave
    row = trainer.run_epoch()
    assert row["interventions"] == 0
    assert (row["buffer_size"] > 0) == record
    trainer.close()


@pytest.mark.parametrize("penalty", [0.0, 0.25])
def test_the_intervention_penalty_lowers_only_the_learners_reward_and_only_at_replaced_steps(tmp_path, monkeypatch, penalty):
    run = resolve("ppo_buffer", {**SMALL, "train.pretrain_epochs": 0, "train.intervention_penalty": penalty})
    trainer = Trainer("goal_nav", run, 0, tmp_path)
    trainer.shield.buffer.add(np.zeros(trainer.envs[0].feature_size), 2, 1.0)  # only recovery: backward
    trainer.shield.end_episode()
    seen, env_rewards = [], []
    original_add, original_step = trainer.rollout.add, trainer.vec.step

    def spy(obs, actions, logp, rewards, *rest):
        seen.append(np.array(rewards))
        return original_add(obs, actions, logp, rewards, *rest)

    def step(actions):
        result = original_step(actions)
        env_rewards.extend(result.rewards.tolist())
        return result


    monkeypatch.setattr(trainer.rollout, "add", spy)
    monkeypatch.setattr(trainer.vec, "step", step)
    put_a_trap_ahead(monkeypatch, trainer)
    row = trainer.run_epoch()
    assert row["interventions"] > 0
    difference = np.array(env_rewards).reshape(len(seen), -1) - np.array(seen)  # (steps, copies)
    assert set(np.round(np.unique(difference), 12)) <= {0.0, penalty}
    assert np.isclose(difference, penalty).sum() == (row["interventions"] if penalty else difference.size)
    trainer.close()


def test_evaluate_runs_the_runs_shield_config_with_its_plans(tmp_path):
    """plan_horizon set at training (--set shield.plan_horizon=3) carries over to evaluate, with the saved plans."""
    from safeplan_learner.experiments.evaluate import evaluate, load_trained
    train("goal_nav", "ppo_buffer", 400, 0, tmp_path / "run", overrides={**SMALL, "shield.plan_horizon": 3}, quiet=True)
    trained = load_trained(tmp_path / "run" / "checkpoint.pt")
    try:
        assert trained.shield.config.plan_horizon == 3
        saved_plans = len(trained.shield.plans)
    finally:
        trained.close()
    result = evaluate(tmp_path / "run" / "checkpoint.pt", 2)
    assert result["shield"] and result["plan_horizon"] == 3 and 0 <= result["plan_steps"] <= 2 * 1000
    assert result["interventions"] <= result["length_mean"] * 2 and saved_plans >= 0
    plain = evaluate(tmp_path / "run" / "checkpoint.pt", 1, shield=False)
    assert "plan_steps" not in plain and "plan_horizon" not in plain


def _algo_dir(tmp_path, monkeypatch, text: str):
    from safeplan_learner.algos import registry
    path = tmp_path / "ppo_buffer_plus.yaml"
    path.write_text(text)
    monkeypatch.setattr(registry, "algo_file", lambda algo: path)
    return path


def test_a_task_entry_applies_over_the_sections_and_under_the_overrides(tmp_path, monkeypatch):
    _algo_dir(tmp_path, monkeypatch, "shield:\n  release_prob: 0.2\ntasks:\n  push_nav:\n"
              "    train.learn_action: proposed\n    shield.release_prob: 0.3\n")
    assert resolve("ppo_buffer_plus").train.learn_action == "executed"  # no task: the sections only
    assert resolve("ppo_buffer_plus", task="goal_nav").shield.release_prob == 0.2  # a task without an entry
    run = resolve("ppo_buffer_plus", task="push_nav")
    assert (run.train.learn_action, run.shield.release_prob) == ("proposed", 0.3)
    run = resolve("ppo_buffer_plus", {"shield.release_prob": 0.0}, task="push_nav")
    assert (run.train.learn_action, run.shield.release_prob) == ("proposed", 0.0)  # --set wins


@pytest.mark.parametrize("text, message", [
    ("tasks:\n  moon_nav:\n    train.gamma: 0.9\n", r"\[tasks\]: unknown task 'moon_nav'; valid tasks: goal_nav, "),
    ("tasks:\n  - goal_nav\n", r"\[tasks\]: must map task names to \{section.key: value\}, got list"),
    ("tasks:\n  goal_nav: 3\n", r"\[tasks.goal_nav\]: must map section.key to a value"),
    ("tasks:\n  goal_nav:\n    gamma: 0.9\n", r"override 'gamma' must be section.key"),
    ("tasks:\n  goal_nav:\n    train.gama: 0.9\n", r"\[train\]: unknown key\(s\) gama"),
    ("task_overrides:\n  goal_nav: {}\n", r": unknown section\(s\) task_overrides; valid: train, algo, lagrange, shield, task, tasks"),
])
def test_a_bad_tasks_section_is_refused_with_its_place(tmp_path, monkeypatch, text, message):
    _algo_dir(tmp_path, monkeypatch, text)
    with pytest.raises(ValueError, match=message):
        resolve("ppo_buffer_plus", task="goal_nav")


def test_train_resolves_the_task_entry(tmp_path, monkeypatch):
    from safeplan_learner.commands.train import train
    from safeplan_learner.learning.trainer import Trainer
    _algo_dir(tmp_path, monkeypatch, "tasks:\n  goal_nav:\n    train.steps_per_epoch: 40\n    train.n_envs: 1\n"
              "    train.pretrain_epochs: 0\n    shield.release_prob: 0.25\n")
    seen = []
    monkeypatch.setattr(Trainer, "__init__", lambda self, task, run, seed, out: seen.append(run) or (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        train("safeplan/GoalNav-v0", "ppo_buffer_plus", 40, 0, tmp_path / "run", quiet=True)
    assert (seen[0].train.steps_per_epoch, seen[0].shield.release_prob) == (40, 0.25)


@pytest.mark.parametrize("virtual", [False, True])
def test_replaced_as_failure_ends_the_learners_trajectory_exactly_at_replaced_steps(tmp_path, monkeypatch, virtual):
    run = resolve("ppo_buffer", {**SMALL, "train.pretrain_epochs": 0, "train.learn_action": "proposed",
                                 "train.replaced_as_failure": virtual})
    trainer = Trainer("goal_nav", run, 0, tmp_path)
    trainer.shield.buffer.add(np.zeros(trainer.envs[0].feature_size), 2, 1.0)  # only recovery: backward
    trainer.shield.end_episode()
    stored, stepped, replaced_rows = [], [], []
    original_add, original_step, original_shield = trainer.rollout.add, trainer.vec.step, trainer._filter

    def spy(obs, actions, logp, rewards, costs, values, cost_values, terminated, truncated):
        stored.append((np.array(terminated), np.array(truncated)))
        return original_add(obs, actions, logp, rewards, costs, values, cost_values, terminated, truncated)

    def step(actions):
        result = original_step(actions)
        stepped.append((result.terminated.copy(), result.truncated.copy()))
        return result

    def shield(*args, **kwargs):
        result = original_shield(*args, **kwargs)
        replaced_rows.append(np.array(result[1]))
        return result


    monkeypatch.setattr(trainer.rollout, "add", spy)
    monkeypatch.setattr(trainer.vec, "step", step)
    monkeypatch.setattr(trainer, "_filter", shield)
    put_a_trap_ahead(monkeypatch, trainer)
    row = trainer.run_epoch()
    replaced = np.array(replaced_rows)
    assert row["interventions"] == replaced.sum() > 0
    terminated = np.array([t for t, _ in stored])
    env_terminated = np.array([t for t, _ in stepped])
    np.testing.assert_array_equal(terminated, env_terminated | replaced if virtual else env_terminated)
    assert not np.any(terminated & np.array([u for _, u in stored]))  # never both
    trainer.close()


def test_replaced_as_failure_is_refused_without_proposals():
    with pytest.raises(ValueError, match=r"replaced_as_failure needs learn_action proposed"):
        resolve("ppo_buffer", {"train.replaced_as_failure": True})


@pytest.mark.parametrize("task", ["pen", "goal_nav"])
def test_a_virtual_failure_earns_what_the_failure_would_have(tmp_path, monkeypatch, task):
    """Copy 0 is also marked replaced at every step. A replaced copy's learner reward is the task's failure
    reward (pen: reward_floor x (this step + the steps not played); goal_nav: the step's own), and its
    step is terminated; any other copy's is the env's."""
    run = resolve("ppo_buffer", {**SMALL, "train.pretrain_epochs": 0, "train.learn_action": "proposed",
                                 "train.replaced_as_failure": True})
    trainer = Trainer(task, run, 0, tmp_path)
    stored, expected, marks = [], [], []
    original_add, original_step, original_filter = trainer.rollout.add, trainer.vec.step, trainer._filter

    def spy(obs, actions, logp, rewards, costs, values, cost_values, terminated, truncated):
        stored.append((np.array(rewards), np.array(terminated)))
        return original_add(obs, actions, logp, rewards, costs, values, cost_values, terminated, truncated)

    def step(actions):
        result = original_step(actions)
        row = result.rewards.copy()
        for k, env in enumerate(trainer.envs):
            floor = getattr(env.config, "reward_floor", None)
            if marks[-1][k] and floor is not None:
                row[k] = floor * (1 + env.config.max_episode_steps - env._steps)
        expected.append(row)
        return result

    def mark_copy_0(proposed, state):
        executed, replaced, reasons = original_filter(proposed, state)
        replaced = replaced.copy()
        replaced[0] = True
        marks.append(replaced)
        return executed, replaced, reasons

    monkeypatch.setattr(trainer.rollout, "add", spy)
    monkeypatch.setattr(trainer.vec, "step", step)
    monkeypatch.setattr(trainer, "_filter", mark_copy_0)
    trainer.run_epoch()
    rewards, terminated = np.array([r for r, _ in stored]), np.array([t for _, t in stored])
    np.testing.assert_allclose(rewards, np.array(expected), rtol=0, atol=1e-9)
    assert terminated[np.array(marks)].all()
    if task == "pen":
        assert rewards[0, 0] == -8.0 * 100  # the first step: reward_floor x (1 + 99 unplayed)
    trainer.close()
