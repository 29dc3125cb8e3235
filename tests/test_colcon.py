"""colcon builds the four packages (three ament_python, one ament_cmake message package), and the
executables sit where `ros2 run` looks."""
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
COLCON = shutil.which("colcon") or str(Path(sys.executable).with_name("colcon"))
PACKAGES = ("safeplan_shield", "safeplan_sim", "safeplan_learner")


def readme_build_commands() -> list[str]:
    """The README's colcon block, up to and including its ``colcon build`` line."""
    text = (REPO / "README.md").read_text()
    block = text[text.index("```bash\nsource scripts/setup_env.sh"):].split("```")[1].splitlines()[1:]
    lines = [line.split("  #")[0].strip() for line in block]
    return lines[: next(i for i, line in enumerate(lines) if line.startswith("colcon build")) + 1]


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """The README's commands, exactly as written, in a workspace whose src/ and scripts/ are the
    repository's (symlinked, so build/, install/ and log/ land here) and with no AMENT_PREFIX_PATH set."""
    root = tmp_path_factory.mktemp("colcon_ws")
    for name in ("src", "scripts"):
        (root / name).symlink_to(REPO / name)
    commands = readme_build_commands()
    assert commands == ["source scripts/setup_env.sh", "colcon build --base-paths src"], commands
    env = {k: v for k, v in os.environ.items() if k != "AMENT_PREFIX_PATH"}
    result = subprocess.run(["bash", "-c", " && ".join(commands)], cwd=root, capture_output=True, text=True,
                            timeout=600, env=env)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert not (REPO / "src" / "build").exists()
    return root / "install"


def sourced_env(install: Path) -> dict:
    """The environment after `. install/setup.sh`, as on a ROS 2 machine."""
    out = subprocess.run(["sh", "-c", f". '{install}/setup.sh' && env -0"], capture_output=True, check=True).stdout
    return dict(item.split("=", 1) for item in out.decode().split("\0") if "=" in item)


def ros2_run_path(env: dict, package: str, executable: str) -> Path:
    """What `ros2 run PKG EXE` resolves: <ament prefix of PKG>/lib/PKG/EXE."""
    for prefix in env["AMENT_PREFIX_PATH"].split(os.pathsep):
        if (Path(prefix) / "share/ament_index/resource_index/packages" / package).is_file():
            return Path(prefix) / "lib" / package / executable
    raise AssertionError(f"{package} is not in the ament index")


def start_then_interrupt(command: list[str], env: dict, ready: str, timeout: float) -> tuple[int, str]:
    """Start a node, wait for its ``ready`` log line, send SIGINT; (exit code, all output)."""
    process = subprocess.Popen(
        command, env={**env, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": os.environ["ROS_DOMAIN_ID"]},
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        deadline = time.monotonic() + timeout
        while not any(ready in line for line in lines):
            assert time.monotonic() < deadline and process.poll() is None, "".join(lines)
            lines.append(process.stdout.readline())
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    return process.returncode, "".join(lines) + output


def test_every_package_is_indexed_with_its_manifest(workspace):
    env = sourced_env(workspace)
    for package in PACKAGES + ("safeplan_interfaces",):
        prefix = ros2_run_path(env, package, "x").parents[2]
        assert (prefix / "share" / package / "package.xml").is_file()
    assert (workspace / "safeplan_interfaces/share/safeplan_interfaces/msg/StepBatch.msg").is_file()
    assert list(workspace.glob("safeplan_interfaces/lib/python3*/site-packages/safeplan_interfaces/msg/_step_batch.py"))
    assert (workspace / "safeplan_shield/share/safeplan_shield/config/shield.yaml").is_file()
    assert len(list((workspace / "safeplan_sim/share/safeplan_sim/config/tasks").glob("*.yaml"))) == 6
    assert list(workspace.glob("safeplan_sim/lib/python3*/site-packages/safeplan_sim/assets/point_arena.xml"))
    for package, executable in (("safeplan_sim", "recorder_node"), ("safeplan_sim", "sim_node"),
                                ("safeplan_shield", "shield_node"), ("safeplan_learner", "safeplan"),
                                ("safeplan_learner", "policy_node")):
        assert os.access(ros2_run_path(env, package, executable), os.X_OK), executable


def test_shield_node_starts_from_the_ros2_run_location_and_stops_on_sigint(workspace, tmp_path):
    env = sourced_env(workspace)
    executable = ros2_run_path(env, "safeplan_shield", "shield_node")
    assert executable.is_file() and os.access(executable, os.X_OK)
    buffer = tmp_path / "buffer.npz"
    returncode, output = start_then_interrupt(
        [str(executable), "--ros-args",
         "--params-file", str(workspace / "safeplan_shield/share/safeplan_shield/config/shield.yaml"),
         "-p", "feature_dim:=4", "-p", f"buffer_path:={buffer}"], env, "shield ready", 30)
    assert returncode == 0, output
    assert buffer.is_file()  # the buffer is saved on shutdown


def test_safeplan_command_is_installed_and_answers(workspace):
    env = sourced_env(workspace)
    result = subprocess.run([str(ros2_run_path(env, "safeplan_learner", "safeplan")), "--help"],
                            env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "bench-shield" in result.stdout


def test_sim_node_starts_from_the_ros2_run_location_and_stops_on_sigint(workspace):
    env = sourced_env(workspace)
    executable = ros2_run_path(env, "safeplan_sim", "sim_node")
    assert executable.is_file() and os.access(executable, os.X_OK)
    returncode, output = start_then_interrupt([str(executable), "--ros-args", "-p", "task:=survival_nav"], env, "sim ready", 60)
    assert returncode == 0, output
