"""Each package.xml declares, as rosdep keys, exactly what its Python code imports.

The imports are read with ast from every .py file of the package (function-level imports
included), standard library and the package itself left out. A new import fails here until
it is added to MODULE_KEYS (module -> rosdep key) and to the package's <exec_depend>s.
"""
import ast
import sys
from pathlib import Path

from catkin_pkg.package import parse_package

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGES = ("safeplan_shield", "safeplan_sim", "safeplan_learner")

# Python module (or dotted submodule) -> rosdep key. ROS packages are their own key. Keys with
# -pip install from PyPI; mcap-ros2-support is the key's own name (rosdistro's python.yaml).
MODULE_KEYS = {
    **{ros: ros for ros in ("rclpy", "std_msgs", "std_srvs", "rcl_interfaces", "diagnostic_msgs", "geometry_msgs",
                            "builtin_interfaces", "visualization_msgs", "ament_index_python", "safeplan_interfaces", "safeplan_shield",
                            "safeplan_sim", "safeplan_learner")},
    "numpy": "python3-numpy",
    "sklearn": "python3-sklearn",
    "threadpoolctl": "python3-sklearn",  # scikit-learn's own dependency; no rosdep key of its own
    "scipy": "python3-scipy",
    "yaml": "python3-yaml",
    "PIL": "python3-pil",
    "imageio": "python3-imageio",
    "matplotlib": "python3-matplotlib",
    "tqdm": "python3-tqdm",
    "torch": "python3-torch",
    "torch.utils.tensorboard": "python3-tensorboard-pip",  # torch's TensorBoard writer needs PyPI tensorboard
    "mujoco": "python3-mujoco-pip",
    "gymnasium": "python3-gymnasium-pip",
    "gymnasium_robotics": "python3-gymnasium-robotics-pip",
    "mcap": "mcap-ros2-support",  # PyPI mcap comes with mcap-ros2-support
    "mcap_ros2": "mcap-ros2-support",
    "lz4": "mcap-ros2-support",  # mcap's chunk compressions, read directly by mcap_io's checked reader
    "zstandard": "mcap-ros2-support",
}
# Imported only on an opt-in path, so not a dependency of the package.
OPTIONAL = {"ray": "safeplan experiment --backend ray (requirements-ray.txt)"}


def imported_modules(package: str) -> dict[str, set[str]]:
    """Third-party dotted module names imported by the package -> the files importing them."""
    found: dict[str, set[str]] = {}
    for path in sorted((SRC / package / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top != package and top not in OPTIONAL:
                    found.setdefault(name, set()).add(path.name)
    return found


def needed_keys(module: str) -> set[str]:
    parts = module.split(".")
    prefixes = [".".join(parts[:i]) for i in range(1, len(parts) + 1)]
    return {MODULE_KEYS[p] for p in prefixes if p in MODULE_KEYS}


def declared_keys(package: str) -> set[str]:
    manifest = parse_package(str(SRC / package / "package.xml"))
    manifest.validate()
    return {d.name for d in manifest.exec_depends}


def test_every_import_is_a_declared_dependency_and_every_dependency_is_imported():
    for package in PACKAGES:
        modules = imported_modules(package)
        unknown = sorted(m for m in modules if m.split(".")[0] not in MODULE_KEYS)
        assert not unknown, f"{package}: add a rosdep key for {unknown} to MODULE_KEYS and package.xml"
        needed = {key: sorted({f for m, files in modules.items() if key in needed_keys(m) for f in files})
                  for key in set().union(*map(needed_keys, modules))}
        declared = declared_keys(package)
        assert not set(needed) - declared, \
            f"{package}/package.xml lacks {({k: needed[k] for k in set(needed) - declared})}"
        assert not declared - set(needed), f"{package}/package.xml declares {sorted(declared - set(needed))}, never imported"


def test_the_scan_sees_imports_in_functions_and_submodules():
    """The scanner itself: function-level and dotted imports count, the standard library does not."""
    shield = imported_modules("safeplan_shield")
    assert "sklearn.cluster" in shield and "threadpoolctl" in shield and "json" not in shield
    learner = imported_modules("safeplan_learner")
    assert "torch.utils.tensorboard" in learner  # imported inside a function of commands/train.py
    assert needed_keys("torch.utils.tensorboard") == {"python3-torch", "python3-tensorboard-pip"}
    assert "ray" not in learner and needed_keys("mcap_ros2._dynamic") == {"mcap-ros2-support"}
