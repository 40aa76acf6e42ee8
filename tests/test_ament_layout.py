"""The package installs as a ROS 2 ament_python package (what `ros2 run gimc_ros <node>` needs)
and still as a plain pip package.

The ament install is done the way colcon's ament_python build does it (colcon-core 0.21
``PythonBuildTask``): ``setup.py egg_info build install --record ... --install-scripts <from
setup.cfg> --single-version-externally-managed install_data`` into a fresh prefix, with the
interpreter under test. colcon first identifies the package by evaluating the configured
distribution with ``ast.literal_eval`` (colcon-python-setup-py): that step is reproduced too.
(Verified by hand with colcon-core 0.21.3 + colcon-ros 0.5.0 from a scratch venv: same layout.)
Every subprocess is bounded by a timeout.
"""
from __future__ import annotations

import ast
import configparser
import os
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


@pytest.fixture(scope="module")
def ament_prefix(tmp_path_factory):
    ws = tmp_path_factory.mktemp("ws")
    src = _copy_source(ws)
    prefix = ws / "install" / PKG
    build = ws / "build" / PKG
    build.mkdir(parents=True)
    # what colcon passes on the command line (it reads setup.cfg itself: setuptools ignores
    # install_scripts from config files inside a virtual environment)
    cfg = configparser.ConfigParser()
    cfg.read(src / "setup.cfg")
    install_scripts = cfg.get("install", "install_scripts", fallback=None) or cfg.get(
        "install", "install-scripts", fallback=None)
    assert install_scripts == f"$base/lib/{PKG}"
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    env.pop("PYTHONPATH", None)
    site = prefix / "lib" / PY / "site-packages"
    site.mkdir(parents=True)
    env["PYTHONPATH"] = str(site)
    _run([sys.executable, "setup.py", "egg_info", "--egg-base", os.path.relpath(build, src),
          "build", "--build-base", str(build / "build"), "install", "--prefix", str(prefix),
          "--record", str(build / "install.log"), "--install-scripts", install_scripts,
          "--single-version-externally-managed", "install_data"], cwd=src, env=env)
    return src, prefix


def test_colcon_can_identify_the_package(ament_prefix):
    """colcon-python-setup-py's introspection: repr of the configured distribution must be a
    Python literal (fails with setuptools' SpecifierSet for requires-python unless setup.py
    converts it)."""
    src, _ = ament_prefix
    code = (
        "import sys; from distutils.core import run_setup;"
        "dist = run_setup('setup.py', script_args=('--dry-run',), stop_after='config');"
        "skip = ('cmdclass', 'distclass', 'ext_modules', 'metadata');"
        "data = {k: v for k, v in dist.__dict__.items() if not k.startswith('_') and not callable(v)"
        " and k not in skip and k not in dist.display_option_names};"
        "data['metadata'] = {k: v for k, v in dist.metadata.__dict__.items()"
        " if k not in ('license_files', 'provides_extras')};"
        "sys.stdout.write(repr(data))")
    r = _run([sys.executable, "-c", code], cwd=src, timeout=120)
    data = ast.literal_eval(r.stdout)
    assert data["metadata"]["name"] == PKG
    assert ("share/ament_index/resource_index/packages", [f"resource/{PKG}"]) in [
        (d, list(f)) for d, f in data["data_files"]]
    scripts = data["entry_points"]["console_scripts"]
    for n in NODES:
        assert any(s.startswith(f"{n} = ") for s in scripts), scripts


def test_ament_layout_in_a_fresh_prefix(ament_prefix):
    _, prefix = ament_prefix
    marker = prefix / "share/ament_index/resource_index/packages" / PKG
    assert marker.is_file()
    px = prefix / "share" / PKG / "package.xml"
    root = ET.parse(px).getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == PKG
    assert root.find("export").findtext("build_type") == "ament_python"
    deps = {e.text for e in root.findall("exec_depend")}
    assert {"rclpy", "std_msgs", "sensor_msgs", "std_srvs", "diagnostic_msgs", "rcl_interfaces"} <= deps
    for y in ("plant_sim.yaml", "controller.yaml"):
        assert (prefix / "share" / PKG / "params" / y).is_file()
    site = prefix / "lib" / PY / "site-packages"
    assert (site / "plant_sim_node" / "node.py").is_file()
    assert (site / PKG / "control" / "data" / "controllers.npz").is_file()
    for n in NODES:
        exe = prefix / "lib" / PKG / n
        assert exe.is_file() and os.access(exe, os.X_OK), exe
        first = exe.read_text().splitlines()[0]
        assert first == f"#!{sys.executable}", f"{exe}: shebang {first!r}, interpreter {sys.executable}"
        assert not (prefix / "bin" / n).exists()  # ament layout: lib/<pkg>/, not bin/


def test_ros2_run_resolution_and_the_installed_executables_start(ament_prefix, tmp_path):
    """What `ros2 run gimc_ros controller_node` does: find the package prefix through the ament
    index on AMENT_PREFIX_PATH, then run <prefix>/lib/gimc_ros/<exe>."""
    _, prefix = ament_prefix
    site = prefix / "lib" / PY / "site-packages"
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(site),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID="229")
    code = ("from ament_index_python.packages import get_package_prefix, get_package_share_directory;"
            f"print(get_package_prefix('{PKG}')); print(get_package_share_directory('{PKG}'));"
            "import gimc_ros; print(gimc_ros.__file__)")
    r = _run([sys.executable, "-c", code], cwd=tmp_path, env=env, timeout=60)
    pfx, share, mod = r.stdout.split()
    assert Path(pfx) == prefix and Path(share) == prefix / "share" / PKG
    assert Path(mod).is_relative_to(site), f"gimc_ros imported from {mod}, not the prefix"
    for n in NODES:
        r = _run([str(prefix / "lib" / PKG / n), "--help"], cwd=tmp_path, env=env, timeout=60)
        assert "--executor" in r.stdout


def test_pip_install_still_gives_console_scripts(tmp_path):
    """`pip install .` into a scratch venv of its own (never the running environment: pip
    would uninstall the project from it before installing elsewhere with --prefix)."""
    src = _copy_source(tmp_path)
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], cwd=tmp_path, timeout=120)
    # the ordinary pip path (PEP 517 build in isolation: setuptools>=68 and wheel as
    # pyproject's build-system asks); --no-deps: only the package itself is under test
    env = dict(os.environ, PIP_DISABLE_PIP_VERSION_CHECK="1")
    env.pop("PYTHONPATH", None)
    _run([str(venv / "bin" / "python"), "-m", "pip", "install", "--no-deps", str(src)],
         cwd=tmp_path, env=env, timeout=300)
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
    site = venv / "lib" / PY / "site-packages"
    assert (site / "controller_node" / "node.py").is_file()
    assert (site / PKG / "control" / "data" / "controllers.npz").is_file()
    assert (venv / "share/ament_index/resource_index/packages" / PKG).is_file()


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
