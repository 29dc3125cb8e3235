import json
import subprocess
import sys

from safeplan_learner.commands.cli import main
from safeplan_shield.nodes.ros_env import keep_dds_local

CORE_MODULES = ["safeplan_shield", "safeplan_shield.core.actions", "safeplan_shield.core.buffer", "safeplan_shield.core.clustering",
                "safeplan_shield.core.shield", "safeplan_shield.core.persistence", "safeplan_shield.messaging.session",
                "safeplan_shield.core.benchmark", "safeplan_shield.messaging.messages", "safeplan_shield.messaging.twist_filter",
                "safeplan_sim", "safeplan_sim.mcap_io", "safeplan_sim.recorder", "safeplan_sim.replay", "safeplan_sim.lockstep",
                "safeplan_sim.nav_tasks", "safeplan_sim.manipulation", "safeplan_learner", "safeplan_learner.learning.trainer",
                "safeplan_learner.commands.train"]


def test_core_modules_never_import_rclpy():
    code = f"import sys; [__import__(m) for m in {CORE_MODULES!r}]; print('rclpy' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"


def test_bench_shield_prints_a_table_then_one_json_line(capsys):
    assert main(["bench-shield", "--sizes", "300", "--dims", "4", "--rules", "sqrt", "brute_force",
                 "--episodes", "2", "--queries", "50"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].split()[:3] == ["n", "dim", "rule"] and len(lines) == 4
    rows = json.loads(lines[-1])["rows"]
    assert [(r["n"], r["dim"], r["rule"]) for r in rows] == [(300, 4, "sqrt"), (300, 4, "brute_force")]
    for key in ("query_p50_us", "query_p99_us", "rebuild_ms", "inertia_ratio", "peak_mb"):
        assert key in rows[0]
    assert rows[0]["inertia_ratio"] > 0 and rows[1]["inertia_ratio"] is None
    assert rows[0]["clusters"] == 17 and rows[0]["query_p99_us"] >= rows[0]["query_p50_us"] > 0


def test_unknown_command_gives_one_line_with_the_choices(capsys):
    assert main(["trian"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "safeplan: unknown command 'trian'; valid commands: train, graph, replay, experiment, evaluate, bench-shield"


def test_dds_defaults_to_localhost_but_an_explicit_range_is_kept():
    env = {}
    assert keep_dds_local(env) == "LOCALHOST" and env == {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    assert keep_dds_local({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}) == "SUBNET"
