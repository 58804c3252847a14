"""Tier 3: the ROS 2 workspace package ``ros_ws/src/hdforce_ros`` built with colcon.

``colcon build`` (colcon-core + colcon-ros from PyPI, no ROS install) builds the ament_python
package into a temporary build/install/log base, so the source tree stays clean. Then the
install space is checked the way ``ros2 run`` uses it (ament resource index, ``lib/hdforce_ros/
<executable>``, ``share/hdforce_ros``), and the joint module executable is started from it as a
subprocess, with the environment the install's setup scripts would give (``PYTHONPATH``,
``AMENT_PREFIX_PATH``), this test run's ``ROS_DOMAIN_ID`` and
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``. Every process started here is stopped by its PID.
"""

from __future__ import annotations

import ast
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import make_executor, ros_env, spin_until

REPO = Path(__file__).resolve().parents[1]
WS_SRC = REPO / "ros_ws" / "src"
PKG = "hdforce_ros"
EXECUTABLES = ("joint_module", "sim_bridge", "hdforce")
#: exec_depend that package.xml must have (the ROS packages the nodes use at run time).
REQUIRED_EXEC_DEPENDS = {"rclpy", "sensor_msgs", "rosgraph_msgs", "geometry_msgs",
                         "diagnostic_msgs", "lifecycle_msgs", "ament_index_python"}
#: Where the project's node code lives (what the executables import).
PROJECT_CODE = (REPO / "src" / "hdforce", REPO / "sim_bridge" / "hdforce_sim")


def _ros_imports() -> set[str]:
    """ROS packages imported anywhere in the project's code (``*_msgs``, ``*_interfaces``, ...)."""
    names: set[str] = set()
    for root in PROJECT_CODE:
        for path in root.rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Import):
                    names.update(a.name.split(".")[0] for a in node.names)
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    names.add(node.module.split(".")[0])
    return {n for n in names if n.endswith(("_msgs", "_interfaces", "_srvs"))
            or n in ("rclpy", "ament_index_python")}


def _colcon() -> str:
    """The ``colcon`` of this Python's environment (pinned in the test extra)."""
    exe = Path(sys.executable).parent / "colcon"
    if exe.exists():
        return str(exe)
    found = shutil.which("colcon")
    if found is None:
        pytest.fail("colcon is not installed: pip install colcon-core==0.21.3 colcon-ros==0.5.0 "
                    "(pinned in pyproject.toml's test extra)")
    return found


@pytest.fixture(scope="module")
def install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``colcon build --merge-install`` of ros_ws/src in a temporary directory: the install."""
    base = tmp_path_factory.mktemp("colcon")
    before = sorted(p.relative_to(WS_SRC) for p in WS_SRC.rglob("*"))
    cmd = [_colcon(), "--log-base", str(base / "log"), "build",
           "--base-paths", str(WS_SRC), "--build-base", str(base / "build"),
           "--install-base", str(base / "install"), "--merge-install"]
    env = ros_env()
    env["COLCON_HOME"] = str(base / "colcon_home")  # no user defaults.yaml / mixins
    proc = subprocess.run(cmd, cwd=base, env=env, capture_output=True, text=True,
                          timeout=180, check=False)
    assert proc.returncode == 0, f"colcon build failed:\n{proc.stdout}\n{proc.stderr}"
    assert f"Finished <<< {PKG}" in proc.stdout, proc.stdout + proc.stderr
    after = sorted(p.relative_to(WS_SRC) for p in WS_SRC.rglob("*"))
    assert after == before, f"colcon wrote into the source tree: {set(after) - set(before)}"
    return base / "install"


def _install_env(install: Path) -> dict[str, str]:
    """Environment of a shell that sourced ``install/setup.sh``, as far as this package needs."""
    env = ros_env()
    site = install / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / \
        "site-packages"
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(site), env.get("PYTHONPATH", "")) if p)
    env["AMENT_PREFIX_PATH"] = os.pathsep.join(
        p for p in (str(install), env.get("AMENT_PREFIX_PATH", "")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert env["ROS_DOMAIN_ID"] == os.environ["ROS_DOMAIN_ID"]
    return env


def test_emulated_environment_matches_setup_sh(install: Path) -> None:
    """``_install_env`` puts the same prefixes first as sourcing ``install/setup.sh`` does."""
    env = {k: v for k, v in ros_env().items()
           if k not in ("PYTHONPATH", "AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH")}
    proc = subprocess.run(
        ["sh", "-c", '. "$1/setup.sh" && printf "%s\\n%s\\n" "$PYTHONPATH" "$AMENT_PREFIX_PATH"',
         "sh", str(install)], env=env, capture_output=True, text=True, timeout=30, check=False)
    assert proc.returncode == 0, proc.stderr
    sourced = proc.stdout.splitlines()
    assert len(sourced) == 2, proc.stdout
    ours = _install_env(install)
    for var, value in zip(("PYTHONPATH", "AMENT_PREFIX_PATH"), sourced, strict=True):
        assert value, f"setup.sh set no {var}"
        assert ours[var].split(os.pathsep)[: len(value.split(os.pathsep))] == \
            value.split(os.pathsep), (var, value, ours[var])


def _stop(proc: subprocess.Popen[str], timeout: float = 10.0) -> None:
    """Stop ``proc`` by its PID: SIGTERM, then SIGKILL when it does not exit in ``timeout``."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.communicate(timeout=timeout)  # drains the pipes while it exits
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=timeout)


