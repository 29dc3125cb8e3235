"""``safeplan train --steps N`` trains whole epochs, and says so when N is not a whole number of them."""
import json

from safeplan_learner.commands.cli import main
from safeplan_learner.commands.train import plan_epochs, rounding_note

TINY = ["--task", "survival_nav", "--algo", "ppo", "--quiet", "--set", "train.steps_per_epoch=100", "--set", "train.n_envs=1"]


def test_steps_round_up_to_whole_epochs():
    assert plan_epochs(100, 4000) == (1, 4000)
    assert plan_epochs(8000, 4000) == (2, 8000)
    assert plan_epochs(8001, 4000) == (3, 12000)
    assert rounding_note(8001, 4000) == ("safeplan train: --steps 8001 rounds up to whole epochs of 4000 env steps: "
                                         "3 epochs, 12000 env steps")
    assert rounding_note(150, 200) == ("safeplan train: --steps 150 rounds up to whole epochs of 200 env steps: "
                                       "1 epoch, 200 env steps")


def test_the_command_says_how_many_steps_it_will_run(tmp_path, capsys):
    assert main(["train", "--steps", "150", "--out", str(tmp_path / "rounded"), *TINY]) == 0
    captured = capsys.readouterr()
    note = [line for line in captured.err.splitlines() if line.startswith("safeplan train:")]
    assert note == ["safeplan train: --steps 150 rounds up to whole epochs of 100 env steps: 2 epochs, 200 env steps"]
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert (summary["requested_steps"], summary["planned_steps"], summary["epochs"], summary["env_steps"]) == (150, 200, 2, 200)
    assert main(["train", "--steps", "100", "--out", str(tmp_path / "exact"), *TINY]) == 0
    captured = capsys.readouterr()
    assert "safeplan train:" not in captured.err  # a whole number of epochs: nothing to say
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert (summary["requested_steps"], summary["planned_steps"], summary["epochs"], summary["env_steps"]) == (100, 100, 1, 100)
