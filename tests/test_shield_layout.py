"""safeplan_shield's folder layout (issue 21): pure cores, the message and session layer, and
the rclpy nodes, each in its own folder; no import circle; no pre-layout module path left."""
import ast
import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

import safeplan_shield

PACKAGE = Path(safeplan_shield.__file__).resolve().parent
SETUP = PACKAGE.parent / "setup.py"
FOLDERS = {"core", "messaging", "nodes"}
PURE = ("core", "messaging")  # no rclpy, by import or by source
CONSOLE_SCRIPTS = {"shield_node": "safeplan_shield.nodes.shield_node:main",
                   "cmd_vel_shield": "safeplan_shield.nodes.cmd_vel_node:main"}
OLD_NAMES = ("actions", "batching", "benchmark", "bound_topics", "buffer", "center_groups", "cluster_index",
             "clustering", "cmd_vel_node", "messages", "node_main", "node_util", "persistence", "plans",
             "publisher_binding", "records", "ros_env", "session", "shield", "shield_node", "step_order",
             "twist_filter")
# which folder may import which: nodes sit on messaging, messaging on core, core on itself
MAY_IMPORT = {"core": {"core"}, "messaging": {"core", "messaging"}, "nodes": {"core", "messaging", "nodes"}}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    return ".".join(("safeplan_shield",) + parts).removesuffix(".__init__")


def package_imports(path: Path) -> set[str]:
    """The safeplan_shield modules a file imports (absolute or relative, at any depth)."""
    name, found = module_name(path), set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            if base.split(".")[0] != "safeplan_shield":
                continue
            for alias in node.names:  # `from pkg import module` names a module when one exists
                candidate = f"{base}.{alias.name}"
                found.add(candidate if (PACKAGE.parent / (candidate.replace(".", "/") + ".py")).exists() else base)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "safeplan_shield"}
    return found - {name}


def test_the_package_top_level_holds_only_init_and_three_folders():
    entries = {p.name for p in PACKAGE.iterdir() if p.name != "__pycache__"}
    assert {e for e in entries if (PACKAGE / e).is_file()} == {"__init__.py"}
    assert {e for e in entries if (PACKAGE / e).is_dir()} == FOLDERS
    for folder in FOLDERS:
        assert (PACKAGE / folder / "__init__.py").is_file(), folder


@pytest.mark.parametrize("old", OLD_NAMES)
def test_no_pre_layout_module_path_imports(old):
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(f"safeplan_shield.{old}")


def test_import_graph_has_no_circle_and_points_down_the_layers():
    graph = {module_name(p): package_imports(p) for p in PACKAGE.rglob("*.py")}
    assert "safeplan_shield.core.clustering" in graph and "safeplan_shield.core.center_groups" in graph
    for module, imports in graph.items():
        if module == "safeplan_shield" or module.count(".") < 2:
            continue
        folder = module.split(".")[1]
        for target in imports:
            target_folder = target.split(".")[1] if target.count(".") >= 1 else None
            assert target == "safeplan_shield" and folder == "core" or target_folder in MAY_IMPORT[folder], (module, target)
    assert find_circle(graph) is None


def find_circle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` (module -> modules it imports), or None. The package root
    (its public API, re-exported from core) is left out: nothing it imports imports it back."""
    state: dict[str, str] = {}

    def visit(module, trail):
        state[module] = "open"
        for target in sorted(graph.get(module, ())):
            if target == "safeplan_shield":
                continue
            if state.get(target) == "open":
                return trail[trail.index(target):] + [target]
            if target not in state and (circle := visit(target, trail + [target])):
                return circle
        state[module] = "done"
        return None

    for module in sorted(graph):
        if module not in state and (circle := visit(module, [module])):
            return circle
    return None


def test_the_checks_can_fail():
    """The circle finder finds one, and the AST walk sees relative imports across folders."""
    assert find_circle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_circle({"a": {"b"}, "b": set()}) is None
    assert "safeplan_shield.core.clustering" in package_imports(PACKAGE / "core" / "shield.py")
    assert "safeplan_shield.messaging.messages" in package_imports(PACKAGE / "nodes" / "shield_node.py")


def test_pure_folders_never_import_rclpy():
    modules = sorted(module_name(p) for folder in PURE for p in (PACKAGE / folder).rglob("*.py"))
    code = (f"import importlib, json, sys; [importlib.import_module(m) for m in {modules!r}]; "
            "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] == 'rclpy')))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1]) == []
    for folder in PURE:
        for path in (PACKAGE / folder).rglob("*.py"):
            source = path.read_text()
            assert "import rclpy" not in source and "from rclpy" not in source, path


def test_console_scripts_keep_their_names_and_point_at_nodes():
    setup = SETUP.read_text()
    for name, target in CONSOLE_SCRIPTS.items():
        assert f'"{name} = {target}"' in setup, name
        module, _, function = target.partition(":")
        assert callable(getattr(importlib.import_module(module), function)), target
