"""The package installs as a ROS 2 ament_python package (what `ros2 run gimc_ros <node>` needs)
and still as a plain pip package.

The ament installs are the real thing: ``colcon build`` and ``colcon build --symlink-install``
(colcon-core + colcon-ros from the ``test`` extra, whose ament_python build task needs only
Python: no ROS distro, no ament_cmake) in fresh workspaces whose src/ holds a copy of the
package, with the interpreter under test. Neither may print a warning. Every subprocess is
bounded by a timeout; no DDS traffic is needed (the executables are asked for --help).
"""
from __future__ import annotations

import ast
import importlib.util
import os
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = "gimc_ros"
NODES = ("plant_sim_node", "controller_node", "recorder_node")
PY = f"python{sys.version_info.major}.{sys.version_info.minor}"
COLCON = ("import sys; from colcon_core.command import main; sys.exit(main())",)


def _copy_source(dst: Path) -> Path:
    src = dst / "src" / PKG
    src.mkdir(parents=True)
    ign = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for name in ("gimc_ros", "plant_sim_node", "controller_node", "params", "resource", "launch"):
        shutil.copytree(ROOT / name, src / name, ignore=ign)
    for name in ("pyproject.toml", "setup.py", "setup.cfg", "package.xml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    return src


def _run(cmd, cwd, env=None, timeout=240):
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{cmd} failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r


def _clean_env(ws: Path) -> dict:
    """The caller's environment without anything that would put another prefix or the repo on
    the paths. PYTHONDONTWRITEBYTECODE (set on this project's machines) goes too: with it
    setuptools prints "warning: byte-compiling is disabled", which is about the shell, not the
    package. COLCON_HOME in the workspace: no user defaults or mixins."""
    env = dict(os.environ, COLCON_HOME=str(ws / ".colcon"),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID="181")
    for k in ("PYTHONPATH", "PYTHONDONTWRITEBYTECODE", "AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH",
              "CMAKE_PREFIX_PATH", "COLCON_DEFAULTS_FILE"):
        env.pop(k, None)
    return env


def _colcon_build(ws: Path, *args: str):
    """`colcon build ARGS` run by the interpreter under test; must succeed without a warning."""
    if importlib.util.find_spec("colcon_ros") is None:
        pytest.fail(f"colcon-ros is not installed for {sys.executable}: it is in the test extra (./run test installs it)")
    r = _run([sys.executable, "-c", *COLCON, "build", *args], cwd=ws, env=_clean_env(ws), timeout=180)
    out = f"stdout:\n{r.stdout[-4000:]}\nstderr:\n{r.stderr[-4000:]}"
    assert f"Finished <<< {PKG}" in r.stdout, out
    # stderr: nothing like a warning at all; stdout (which lists every file): no "warning:" line
    assert not re.search("warn", r.stderr, re.I) and not re.search("warning:", r.stdout, re.I), out
    return r


def _sourced(ws: Path, cwd: Path, *cmd: str, timeout=60):
    """Run CMD in the environment of `. install/setup.sh` (what a user's shell has)."""
    return _run(["sh", "-c", '. "$0/install/setup.sh" && exec "$@"', str(ws), *cmd],
                cwd=cwd, env=_clean_env(ws), timeout=timeout)


def _check_ament_layout(prefix: Path, src: Path, symlinks: bool):
    """The ament layout in an install prefix: data files copied (a plain install) or linked,
    through colcon's build directory, to the source (--symlink-install)."""
    data = {f"share/ament_index/resource_index/packages/{PKG}": f"resource/{PKG}",
            f"share/{PKG}/package.xml": "package.xml",
            f"share/{PKG}/params/plant_sim.yaml": "params/plant_sim.yaml",
            f"share/{PKG}/params/controller.yaml": "params/controller.yaml",
            f"share/{PKG}/launch/gimc.launch.py": "launch/gimc.launch.py"}
    for installed, source in data.items():
        f = prefix / installed
        assert f.is_file(), f
        assert f.is_symlink() == symlinks, f
        assert (f.resolve() == (src / source).resolve()) == symlinks, f"{f} -> {f.resolve()}"
        assert f.read_bytes() == (src / source).read_bytes() and (source == f"resource/{PKG}" or f.stat().st_size), f
    px = prefix / "share" / PKG / "package.xml"
    root = ET.parse(px).getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == PKG
    assert root.find("export").findtext("build_type") == "ament_python"
    deps = {e.text for e in root.findall("exec_depend")}
    assert {"rclpy", "std_msgs", "sensor_msgs", "std_srvs", "diagnostic_msgs", "rcl_interfaces"} <= deps
    for n in NODES:
        exe = prefix / "lib" / PKG / n
        assert exe.is_file() and os.access(exe, os.X_OK), exe
        first = exe.read_text().splitlines()[0]
        assert first == f"#!{sys.executable}", f"{exe}: shebang {first!r}, interpreter {sys.executable}"
        assert not (prefix / "bin" / n).exists()  # ament layout: lib/<pkg>/, not bin/


def _check_ros2_run_resolution(ws: Path, tmp_path: Path) -> Path:
    """What `ros2 run gimc_ros <exe>` does: find the package prefix through the ament index on
    AMENT_PREFIX_PATH (set by install/setup.sh), then run <prefix>/lib/gimc_ros/<exe>. Returns
    the file `import gimc_ros` loads in that environment."""
    prefix = ws / "install" / PKG
    code = ("from ament_index_python.packages import get_package_prefix, get_package_share_directory;"
            f"print(get_package_prefix('{PKG}')); print(get_package_share_directory('{PKG}'));"
            "import gimc_ros; print(gimc_ros.__file__)")
    pfx, share, mod = _sourced(ws, tmp_path, sys.executable, "-c", code).stdout.split()
    assert Path(pfx) == prefix and Path(share) == prefix / "share" / PKG
    for n in NODES:
        r = _sourced(ws, tmp_path, str(prefix / "lib" / PKG / n), "--help")
        assert "--executor" in r.stdout, (n, r.stdout[-2000:])
    return Path(mod)


@pytest.fixture(scope="module")
def colcon_ws(tmp_path_factory):
    ws = tmp_path_factory.mktemp("colcon_ws")
    _copy_source(ws)
    _colcon_build(ws)
    return ws


@pytest.fixture(scope="module")
def colcon_symlink_ws(tmp_path_factory):
    ws = tmp_path_factory.mktemp("colcon_symlink_ws")
    _copy_source(ws)
    _colcon_build(ws, "--symlink-install")
    return ws


def test_colcon_build_gives_the_ament_layout(colcon_ws, tmp_path):
    """`colcon build` (no warning: checked by _colcon_build): the ament index marker, package.xml,
    params and launch files copied into the prefix, the nodes in lib/gimc_ros/, and
    `ros2 run`'s resolution finds them and they start."""
    prefix, src = colcon_ws / "install" / PKG, colcon_ws / "src" / PKG
    _check_ament_layout(prefix, src, symlinks=False)
    site = prefix / "lib" / PY / "site-packages"
    assert (site / "plant_sim_node" / "node.py").is_file()
    assert (site / PKG / "control" / "data" / "controllers.npz").is_file()
    mod = _check_ros2_run_resolution(colcon_ws, tmp_path)
    assert mod.is_relative_to(site) and not mod.is_symlink(), f"gimc_ros imported from {mod}, not the prefix"


def test_colcon_symlink_install_uses_the_source_in_place(colcon_symlink_ws, tmp_path):
    """`colcon build --symlink-install` (no warning): the same layout with the data files linked
    to the source, the modules imported from the source, and an edit of a source .py file
    visible without rebuilding. Then a plain `colcon build` in the same workspace (colcon first
    undoes the develop install) gives real copies again, still without a warning."""
    ws = colcon_symlink_ws
    prefix, src = ws / "install" / PKG, ws / "src" / PKG
    _check_ament_layout(prefix, src, symlinks=True)
    site = prefix / "lib" / PY / "site-packages"
    assert not (site / PKG).exists()  # develop: no copy of the package in the prefix
    mod = _check_ros2_run_resolution(ws, tmp_path)
    assert mod.resolve() == (src / PKG / "__init__.py").resolve(), f"gimc_ros imported from {mod}, not the source"
    with open(src / "plant_sim_node" / "__init__.py", "a") as f:
        f.write("\nSYMLINK_INSTALL_PROBE = 'edited after the build'\n")
    code = "import plant_sim_node; print(plant_sim_node.SYMLINK_INSTALL_PROBE)"
    assert _sourced(ws, tmp_path, sys.executable, "-c", code).stdout.strip() == "edited after the build"

    _colcon_build(ws)
    _check_ament_layout(prefix, src, symlinks=False)
    assert (site / PKG / "__init__.py").is_file() and not (site / PKG / "__init__.py").is_symlink()
    code = "import gimc_ros, plant_sim_node; print(gimc_ros.__file__, plant_sim_node.SYMLINK_INSTALL_PROBE)"
    mod, _ = _sourced(ws, tmp_path, sys.executable, "-c", code).stdout.split(maxsplit=1)
    assert Path(mod).is_relative_to(site)


def _check_pip_prefix(venv: Path, tmp_path: Path):
    for n in NODES + ("gimc",):
        exe = venv / "bin" / n
        assert exe.is_file() and os.access(exe, os.X_OK), f"pip did not install {exe}"
        assert exe.read_text().splitlines()[0].startswith(f"#!{venv}")
    # `ros2 run gimc_ros <exe>` resolves <prefix>/lib/gimc_ros/<exe>: a launcher that execs bin/<exe>
    for n in NODES + ("gimc",):
        exe = venv / "lib" / PKG / n
        assert exe.is_file() and os.access(exe, os.X_OK), f"pip did not install the launcher {exe}"
        target = exe.parent / ".." / ".." / "bin" / n
        assert f'/../../bin/{n}"' in exe.read_text() and target.resolve() == (venv / "bin" / n).resolve()
        _run(["sh", "-n", str(exe)], cwd=tmp_path)
    assert (venv / "share" / PKG / "launch" / "gimc.launch.py").is_file()
    assert (venv / "share" / PKG / "package.xml").is_file()
    assert (venv / "share/ament_index/resource_index/packages" / PKG).is_file()


def test_pip_install_and_pip_install_editable_still_give_console_scripts_and_launchers(tmp_path):
    """`pip install .`, then `pip install -e .` over it, in a scratch venv of its own (never the
    running environment: pip would uninstall the project from it before installing elsewhere
    with --prefix). The editable install has the data files too (setup.py's has_data)."""
    src = _copy_source(tmp_path)
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], cwd=tmp_path, timeout=120)
    # the ordinary pip path (PEP 517 build in isolation: setuptools>=68 and wheel as
    # pyproject's build-system asks); --no-deps: only the package itself is under test
    env = dict(os.environ, PIP_DISABLE_PIP_VERSION_CHECK="1")
    env.pop("PYTHONPATH", None)
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--no-deps"]
    _run([*pip, str(src)], cwd=tmp_path, env=env, timeout=300)
    _check_pip_prefix(venv, tmp_path)
    site = venv / "lib" / PY / "site-packages"
    assert (site / "controller_node" / "node.py").is_file()
    assert (site / PKG / "control" / "data" / "controllers.npz").is_file()

    _run([*pip, "-e", str(src)], cwd=tmp_path, env=env, timeout=300)
    _check_pip_prefix(venv, tmp_path)
    assert not (site / PKG).exists()
    code = "import gimc_ros, controller_node; print(gimc_ros.__file__); print(controller_node.__file__)"
    mods = _run([str(venv / "bin" / "python"), "-c", code], cwd=tmp_path, env=env, timeout=60).stdout.split()
    assert [Path(m) for m in mods] == [src / PKG / "__init__.py", src / "controller_node" / "__init__.py"]


def test_launch_file_names_real_executables_params_and_faults():
    """The launch package is not on PyPI: what can be checked without it is checked here."""
    import tomllib

    from gimc_ros.ros.specs import plant_specs

    path = ROOT / "launch" / "gimc.launch.py"
    tree = ast.parse(path.read_text())
    strings = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)}
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    for exe in ("plant_sim_node", "controller_node"):
        assert exe in strings and exe in scripts
    for y in ("plant_sim.yaml", "controller.yaml"):
        assert y in strings and (ROOT / "params" / y).is_file()
    faults = next(n.value for n in ast.walk(tree) if isinstance(n, ast.Assign)
                  and getattr(n.targets[0], "id", "") == "FAULTS")
    faults = {e.value for e in faults.elts}
    runtime = {s.name for s in plant_specs() if not s.read_only} - {"lockstep_latency_s"}
    assert faults == runtime
    assert "generate_launch_description" in {f.name for f in tree.body if isinstance(f, ast.FunctionDef)}
