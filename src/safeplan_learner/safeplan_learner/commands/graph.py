"""``safeplan graph``: the whole node graph as processes, started the way ``ros2 run`` starts them (no rclpy).

Per robot i (namespace /robot<i>): sim_node, policy_node, shield_node (the *_buffer
algorithms) and recorder_node; one learner_node for all. Each is ``<exe> --ros-args
-r __ns:=... -p name:=value``, the executable resolved like ``ros2 run`` (through the
ament index when AMENT_PREFIX_PATH names a colcon install, else the venv's console
script). The ``shape`` (SHAPES) chooses which of a robot's nodes run together in one
``graph_container`` process (nodes/container.py: the same nodes with the same arguments, on
one executor); the default, ``loop``, holds the sim, policy and shield, the recorder and the
learner are processes of their own (docs/benchmarks.md, issue 24, measures every shape).
Children get their own session (Ctrl-C reaches only this launcher, which then
stops them in order) and die with the launcher (PR_SET_PDEATHSIG), so none is orphaned.
A graph that records no step for ``stall_timeout`` seconds is stopped and reported ``stalled``.

Folder layout under ``out``: learner/ (checkpoint.pt, checkpoints/, metrics.csv,
progress.json), robot<i>/episodes/*.mcap, robot<i>/shield_buffer.npz, logs/<node>.log.
The summary counts two sets apart, each over itself: ``recorded`` (and the top-level
``episodes``, ``failures``, ``interventions``, ``failure_causes``) over the complete episode
files, and ``trained`` over the episodes the learner's updates used. The sims stop as soon
as the last update's episodes are in, so little is recorded that training does not use.
"""
from __future__ import annotations

import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..recorded.rollout_learner import GRAPH_ALGOS
from ..algos.registry import ALGOS

FLEET_TOPIC = "/fleet/recoveries"
ANNOUNCE_TOPIC = "/checkpoint_announce"
# Seconds the sim waits, once every endpoint shows in the graph, for the links it cannot see
# (policy -> shield) to match. Cold starts lost the shield's first 4 actions with 0.5 s and
# 2 with 2 s: a participant that misses another's first announcements waits for the next
# periodic one (Fast DDS: every 3 s), so this covers one period.
START_DELAY = 4.0
# In a container every link is in-process: what it waits for is the learner's announce topic, whose
# remote participant the sim does not wait on (the policy starts from the initial checkpoint file).
COMPOSED_START_DELAY = 1.0
COMPOSED = ("sim_node", "policy_node", "shield_node", "recorder_node")  # what ``compose`` puts in a robot's container
# Graph shapes: the node kinds each robot's container holds (None: a process per node, as ros2 run starts them).
# "loop": the sim -> policy -> shield -> sim loop in one process, the recorder (a sink) on another core.
SHAPES = {"loop": ("sim_node", "policy_node", "shield_node"), "composed": COMPOSED, "processes": None}
DEFAULT_SHAPE = "loop"
STOP_ORDER = ("sim_node", "policy_node", "shield_node", "recorder_node", "learner_node")
# A graph whose recorded steps do not grow for this long is stopped and reported as stalled.
STALL_TIMEOUT_S = 180.0
POLL_S = 0.1  # how often the launcher reads progress.json (the sims stop this soon after the last update's data)
BAR_S = 0.5  # how often the progress bar is redrawn (a log file gets a line each time)


def find_executable(package: str, executable: str) -> str:
    """What ``ros2 run PACKAGE EXECUTABLE`` runs: <prefix>/lib/<package>/<executable> of the
    ament prefix holding the package, else the console script next to this Python."""
    for prefix in filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)):
        if (Path(prefix) / "share/ament_index/resource_index/packages" / package).is_file():
            candidate = Path(prefix) / "lib" / package / executable
            if candidate.is_file():
                return str(candidate)
    for candidate in (Path(sys.executable).parent / executable, shutil.which(executable)):
        if candidate and Path(candidate).is_file():
            return str(candidate)
    raise ValueError(f"cannot find executable {executable} of package {package} (build with colcon or pip install -e)")


@dataclass
class NodeProcess:
    name: str  # unique label, e.g. robot0/sim_node
    package: str
    executable: str
    namespace: str = "/"
    parameters: dict = field(default_factory=dict)
    remaps: dict = field(default_factory=dict)

    def ros_args(self) -> list[str]:
        args = ["--ros-args", "-r", f"__ns:={self.namespace}"]
        for source, target in self.remaps.items():
            args += ["-r", f"{source}:={target}"]
        for key, value in self.parameters.items():
            args += ["-p", f"{key}:={json.dumps(value) if isinstance(value, (list, str)) else value}"]
        return args

    def command(self) -> list[str]:
        return [find_executable(self.package, self.executable), *self.ros_args()]


