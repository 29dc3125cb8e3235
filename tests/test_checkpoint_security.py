"""Issue 20, item 1: no code runs from data. Checkpoints load weights_only after path, type, size and
digest checks (learning.checkpoint_trust), on every loader and on the policy node's announce."""
import hashlib
import io
import json
import os
import pickle
import pickletools
import re
import threading
import time
import zipfile

import numpy as np
import pytest
import torch

from safeplan_learner.algos.registry import resolve
from safeplan_learner.commands.graph import plan_graph
from safeplan_learner.commands.train import train
from safeplan_learner.experiments.evaluate import evaluate, load_trained
from safeplan_learner.learning.checkpoint_trust import (
    MAX_ANNOUNCE_CHARS, REFUSAL_CAUSES, CheckpointGate, CheckpointRef, CheckpointRefused, decode_announce,
    encode_announce, read_checkpoint, read_local_checkpoint)
from safeplan_learner.learning.trainer import Trainer
from safeplan_learner.recorded.policy_runner import PolicyRunner
from safeplan_learner.recorded.rollout_learner import RolloutLearner

SMALL = {"train.steps_per_epoch": 200, "train.n_envs": 2}


class OpensMarker:
    """Unpickling this calls open(marker, "w"): code of the file's choosing."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def names_open(data: bytes) -> bool:
    """Whether pickle ``data`` imports the open function (read with pickletools, never unpickled)."""
    ops = [(op.name, arg) for op, arg, _ in pickletools.genops(data)]
    strings = [arg for name, arg in ops if name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE")]
    return any(name == "GLOBAL" and arg.endswith(" open") for name, arg in ops) or "open" in strings


def malicious_checkpoint(path, marker) -> bytes:
    """A torch.save'd dict shaped like a checkpoint whose 'ac' opens ``marker``; the bytes written."""
    buffer = io.BytesIO()
    torch.save({"ac": OpensMarker(marker), "epoch": 1, "task": "goal_nav", "algo": "ppo", "seed": 0, "config": {}}, buffer)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buffer.getvalue())
    with zipfile.ZipFile(path) as archive:
        pickled = archive.read(next(n for n in archive.namelist() if n.endswith("data.pkl")))
    assert names_open(pickled)  # the payload is real: only loading it would run open()
    return buffer.getvalue()


def one_line_naming(refusal: CheckpointRefused, cause: str, limit: int = 300):
    text = str(refusal)
    assert refusal.cause == cause and f"({cause})" in text, text
    # a path counts as 80 characters (a serial run's tmp path), however long pytest-xdist's worker folders make it
    assert "\n" not in text and len(re.sub(r"/\S*pytest-of-\S*", "P" * 80, text)) < limit, text


@pytest.fixture(scope="module")
def learner_run(tmp_path_factory):
    """A RolloutLearner's run folder with its epoch-0 checkpoint (what the graph's policy nodes load)."""
    out = tmp_path_factory.mktemp("learner")
    learner = RolloutLearner("goal_nav", resolve("ppo_buffer", {"train.n_envs": 1}), 0, out)
    learner.save()
    return learner


def ref_for(path, epoch=0) -> CheckpointRef:
    return CheckpointRef(os.path.abspath(path), hashlib.sha256(open(path, "rb").read()).hexdigest(), epoch)


# -- the malicious pickle, on every loader ----------------------------------------------------------

