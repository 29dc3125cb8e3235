"""ROS 2 learner node: thin glue over RolloutLearner.

Polls ``episode_folders`` for finished episode MCAP files (the recorder renames each on
close; a file that is not a valid complete typed episode -- corrupt (any CRC), truncated,
incomplete (``*.incomplete.mcap``), unreadable, or recorded in the old Float64MultiArray
layout -- is skipped with one warning line naming it and counted; no file stops the node), and
when an epoch's worth of steps is in, updates, writes
``<out>/checkpoints/epoch_NNNN.pt`` and ``<out>/checkpoint.pt``, appends a row to
``<out>/metrics.csv`` and announces the checkpoint on ``checkpoint_announce``
(std_msgs/String holding ``{"path": <absolute path>, "sha256": <hex digest of the bytes
written>, "epoch": N}``, ``learning.checkpoint_trust.encode_announce``; reliable, transient
local: a policy node that joins late still gets the latest). It writes the initial weights
as epoch 0 at start, so every policy node can start from the same weights, and
``<out>/progress.json`` whenever new data arrives. With ``total_steps`` > 0 it shuts down
after the update that reaches it; progress.json says ``final_epoch_in`` as soon as that
update's episodes are in (before it runs), so the graph stops the sims then.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from std_msgs.msg import String

from safeplan_shield.nodes.node_main import run_node
from safeplan_shield.nodes.node_util import declare

from ..algos.registry import TrainConfig, resolve
from ..learning.checkpoint_trust import encode_announce
from ..recorded.rollout_learner import GRAPH_ALGOS, RolloutLearner, take_epoch
from .policy_node import ANNOUNCE_QOS
from ..recorded.episodes import finished_episode_files
from ..learning.trainer import METRICS, METRICS_FILE, write_metrics

LEARNER_METRICS = METRICS + ["off_policy_steps", "default_actions", "update_s"]


class LearnerNode(Node):
    def __init__(self, **node_options):
        super().__init__("learner_node", **node_options)
        for name, default, text, limits in (
                ("task", "goal_nav", "task short name or id", None),
                ("algo", "ppo_buffer", f"one of {', '.join(GRAPH_ALGOS)}", None),
                ("seed", 0, "run seed", None), ("out", "learner", "run folder: checkpoints, metrics.csv, progress.json", None),
                ("episode_folders", ["episodes"], "folders the recorders write episode files into", None),
                ("steps_per_epoch", TrainConfig.steps_per_epoch, "env steps per update (whole episodes)", (1, None)),
                ("total_steps", 0, "stop after the update reaching this many steps (0 = run until stopped)", (0, None))):
            declare(self, name, default, text, True, limits)  # the ranges refuse steps_per_epoch < 1, total_steps < 0
        declare(self, "poll_period", 0.2, "seconds between folder scans, > 0", False, (0.0, None), "> 0: 0 is refused")
        refused = self._on_set_parameters([self.get_parameter("poll_period")])
        if not refused.successful:
            raise ValueError(refused.reason)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        value = lambda name: self.get_parameter(name).value  # noqa: E731
        import safeplan_sim
        run = resolve(value("algo"), {"train.steps_per_epoch": value("steps_per_epoch"), "train.n_envs": 1},
                      task=safeplan_sim.short_name(value("task")))
        self.out = Path(value("out"))
        self.learner = RolloutLearner(value("task"), run, value("seed"), self.out)
        self.folders = [Path(f) for f in value("episode_folders")]
        self.seen: set[Path] = set()
        self.pending, self.rows, self.rejected, self.failed_updates = [], [], 0, 0
        self.recorded = {"steps": 0, "failures": 0, "interventions": 0}  # every ingested episode, trained on or not
        self.final_epoch_in = False
        self.latest = self.learner.save()  # epoch 0: the weights every policy node starts from
        self._announce = self.create_publisher(String, "checkpoint_announce", ANNOUNCE_QOS)
        self._announce.publish(String(data=encode_announce(self.learner.last_saved)))
        self._write_progress()
        self._timer = self.create_timer(value("poll_period"), self._poll)
        self.get_logger().info(f"learner ready: {value('algo')} on {value('task')}, reading {', '.join(map(str, self.folders))}")

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        for p in parameters:
            if p.name == "poll_period" and not (isinstance(p.value, float) and p.value > 0):
                return SetParametersResult(successful=False, reason=f"poll_period must be a float > 0, got {p.value!r}")
        return SetParametersResult(successful=True)

    def _poll(self) -> None:
        new = [p for p in finished_episode_files(self.folders) if p not in self.seen]
        self.seen.update(new)
        episodes, skipped = self.learner.load_files(new, self.get_logger().warning)
        self.rejected += len(skipped)
        for episode in episodes:
            self.pending.append(episode)
            for key, value in (("steps", episode.length), ("failures", episode.failure), ("interventions", episode.interventions)):
                self.recorded[key] += int(value)
        epoch = take_epoch(self.pending, self.learner.run.train.steps_per_epoch)
        total = self.get_parameter("total_steps").value
        if epoch is not None:
            if total and self.learner.env_steps + sum(e.length for e in epoch) >= total:
                self.final_epoch_in = True
                self._write_progress()  # the data is all in: the sims may stop while this update runs
            try:
                row = self.learner.update(epoch)
            except Exception as error:  # noqa: BLE001 - data that passed validation yet breaks the update
                self.failed_updates += 1
                names = ", ".join(e.path.name for e in epoch[:3]) + (" ..." if len(epoch) > 3 else "")
                self.get_logger().error(f"update from {len(epoch)} episodes ({names}) failed, episodes dropped: "
                                        f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}")
                self._write_progress()
                return
            self.rows.append(row)
            write_metrics(self.out / METRICS_FILE, self.rows, LEARNER_METRICS)
            self.latest = self.learner.save()
            self._announce.publish(String(data=encode_announce(self.learner.last_saved)))
            row = self.rows[-1]
            self.get_logger().info(f"epoch {row['epoch']}: {row['env_steps']} steps, return {row['return_mean']:.2f}, "
                                   f"failures {row['cumulative_failures']}, interventions {row['interventions']}")
        if new or epoch is not None:
            self._write_progress()
        if total and self.learner.env_steps >= total:
            self.get_logger().info(f"reached total_steps={total}; stopping")
            self._timer.cancel()
            self.context.try_shutdown()

    def _write_progress(self) -> None:
        last = self.rows[-1] if self.rows else {}
        progress = {"recorded_steps": self.recorded["steps"], "recorded_failures": self.recorded["failures"],
                    "recorded_interventions": self.recorded["interventions"], "trained_steps": self.learner.env_steps,
                    "epochs": self.learner.epoch, "episodes": len(self.seen) - self.rejected, "rejected_files": self.rejected,
                    "failed_updates": self.failed_updates,
                    "cumulative_failures": self.learner.cumulative_failures,
                    "interventions": sum(r["interventions"] for r in self.rows), "return_mean": last.get("return_mean"),
                    "trained_episodes": sum(int(r["episodes"]) for r in self.rows), "final_epoch_in": self.final_epoch_in,
                    "checkpoint": str(self.latest)}
        self.out.mkdir(parents=True, exist_ok=True)
        temporary = self.out / ".progress.json.tmp"
        temporary.write_text(json.dumps(progress))
        os.replace(temporary, self.out / "progress.json")


def main(args=None) -> int:
    return run_node(LearnerNode, "learner_node", args)

if __name__ == "__main__":
    sys.exit(main())