@pytest.fixture
def processes() -> Iterator[list[subprocess.Popen[str]]]:
    """Processes a test starts; each is stopped by PID afterwards, whatever the test did."""
    started: list[subprocess.Popen[str]] = []
    yield started
    for proc in started:
        _stop(proc)


def test_install_space_is_what_ros2_run_uses(install: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """Ament index marker, package.xml, configs and the three executables are installed."""
    from ament_index_python.packages import (
        get_package_prefix,
        get_package_share_directory,
        get_packages_with_prefixes,
    )
    from catkin_pkg.package import parse_package

    monkeypatch.setenv("AMENT_PREFIX_PATH", str(install))
    # ros2 run resolves <prefix>/lib/<package>/<executable> through the ament resource index.
    assert get_packages_with_prefixes() == {PKG: str(install)}
    prefix = Path(get_package_prefix(PKG))
    for name in EXECUTABLES:
        exe = prefix / "lib" / PKG / name
        assert exe.is_file() and os.access(exe, os.X_OK), exe
    share = Path(get_package_share_directory(PKG))
    for cfg in sorted((REPO / "config").glob("*.yaml")):
        installed = share / "config" / cfg.name
        assert installed.read_bytes() == cfg.read_bytes(), installed
    assert {p.name for p in (share / "config").iterdir()} == \
        {p.name for p in (REPO / "config").glob("*.yaml")}
    pkg = parse_package(str(share / "package.xml"))
    assert pkg.name == PKG
    assert pkg.package_format == 3
    exec_depends = {d.name for d in pkg.exec_depends}
    assert exec_depends >= REQUIRED_EXEC_DEPENDS, REQUIRED_EXEC_DEPENDS - exec_depends
    imported = _ros_imports()
    assert "rclpy" in imported and "sensor_msgs" in imported, imported  # the scan sees imports
    assert imported <= exec_depends, f"imported but not exec_depend: {imported - exec_depends}"
    assert [e.content for e in pkg.exports if e.tagname == "build_type"] == ["ament_python"]
    # The package is a thin wrapper: no copy of the project's node code.
    modules = {p.name for p in (install / "lib").glob("python*/site-packages/hdforce_ros/*.py")}
    assert modules == {"__init__.py", "joint_module.py", "sim_bridge.py", "cli.py"}


def test_config_dir_resolves_through_the_index(install: Path) -> None:
    """``hdforce_ros.config_dir()``, run from the install space, is share/hdforce_ros/config."""
    proc = subprocess.run(
        [sys.executable, "-c", "import hdforce_ros; print(hdforce_ros.__file__); "
         "print(hdforce_ros.config_dir())"],
        env=_install_env(install), capture_output=True, text=True, timeout=30, check=False)
    assert proc.returncode == 0, proc.stderr
    module_file, cfg_dir = proc.stdout.split()
    assert Path(module_file).is_relative_to(install), module_file
    assert Path(cfg_dir) == install / "share" / PKG / "config"


def test_joint_module_runs_from_install_space(install: Path, ros_context: Any,
                                              processes: list[subprocess.Popen[str]]) -> None:
    """``joint_module --no-autostart`` comes up as a lifecycle node, stays up, exits 0 on SIGTERM.

    ``--ros-args -r __node:=<unique>`` goes through the ament entry point to rclpy; the node is
    found on the graph under that name and its lifecycle ``get_state`` service answers
    ``unconfigured``.
    """
    from lifecycle_msgs.msg import State
    from lifecycle_msgs.srv import GetState
    from rclpy.node import Node

    name = f"hdforce_ros_test_{uuid.uuid4().hex[:8]}"
    cfg = install / "share" / PKG / "config" / "config_a.yaml"
    cmd = [str(install / "lib" / PKG / "joint_module"), "--config", str(cfg), "--joint",
           "joint1", "--no-autostart", "--ros-args", "-r", f"__node:={name}"]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, env=_install_env(install), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    processes.append(proc)

    probe = Node("hdforce_ros_probe", context=ros_context)
    ex: Any = None
    try:
        client = probe.create_client(GetState, f"/{name}/get_state")
        ex = make_executor(ros_context, [probe])

        def up() -> bool:
            return client.service_is_ready() and name in probe.get_node_names()

        assert spin_until(ex, lambda: up() or proc.poll() is not None, timeout=30.0), \
            f"node {name} / its get_state service never appeared"
        assert proc.poll() is None, proc.communicate()
        future = client.call_async(GetState.Request())
        assert spin_until(ex, future.done, timeout=10.0), "get_state did not answer"
        state = future.result().current_state  # type: ignore[no-untyped-call]
        assert state.id == State.PRIMARY_STATE_UNCONFIGURED, state.label
    finally:
        if ex is not None:
            ex.shutdown()
        probe.destroy_node()  # type: ignore[no-untyped-call]

    time.sleep(max(0.0, 2.0 - (time.monotonic() - t0)))
    assert proc.poll() is None, f"joint_module died: {proc.communicate()}"
    os.kill(proc.pid, signal.SIGTERM)
    out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, (out, err)
    assert "Traceback" not in err, err


def test_joint_module_bad_joint_exits_2_with_one_line(install: Path) -> None:
    """An unknown ``--joint`` fails configure: exit 2, one ``hdforce-joint-module:`` line."""
    cfg = install / "share" / PKG / "config" / "config_a.yaml"
    proc = subprocess.run(
        [str(install / "lib" / PKG / "joint_module"), "--config", str(cfg), "--joint", "nosuch"],
        env=_install_env(install), capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("hdforce-joint-module:")]
    assert len(lines) == 1, proc.stderr
    assert "nosuch" in lines[0] and str(cfg) in lines[0], lines[0]


def test_sim_bridge_bad_config_exits_2_with_one_line(install: Path, tmp_path: Path) -> None:
    """``sim_bridge`` from the install space reaches hdforce_sim: a missing config is one line."""
    missing = tmp_path / "missing.yaml"
    proc = subprocess.run(
        [str(install / "lib" / PKG / "sim_bridge"), "--config", str(missing)],
        env=_install_env(install), capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hdforce-sim-bridge:"), proc.stderr
    assert str(missing) in lines[0], lines[0]


def test_hdforce_command_from_install_space(install: Path) -> None:
    """The ``hdforce`` executable runs :func:`hdforce.cli.main`: same help as the project's."""
    env = _install_env(install)
    env["COLUMNS"] = "100"
    proc = subprocess.run(
        [str(install / "lib" / PKG / "hdforce"), "--help"],
        env=env, capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: hdforce "), proc.stdout
    ref = subprocess.run(
        [sys.executable, "-c", "import sys; from hdforce.cli import main; sys.exit(main())",
         "--help"], env=env, capture_output=True, text=True, timeout=60, check=False)
    assert ref.returncode == 0, ref.stderr
    assert proc.stdout == ref.stdout


def test_missing_hdforce_is_one_line(monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    """When the hdforce project cannot be imported, the entry point exits 2 with one line."""
    monkeypatch.syspath_prepend(str(WS_SRC / PKG))
    import hdforce_ros

    try:
        with pytest.raises(SystemExit) as exc:
            hdforce_ros.load_main("hdforce.no_such_module", "joint_module")
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("joint_module: cannot import"), err
        # A missing module of anything else is not hidden behind that message.
        with pytest.raises(ModuleNotFoundError):
            hdforce_ros.load_main("no_such_top_level_package", "joint_module")
    finally:
        sys.modules.pop("hdforce_ros", None)