@dataclass
class ContainerProcess:
    """Several nodes in one graph_container process (nodes/container.py), one executor for all."""
    name: str  # unique label, e.g. robot0/container
    members: list[NodeProcess]

    def holds(self, kind: str) -> bool:
        return any(member.name.endswith(kind) for member in self.members)

    def command(self) -> list[str]:
        spec = [{"package": m.package, "executable": m.executable, "ros_args": m.ros_args()} for m in self.members]
        return [find_executable("safeplan_learner", "graph_container"), "--nodes", json.dumps(spec)]


def compose(nodes: list[NodeProcess], together: tuple | None = COMPOSED,
            start_delay: float = COMPOSED_START_DELAY) -> list:
    """The plan with each robot's nodes (robot<i>/...) of the kinds ``together`` in one ContainerProcess at the
    place of the first of them; the others stay processes (the learner always: its updates would stall the
    executor). Inside a container the links match in-process, so its sim waits ``start_delay``, not START_DELAY.
    ``together`` None (SHAPES["processes"]): the plan as it is."""
    if together is None:
        return list(nodes)
    planned, containers = [], {}
    for node in nodes:
        robot, _, _ = node.name.rpartition("/")
        if not robot or node.executable not in together:
            planned.append(node)
            continue
        if node.executable == "sim_node":
            node.parameters["start_delay"] = start_delay
        if robot not in containers:
            containers[robot] = ContainerProcess(f"{robot}/container", [])
            planned.append(containers[robot])
        containers[robot].members.append(node)
    return planned


def plan_graph(task: str, algo: str, steps: int, seed: int, out: Path, robots: int = 1, copies: int = 1,
               steps_per_epoch: int = 4000, action_timeout: float = 0.5) -> list[NodeProcess]:
    """The processes of one graph, in start order (learner first: it writes the initial weights)."""
    if algo not in GRAPH_ALGOS:
        raise ValueError(f"safeplan graph runs {', '.join(GRAPH_ALGOS)}; got {algo!r}")
    if robots < 1 or copies < 1 or steps < 1:
        raise ValueError(f"need --robots >= 1, --copies >= 1 and --steps >= 1; got {robots}, {copies}, {steps}")
    import safeplan_sim
    env = safeplan_sim.make_task(task).unwrapped
    feature_dim, space, (feature_low, feature_high) = env.feature_size, env.action_space, env.feature_bounds
    env.close()
    shielded = ALGOS[algo].shield
    folders = [str(out / f"robot{i}" / "episodes") for i in range(robots)]
    nodes = [NodeProcess("learner_node", "safeplan_learner", "learner_node", parameters={
        "task": task, "algo": algo, "seed": seed, "out": str(out / "learner"), "episode_folders": folders,
        "steps_per_epoch": steps_per_epoch, "total_steps": steps}, remaps={"checkpoint_announce": ANNOUNCE_TOPIC})]
    checkpoints = out / "learner" / "checkpoints"  # the learner's: the only folder policy nodes load announces from
    initial = str(checkpoints / "epoch_0000.pt")
    for i in range(robots):
        ns, sim_seed = f"/robot{i}", seed * 1000 + i
        nodes.append(NodeProcess(f"robot{i}/recorder_node", "safeplan_sim", "recorder_node", ns,
                                 {"folder": folders[i], "task": task, "seed": sim_seed, "copies": copies}))
        if shielded:
            shield = {"feature_dim": feature_dim, "copies": copies, "buffer_path": str(out / f"robot{i}" / "shield_buffer.npz"),
                      "feature_low": float(feature_low), "feature_high": float(feature_high)}  # the task's declared b(s) range
            if hasattr(space, "n"):
                shield.update(action_kind="discrete", n_actions=int(space.n))
            else:
                shield.update(action_kind="continuous", action_low=space.low.tolist(), action_high=space.high.tolist())
            if robots > 1:  # the fleet is this graph's own shields, by node name (docs/security.md)
                shield["fleet_topic"] = FLEET_TOPIC
                shield["fleet_allowed_publishers"] = [f"/robot{j}/shield_node" for j in range(robots) if j != i]
            nodes.append(NodeProcess(f"robot{i}/shield_node", "safeplan_shield", "shield_node", ns, shield))
        nodes.append(NodeProcess(f"robot{i}/policy_node", "safeplan_learner", "policy_node", ns,
                                 {"task": task, "seed": sim_seed, "checkpoint": initial, "checkpoint_dir": str(checkpoints)},
                                 {"checkpoint_announce": ANNOUNCE_TOPIC, **({} if shielded else {"proposed_action": "executed_action"})}))
        nodes.append(NodeProcess(f"robot{i}/sim_node", "safeplan_sim", "sim_node", ns,
                                 {"task": task, "seed": sim_seed, "copies": copies, "action_timeout": float(action_timeout),
                                  "min_subscribers": 3 if shielded else 2, "start_delay": START_DELAY,
                                  # the recorder (and the shield) listen to every topic before the first step;
                                  # intervention=2: the recorder and the sim (it colours the scene's robot)
                                  "start_topics": ["executed_action=2", "policy_info=1", "scene=1", "scene_static=1"] + (
                                      ["proposed_action=2", "intervention=2"] if shielded else [])}))
    return nodes