def test_a_malicious_pickle_runs_nothing_on_any_loader(tmp_path):
    marker = tmp_path / "MARKER"
    run = tmp_path / "run"
    evil = run / "checkpoint.pt"
    malicious_checkpoint(evil, marker)
    runner = PolicyRunner("goal_nav")
    before = {k: v.clone() for k, v in runner.ac.state_dict().items()}
    with pytest.raises(CheckpointRefused) as refused:
        runner.load(evil)
    one_line_naming(refused.value, "unsafe_pickle")
    assert "open" in str(refused.value)
    with pytest.raises(CheckpointRefused) as refused:  # safeplan train --resume
        train("goal_nav", "ppo", 200, 0, run, resume=True, overrides=SMALL, quiet=True)
    one_line_naming(refused.value, "unsafe_pickle")
    for load in (load_trained, lambda path: evaluate(path, 1)):  # safeplan evaluate
        with pytest.raises(CheckpointRefused) as refused:
            load(evil)
        one_line_naming(refused.value, "unsafe_pickle")
    gate = CheckpointGate(run)  # the policy node's announce, with the right digest
    with pytest.raises(CheckpointRefused) as refused:
        gate.receive(encode_announce(ref_for(evil, 1)), runner.load_state)
    one_line_naming(refused.value, "unsafe_pickle")
    assert gate.refused["unsafe_pickle"] == 1 and gate.reloads == 0
    plain = run / "plain.pkl"  # a bare pickle, not torch's zip
    for protocol in (2, 4):
        plain.write_bytes(pickle.dumps({"ac": OpensMarker(marker)}, protocol=protocol))
        assert names_open(plain.read_bytes())
        with pytest.raises(CheckpointRefused) as refused:
            runner.load(plain)
        assert refused.value.cause in ("unsafe_pickle", "not_a_checkpoint") and "\n" not in str(refused.value)
    assert not marker.exists()
    assert all(torch.equal(v, before[k]) for k, v in runner.ac.state_dict().items())


def test_an_old_checkpoint_with_numpy_arrays_is_refused_in_one_line(tmp_path):
    path = tmp_path / "old.pt"
    torch.save({"agent": {"replay": {"obs": np.zeros((4, 3), np.float32)}}, "epoch": 1}, path)
    with pytest.raises(CheckpointRefused) as refused:
        read_local_checkpoint(path).state()
    one_line_naming(refused.value, "unsafe_pickle", 500)
    assert "numpy" in str(refused.value) and "rewritten" in str(refused.value)


# -- paths, file types, sizes, digests ---------------------------------------------------------------

def test_paths_types_sizes_and_digests_are_checked_before_anything_is_read(tmp_path, learner_run):
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    genuine = learner_run.out / "checkpoints" / "epoch_0000.pt"
    (folder / "epoch_0000.pt").write_bytes(genuine.read_bytes())
    good = ref_for(folder / "epoch_0000.pt")
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "epoch_0000.pt").write_bytes(genuine.read_bytes())
    (folder / "out_link.pt").symlink_to(other / "epoch_0000.pt")
    (folder / "in_link.pt").symlink_to(folder / "epoch_0000.pt")
    (folder / "sub").mkdir()
    os.mkfifo(folder / "fifo.pt")
    cases = {
        "outside_folder": [other / "epoch_0000.pt", f"{folder}/../elsewhere/epoch_0000.pt",
                           f"{folder}/sub/../epoch_0000.pt", folder / "out_link.pt"],
        "symlink": [folder / "in_link.pt"],
        "not_regular_file": [folder / "fifo.pt", folder / "sub"],
        "unreadable": [folder / "missing.pt"],
    }
    runner = PolicyRunner("goal_nav")
    gate = CheckpointGate(folder)
    for cause, paths in cases.items():
        for path in paths:
            announce = encode_announce(CheckpointRef(str(path), good.sha256, 0))
            done = {}
            worker = threading.Thread(target=lambda: done.update(error=_refusal(gate, announce, runner)), daemon=True)
            started = time.monotonic()
            worker.start()
            worker.join(timeout=5.0)
            assert not worker.is_alive(), f"{path} blocked the loader"  # a FIFO must never be opened
            assert time.monotonic() - started < 1.0, path
            one_line_naming(done["error"], cause)
    with pytest.raises(CheckpointRefused) as refused:
        gate.receive(encode_announce(CheckpointRef(good.path, "0" * 64, 0)), runner.load_state)
    one_line_naming(refused.value, "digest_mismatch")
    small = CheckpointGate(folder, max_bytes=1000)
    with pytest.raises(CheckpointRefused) as refused:
        small.receive(encode_announce(good), runner.load_state)
    one_line_naming(refused.value, "too_large")
    expected = {cause: len(paths) for cause, paths in cases.items()}
    assert {c: n for c, n in gate.refused.items() if n} == {**expected, "digest_mismatch": 1}
    assert gate.reloads == 0 and runner.version == 0 and runner.checkpoint is None  # nothing changed
    assert gate.receive(encode_announce(good), runner.load_state) == good and runner.sha256 == good.sha256


