"""The house rules, checked: layers only point down, no import cycles, ROS only in the ROS layer,
generated files in step with their source, ruff clean, modules and functions a person can read.

Every import counts, also those inside functions (the CLI imports rclpy lazily, but it is still a
dependency)."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("gimc_ros", "plant_sim_node", "controller_node")
#: who may import whom inside gimc_ros (a layer may always import itself)
ALLOWED = {
    "control": set(),
    "sim": {"control"},
    "experiments": {"control", "sim"},
    "ros": {"control", "sim"},
    "bench": {"control", "sim", "ros"},
    "cli": {"control", "sim", "experiments", "ros", "bench"},
}
ROS_MODULES = ("rclpy", "rcl_interfaces", "std_msgs", "sensor_msgs", "std_srvs", "diagnostic_msgs",
               "builtin_interfaces", "lifecycle_msgs")
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 60


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


def imports_of(name: str, path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}  # 'from . import x' may name a module
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    g = {}
    for name, path in mods.items():
        deps = set()
        for imp in imports_of(name, path):
            while imp and imp not in mods:
                imp = imp.rpartition(".")[0]
            if imp and imp != name:
                deps.add(imp)
        g[name] = deps
    return g


def layer(mod: str) -> str | None:
    parts = mod.split(".")
    return parts[1] if parts[0] == "gimc_ros" and len(parts) > 1 else None


def test_layers_only_point_down():
    bad = []
    for mod, deps in graph().items():
        for d in deps:
            if mod.startswith("gimc_ros") and not d.startswith("gimc_ros"):
                bad.append(f"{mod} -> {d} (the library never imports a node package)")
            lm, ld = layer(mod), layer(d)
            if lm and ld and lm != ld and ld not in ALLOWED[lm]:
                bad.append(f"{mod} -> {d} ({lm} may import {sorted(ALLOWED[lm])})")
    assert not bad, "\n".join(bad)


def test_no_import_cycles():
    g = graph()
    state, cycles = {}, []

    def visit(n, stack):
        state[n] = 1
        for d in sorted(g[n]):
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d, stack + [d])
        state[n] = 2

    for n in sorted(g):
        if n not in state:
            visit(n, [n])
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


def test_ros_only_in_the_ros_layer():
    bad = []
    for name, path in modules().items():
        if layer(name) in ("control", "sim", "experiments"):
            ros = sorted(i for i in imports_of(name, path) if i.split(".")[0] in ROS_MODULES)
            if ros:
                bad.append(f"{name} imports {ros}")
    assert not bad, "\n".join(bad)


def test_generated_files_match_their_source():
    r = subprocess.run([sys.executable, "-m", "gimc_ros.cli", "docs", "--check"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_ruff_clean():
    r = subprocess.run([sys.executable, "-m", "ruff", "check", *PACKAGES, "tests"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]


def _long_ok(lines: list[str], lineno: int) -> bool:
    """A long unit is allowed with a reason on the line above its def: '# long: <why>'."""
    return lineno >= 2 and lines[lineno - 2].strip().startswith("# long:")


@pytest.mark.parametrize("kind", ["module", "function"])
def test_units_a_person_can_read(kind):
    bad = []
    for name, path in modules().items():
        lines = path.read_text().splitlines()
        if kind == "module":
            if len(lines) > MAX_MODULE_LINES and not lines[0].startswith("# long:"):
                bad.append(f"{name}: {len(lines)} lines")
            continue
        for node in ast.walk(ast.parse("\n".join(lines))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                start = node.decorator_list[0].lineno if node.decorator_list else node.lineno
                n = node.end_lineno - start + 1
                if n > MAX_FUNCTION_LINES and not _long_ok(lines, start):
                    bad.append(f"{name}.{node.name}: {n} lines (line {node.lineno})")
    if kind == "module":  # the tests are modules a person reads too (their scenario tests may be long)
        for path in sorted((ROOT / "tests").glob("*.py")):
            n = len(path.read_text().splitlines())
            if n > MAX_MODULE_LINES:
                bad.append(f"tests/{path.name}: {n} lines")
    assert not bad, "\n".join(bad)