def _die_with_parent() -> None:
    try:  # Linux: the child gets SIGTERM when the launcher dies, however it dies
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


class GraphRunner:
    """Start, watch and stop the processes of a plan."""

    def __init__(self, nodes: list, out: Path):
        self.nodes, self.out = nodes, Path(out)  # NodeProcess and ContainerProcess entries
        self.planned = {node.name: node for node in nodes}
        self.processes: dict[str, subprocess.Popen] = {}
        self.stopped: dict[str, int] = {}  # name -> exit code of the processes stopped so far
        self.sims_stopped = False
        (self.out / "logs").mkdir(parents=True, exist_ok=True)

    def start(self, node) -> None:
        log = (self.out / "logs" / f"{node.name.replace('/', '.')}.log").open("w")
        self.processes[node.name] = subprocess.Popen(node.command(), stdout=log, stderr=subprocess.STDOUT,
                                                     stdin=subprocess.DEVNULL, start_new_session=True,
                                                     preexec_fn=_die_with_parent, env=os.environ.copy())
        log.close()

    def start_all(self, ready_timeout: float = 60.0) -> None:
        learner, rest = self.nodes[0], self.nodes[1:]
        self.start(learner)
        initial = self.out / "learner" / "checkpoints" / "epoch_0000.pt"
        deadline = time.monotonic() + ready_timeout
        while not initial.exists():
            self.check_alive()
            if time.monotonic() > deadline:
                raise RuntimeError(f"learner_node wrote no initial checkpoint in {ready_timeout:.0f} s (see {self.log('learner_node')})")
            time.sleep(0.1)
        for node in rest:
            self.start(node)

    def log(self, name: str) -> Path:
        return self.out / "logs" / f"{name.replace('/', '.')}.log"

    def check_alive(self, allow: tuple = ()) -> None:
        for name, process in self.processes.items():
            if process.poll() is not None and name not in allow and name not in self.stopped:
                tail = self.log(name).read_text().strip().splitlines()[-1:] or ["(no output)"]
                raise RuntimeError(f"{name} exited with code {process.returncode}: {tail[0]} (log: {self.log(name)})")

    def _holds(self, name: str, kind: str) -> bool:
        planned = self.planned[name]
        return planned.holds(kind) if isinstance(planned, ContainerProcess) else name.endswith(kind)

    def stop_sims(self, timeout: float = 15.0) -> None:
        """Stop the sims only: sim processes get SIGINT (and are waited for), containers SIGUSR1 (their sims
        stop, their other nodes run on)."""
        self.sims_stopped = True
        for name, process in self.processes.items():
            if isinstance(self.planned[name], ContainerProcess) and process.poll() is None:
                process.send_signal(signal.SIGUSR1)
        self.stop("sim_node", timeout, containers=False)

    def stop(self, kind: str, timeout: float = 15.0, containers: bool = True) -> None:
        """SIGINT every process holding a node whose name ends with ``kind`` (a container stops all its nodes),
        SIGKILL what ignores it; codes go to ``stopped``."""
        group = [(n, p) for n, p in self.processes.items() if n not in self.stopped and self._holds(n, kind)
                 and (containers or not isinstance(self.planned[n], ContainerProcess))]
        for _, process in group:
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        for name, process in group:
            try:
                self.stopped[name] = process.wait(timeout)
            except subprocess.TimeoutExpired:
                process.kill()
                self.stopped[name] = process.wait()

    def stop_all(self, timeout: float = 15.0) -> dict[str, int]:
        """SIGINT in STOP_ORDER (sims first, learner last), SIGKILL what ignores it; returns exit codes."""
        for kind in STOP_ORDER:
            self.stop(kind, timeout)
        return dict(self.stopped)


def read_progress(out: Path) -> dict:
    try:
        return json.loads((out / "learner" / "progress.json").read_text())
    except (OSError, ValueError):
        return {}