def _refusal(gate, announce, runner):
    try:
        gate.receive(announce, runner.load_state)
    except CheckpointRefused as error:
        return error
    return None


def test_an_oversized_local_file_and_a_fifo_are_refused_by_the_cli_loaders(tmp_path, learner_run):
    genuine = learner_run.out / "checkpoints" / "epoch_0000.pt"
    with pytest.raises(CheckpointRefused) as refused:
        PolicyRunner("goal_nav").load(genuine, max_bytes=100)
    one_line_naming(refused.value, "too_large")
    fifo = tmp_path / "checkpoint.pt"
    os.mkfifo(fifo)
    started = time.monotonic()
    with pytest.raises(CheckpointRefused) as refused:
        Trainer("goal_nav", resolve("ppo", SMALL), 0, tmp_path).load()
    one_line_naming(refused.value, "not_regular_file")
    with pytest.raises(CheckpointRefused) as refused:
        load_trained(fifo)
    one_line_naming(refused.value, "not_regular_file")
    assert time.monotonic() - started < 10.0  # (the Trainer's own start-up included)


def test_a_megabyte_path_never_reaches_a_message_in_full(tmp_path):
    huge = "/" + "a" * 1_000_000
    for attempt in (lambda: decode_announce(json.dumps({"path": huge, "sha256": "0" * 64, "epoch": 0})),
                    lambda: read_checkpoint(huge, tmp_path, "0" * 64),
                    lambda: read_checkpoint(huge + "/../x.pt", tmp_path),
                    lambda: PolicyRunner("goal_nav").load(huge)):
        with pytest.raises(CheckpointRefused) as refused:
            attempt()
        assert "\n" not in str(refused.value) and len(str(refused.value)) < 300
        assert refused.value.cause in ("bad_announce", "outside_folder", "unreadable")
    with pytest.raises(CheckpointRefused, match=r"\(bad_announce\).*more than 4096"):
        decode_announce("x" * (MAX_ANNOUNCE_CHARS + 1))


# -- the announce format -----------------------------------------------------------------------------

def test_the_announce_is_a_small_strict_json_object():
    ref = CheckpointRef("/run/learner/checkpoints/epoch_0003.pt", "ab" * 32, 3)
    data = encode_announce(ref)
    assert json.loads(data) == {"path": ref.path, "sha256": ref.sha256, "epoch": 3} and decode_announce(data) == ref
    bad = ["/run/x.pt", "not json", "[1, 2]", "{}", '{"path": "/a", "sha256": "%s"}' % ("0" * 64),
           json.dumps({"path": "/a", "sha256": "0" * 64, "epoch": 1, "extra": 1}),
           '{"path": "/a", "path": "/b", "sha256": "%s", "epoch": 1}' % ("0" * 64),
           json.dumps({"path": "relative/x.pt", "sha256": "0" * 64, "epoch": 1}),
           json.dumps({"path": 7, "sha256": "0" * 64, "epoch": 1}),
           json.dumps({"path": "/a\u0000b", "sha256": "0" * 64, "epoch": 1}),
           json.dumps({"path": "/a", "sha256": "0" * 63, "epoch": 1}),
           json.dumps({"path": "/a", "sha256": "AB" * 32, "epoch": 1}),
           json.dumps({"path": "/a", "sha256": "0" * 64, "epoch": True}),
           json.dumps({"path": "/a", "sha256": "0" * 64, "epoch": 1.0}),
           json.dumps({"path": "/a", "sha256": "0" * 64, "epoch": -1}),
           "[" * 3000 + "]" * 1000]
    for data in bad:
        with pytest.raises(CheckpointRefused) as refused:
            decode_announce(data)
        one_line_naming(refused.value, "bad_announce")
    with pytest.raises(CheckpointRefused):
        encode_announce(CheckpointRef("/" + "a" * MAX_ANNOUNCE_CHARS, "0" * 64, 0))  # what a receiver would refuse
    with pytest.raises(CheckpointRefused, match="bad_announce"):
        decode_announce(b"{}")


def test_an_announce_whose_epoch_is_not_the_files_is_refused(learner_run):
    ref = learner_run.last_saved
    runner = PolicyRunner("goal_nav")
    gate = CheckpointGate(learner_run.out / "checkpoints")
    with pytest.raises(CheckpointRefused) as refused:
        gate.receive(encode_announce(CheckpointRef(ref.path, ref.sha256, 5)), runner.load_state)
    one_line_naming(refused.value, "bad_announce")
    assert runner.checkpoint is None and gate.refused["bad_announce"] == 1


# -- genuine checkpoints round-trip -----------------------------------------------------------------

def test_a_learner_checkpoint_round_trips_through_its_announce(tmp_path):
    learner = RolloutLearner("goal_nav", resolve("ppo_buffer", {"train.n_envs": 1}), 0, tmp_path)
    kept = learner.save()
    ref = learner.last_saved
    assert ref.path == str(kept.absolute()) and ref.epoch == 0 and ref == ref_for(kept)
    assert (tmp_path / "checkpoint.pt").read_bytes() == kept.read_bytes()  # one serialisation, both files
    with torch.no_grad():
        for parameter in learner.ac.parameters():
            parameter.add_(0.25)
    learner.epoch = 1
    learner.save()
    runner = PolicyRunner("goal_nav")
    gate = CheckpointGate(tmp_path / "checkpoints")
    assert gate.receive(encode_announce(learner.last_saved), runner.load_state) == learner.last_saved
    assert runner.version == 1 and gate.reloads == 1 and runner.sha256 == learner.last_saved.sha256
    assert all(torch.equal(a, b) for a, b in zip(runner.ac.parameters(), learner.ac.parameters()))
    assert gate.receive(encode_announce(learner.last_saved), runner.load_state) is None  # latched re-announce: skipped
    assert gate.reloads == 1 and sum(gate.refused.values()) == 0


def test_trainer_checkpoints_hold_only_plain_values_and_resume(tmp_path):
    train("survival_nav", "fear", 200, 0, tmp_path / "fear", overrides={**SMALL, "algo.learning_starts": 100}, quiet=True)
    state = read_local_checkpoint(tmp_path / "fear" / "checkpoint.pt").state()  # weights_only: it would refuse numpy
    assert isinstance(state["agent"]["replay"]["obs"], torch.Tensor) and state["epoch"] == 1
    resumed = train("survival_nav", "fear", 400, 0, tmp_path / "fear", resume=True,
                    overrides={**SMALL, "algo.learning_starts": 100}, quiet=True)
    assert resumed["epochs"] == 2
    train("goal_nav", "ppo_lag_buffer", 200, 0, tmp_path / "ppo", overrides=SMALL, quiet=True)
    trained = load_trained(tmp_path / "ppo" / "checkpoint.pt")
    assert trained.epoch == 1 and trained.run.algo == "ppo_lag_buffer"
    trained.close()


# -- the policy node and the graph -------------------------------------------------------------------

def _policy_node(context, **parameters):
    from rclpy.parameter import Parameter
    from safeplan_learner.nodes.policy_node import PolicyNode
    return PolicyNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in
                                                            {"task": "goal_nav", **parameters}.items()])


def test_the_policy_node_refuses_counts_and_reports_bad_announces(ros_context, tmp_path, learner_run):
    from std_msgs.msg import String
    folder = learner_run.out / "checkpoints"
    node = _policy_node(ros_context, checkpoint=str(folder / "epoch_0000.pt"))
    try:
        assert node.checkpoints.folder == folder.resolve() and node.runner.version == 0
        weights = {k: v.clone() for k, v in node.runner.ac.state_dict().items()}
        marker = tmp_path / "MARKER"
        malicious_checkpoint(folder / "evil.pt", marker)
        announces = ["/not/json", encode_announce(ref_for(folder / "evil.pt", 1)),
                     encode_announce(CheckpointRef(str(tmp_path / "x.pt"), "0" * 64, 1)),
                     encode_announce(CheckpointRef(learner_run.last_saved.path, "1" * 64, 1)),
                     encode_announce(learner_run.last_saved)]  # the weights already acting: ignored, not counted
        for data in announces:
            node._on_checkpoint(String(data=data))
        assert not marker.exists()
        assert all(torch.equal(v, weights[k]) for k, v in node.runner.ac.state_dict().items())
        published = []
        node._diagnostics.publish = published.append
        node.publish_diagnostics()
        status = published[0].status[0]
        values = {kv.key: kv.value for kv in status.values}
        assert {cause: values[f"checkpoint_refused_{cause}"] for cause in REFUSAL_CAUSES} == {
            **dict.fromkeys(REFUSAL_CAUSES, "0"), "bad_announce": "1", "unsafe_pickle": "1", "outside_folder": "1",
            "digest_mismatch": "1"}
        assert values["checkpoint_reloads"] == "0" and values["policy_version"] == "0"
        assert status.level == status.WARN and "4 checkpoints refused" in status.message and "\n" not in status.message
    finally:
        (folder / "evil.pt").unlink(missing_ok=True)
        node.destroy_node()