def graph_failure_causes(task: str, paths) -> dict:
    """The failure causes and lead times (issue 22) over the recorded episode files ``paths``: per step, c_t and
    the shield's Intervention reason (recorded.failure_accounting), at the task's c_hat."""
    import safeplan_sim

    from ..recorded.failure_accounting import count_episodes
    env = safeplan_sim.make_task(task).unwrapped
    threshold = float(env.config.danger_threshold)
    env.close()
    return count_episodes(paths, threshold)


def run_graph(task: str, algo: str, steps: int, seed: int, out, robots: int = 1, copies: int = 1,
              steps_per_epoch: int = 4000, quiet: bool = False, shape: str = DEFAULT_SHAPE,
              stall_timeout: float = STALL_TIMEOUT_S) -> dict:
    """Start the graph, show progress until the learner has trained ``steps`` steps (or Ctrl-C), stop it cleanly.
    ``shape``: a SHAPES key (which of each robot's nodes share one graph_container process, ``compose``).

    Returns a summary (``stalled``: why it was stopped early, when no step was recorded for ``stall_timeout``
    seconds); raises ValueError on bad input and RuntimeError when a node dies."""
    from tqdm import tqdm

    import safeplan_sim
    task = safeplan_sim.short_name(task)
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise ValueError(f"{out} is not empty; choose another --out (nothing there was touched)")
    if stall_timeout <= 0:
        raise ValueError(f"stall_timeout must be > 0 seconds, got {stall_timeout}")
    if shape not in SHAPES:
        raise ValueError(f"--shape must be one of {', '.join(SHAPES)}; got {shape!r}")
    nodes = plan_graph(task, algo, steps, seed, out, robots, copies, steps_per_epoch)
    runner = GraphRunner(compose(nodes, SHAPES[shape]), out)
    bar = tqdm(total=steps, unit="step", disable=quiet, dynamic_ncols=True, desc=f"graph {algo} on {task}")
    interrupted, stalled, started = False, None, time.monotonic()
    try:
        runner.start_all()
        learner = runner.processes["learner_node"]
        seen, seen_at, shown_at = -1, time.monotonic(), 0.0
        while learner.poll() is None:
            runner.check_alive(allow=("learner_node",))
            progress = read_progress(out)
            recorded = progress.get("recorded_steps", 0)
            if time.monotonic() - shown_at >= BAR_S:
                shown_at = time.monotonic()
                bar.n = min(recorded, steps)
                bar.set_postfix(epochs=progress.get("epochs", 0), fails=progress.get("recorded_failures", 0),
                                shield=progress.get("recorded_interventions", 0), refresh=False)
                bar.refresh()
            if progress.get("final_epoch_in") and not runner.sims_stopped:
                runner.stop_sims()  # the last update's data is in: no more steps than training uses
            if recorded != seen or runner.sims_stopped:
                seen, seen_at = recorded, time.monotonic()
            elif time.monotonic() - seen_at > stall_timeout:
                stalled = (f"no recorded step for {stall_timeout:g} s at {recorded} steps "
                           f"(see {out / 'logs'}); stopped")
                break
            time.sleep(POLL_S)
        if learner.returncode != 0:
            runner.check_alive()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        codes = runner.stop_all()
        bar.close()
    progress = read_progress(out)
    folders = [out / f"robot{i}" / "episodes" for i in range(robots)]
    buffers = [str(p) for p in sorted(out.glob("robot*/shield_buffer.npz"))]
    recorded = sorted(p for f in folders for p in f.glob("episode_*.mcap") if "_incomplete" not in p.stem)
    files = graph_failure_causes(task, recorded)  # every count below it: over the same complete files
    trained = {"epochs": progress.get("epochs", 0), "episodes": progress.get("trained_episodes", 0),
               "steps": progress.get("trained_steps", 0), "failures": progress.get("cumulative_failures", 0),
               "interventions": progress.get("interventions", 0), "return_mean": progress.get("return_mean")}
    return {"task": task, "algo": algo, "robots": robots, "copies": copies, "epochs": trained["epochs"],
            "trained_steps": trained["steps"], "recorded_steps": files["steps"],
            "episodes": files["episodes"], "failures": files["failures"], "interventions": files["interventions"],
            "recorded": {key: files[key] for key in ("episodes", "steps", "failures", "interventions")},
            "trained": trained,
            "incomplete_episode_files": sum(1 for f in folders for p in f.glob("episode_*_incomplete*.mcap")),
            "return_mean": trained["return_mean"], "mcap_folders": [str(f) for f in folders],
            "checkpoint": str(out / "learner" / "checkpoint.pt"), "shield_buffers": buffers,
            "failure_causes": files,
            "wall_s": round(time.monotonic() - started, 1), "interrupted": interrupted, "stalled": stalled,
            "shape": shape,
            "unclean_exits": {name: code for name, code in codes.items() if code not in (0, -signal.SIGINT)}}