def test_a_policy_node_without_a_checkpoint_folder_refuses_every_announce(ros_context, learner_run):
    from std_msgs.msg import String
    node = _policy_node(ros_context)
    try:
        node._on_checkpoint(String(data=encode_announce(learner_run.last_saved)))
        assert node.checkpoints.refused["no_checkpoint_dir"] == 1 and node.runner.checkpoint is None
    finally:
        node.destroy_node()
    node = _policy_node(ros_context, checkpoint_dir=str(learner_run.out / "checkpoints"))
    try:
        node._on_checkpoint(String(data=encode_announce(learner_run.last_saved)))
        assert node.checkpoints.reloads == 1 and node.runner.sha256 == learner_run.last_saved.sha256
    finally:
        node.destroy_node()


def test_the_learner_nodes_announce_reaches_a_policy_node(ros_context, tmp_path):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from safeplan_learner.nodes.learner_node import LearnerNode
    learner = LearnerNode(context=ros_context, parameter_overrides=[Parameter("out", value=str(tmp_path / "learner")),
                                                                    Parameter("episode_folders", value=[str(tmp_path)])])
    policy = _policy_node(ros_context, checkpoint_dir=str(tmp_path / "learner" / "checkpoints"))
    executor = SingleThreadedExecutor(context=ros_context)
    for node in (learner, policy):
        executor.add_node(node)
    try:
        deadline = time.monotonic() + 20
        while not policy.checkpoints.reloads and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert policy.checkpoints.reloads == 1 and sum(policy.checkpoints.refused.values()) == 0
        assert policy.runner.sha256 == learner.learner.last_saved.sha256 and policy.runner.version == 0
        assert policy.bound["checkpoint_announce"].binding.bound.node == "/learner_node"
        # a second announcer (even naming the real file and digest) is refused on its identity, and counted
        from std_msgs.msg import String
        from safeplan_learner.nodes.policy_node import ANNOUNCE_QOS
        import rclpy
        rogue = rclpy.create_node("rogue", context=ros_context)
        executor.add_node(rogue)
        announce = rogue.create_publisher(String, "checkpoint_announce", ANNOUNCE_QOS)
        announce.publish(String(data=encode_announce(learner.learner.last_saved)))
        deadline = time.monotonic() + 10
        while not policy.bound["checkpoint_announce"].refused["foreign_publisher"] and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert policy.bound["checkpoint_announce"].refused["foreign_publisher"] >= 1 and policy.checkpoints.reloads == 1
        assert policy.report()[2]["refused_foreign_publisher"] >= 1 and policy.report()[0]
        executor.remove_node(rogue)
        rogue.destroy_node()
    finally:
        executor.shutdown()
        for node in (learner, policy):
            node.destroy_node()


def test_the_graph_gives_each_policy_node_the_learners_checkpoint_folder(tmp_path):
    nodes = plan_graph("goal_nav", "ppo_buffer", 100, 0, tmp_path, robots=2)
    policies = [n for n in nodes if n.executable == "policy_node"]
    assert len(policies) == 2
    for node in policies:
        assert node.parameters["checkpoint_dir"] == str(tmp_path / "learner" / "checkpoints")
        assert os.path.dirname(node.parameters["checkpoint"]) == node.parameters["checkpoint_dir"]
