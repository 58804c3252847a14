"""Tier 3: separate hosts on one machine (``--hosts netns``, :mod:`hdforce.netns`).

Every node of a lockstep run (1.5 s) of configuration a runs in a network namespace of its own (veth
pairs to a Linux bridge in the run's switch namespace, SUBNET discovery inside): the run's
figures equal a localhost run's bit for bit, and the namespaces are gone afterwards, also
after Ctrl-C. A cut link (``eth0`` of joint2's namespace set down) is a fault like a dead
module: the bridge brakes joint2 after its command timeout, the run goes on and lists it.
Needs root (``ip netns``); skipped otherwise.
"""

from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import offline_baseline, ros_env

from hdforce.config import Config, load_config, parse_config

DURATION = 1.5
WINDOW = (0.5, DURATION)

pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="ip netns needs root")


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from hdforce.controller_gains import gains_for
    from hdforce.gains import save_gains

    tmp = tmp_path_factory.mktemp("netns")
    old = os.environ.get("HDFORCE_CACHE_DIR")
    os.environ["HDFORCE_CACHE_DIR"] = str(tmp / "cache")
    try:
        cfg = load_config("config/config_a.yaml").with_overrides(
            {"task": {"smooth_start": 0.5}, "simulation": {"command_timeout": 2.0}})
        cfg = cfg.save(tmp / "config_a.yaml")
        gains = tmp / "gains.yaml"
        save_gains(gains_for(cfg), gains)
        baseline = offline_baseline(cfg, DURATION, gains)
    finally:
        if old is None:
            os.environ.pop("HDFORCE_CACHE_DIR", None)
        else:
            os.environ["HDFORCE_CACHE_DIR"] = old
    return {"cfg": cfg, "gains": gains, "baseline": baseline, "tmp": tmp}


def run(cfg: Config, gains: Path, baseline: Path, out: Path, netns: bool,
        **extra: Any) -> tuple[dict[str, Any], Any, str]:
    from hdforce import netns as hosts
    from hdforce.evaluation import compute_metrics
    from hdforce.nodes.graph import RunOptions, run_graph

    opts = RunOptions(config=cfg, duration=DURATION, gains_file=gains, baseline_file=baseline,
                      progress=False, log_dir=out / "logs", **extra)
    prefix = ""
    if netns:
        import dataclasses

        with hosts.namespaces([*cfg.joint_names, "sim_bridge", "recorder"]) as plan:
            prefix = plan.prefix
            assert set(plan.all_namespaces) <= set(hosts.list_namespaces())
            result = run_graph(dataclasses.replace(opts, netns=plan))
    else:
        result = run_graph(opts)
    m = compute_metrics(cfg, result.record, WINDOW, result.loop, result.faults)
    return m, result, prefix


def leftovers(prefix: str) -> list[str]:
    from hdforce.netns import list_namespaces

    return [n for n in list_namespaces() if n.startswith(prefix)]


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_netns_run_equals_localhost_run_and_leaves_nothing(setup: dict[str, Any]) -> None:
    cfg, gains, baseline, tmp = setup["cfg"], setup["gains"], setup["baseline"], setup["tmp"]
    local, _, _ = run(cfg, gains, baseline, tmp / "local", netns=False)
    m, result, prefix = run(cfg, gains, baseline, tmp / "netns", netns=True)
    print(f"localhost: force error {local['force_error_n']}, position error "
          f"{local['position_error_rad']}\nnetns: force error {m['force_error_n']}, "
          f"position error {m['position_error_rad']}, real-time factor "
          f"{m['loop']['real_time_factor']:.3g}")
    assert result.status["safe_state"] == ""
    assert m["loop"]["cycles"] == local["loop"]["cycles"] == round(DURATION * 1000) + 1
    # bit for bit: lockstep is deterministic, the network in between changes nothing
    assert m["force_error_n"] == local["force_error_n"]
    assert m["position_error_rad"] == local["position_error_rad"]
    assert m["torque_estimate_error_nm"] == local["torque_estimate_error_nm"]
    assert prefix and leftovers(prefix) == []


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_a_cut_link_is_a_fault_and_the_run_goes_on(setup: dict[str, Any]) -> None:
    cfg, gains, baseline, tmp = setup["cfg"], setup["gains"], setup["baseline"], setup["tmp"]
    m, result, prefix = run(cfg, gains, baseline, tmp / "cut", netns=True,
                            cut_link_at={"joint2": 1.0})
    print(f"cut link of joint2 at 1.0 s: faults {m['faults']}")
    assert result.record.time[-1] == pytest.approx(DURATION, abs=1e-9)
    assert result.status["safe_state"] == "joint2", result.status
    [fault] = m["faults"]
    assert fault["node"] == "joint2" and "link cut" in fault["what"]
    assert 1.0 <= fault["t"] < 1.1
    assert "brake engaged by the bridge" in fault["response"]
    after = result.record.time > 1.2
    assert (result.record.motor_torque[after, 1] == 0.0).all()
    assert leftovers(prefix) == []


@pytest.mark.e2e
@pytest.mark.timeout(600)
def test_ctrl_c_removes_the_namespaces(setup: dict[str, Any]) -> None:
    # Free space (no baseline to compute first) and 60 simulated seconds: however loaded the
    # machine, the run is still going when Ctrl-C comes. With the 1.5 s of the other tests a
    # run on a loaded CI machine once ended before it, and exited 0. Without the surface,
    # joint2 holds its initial angle: its on_constraint reference made every joint module
    # exit while starting, which the Ctrl-C usually beat (and on a loaded machine did not).
    raw = copy.deepcopy(setup["cfg"].raw)
    raw["constraint"] = {"type": "none"}
    raw["task"]["references"]["joint2"] = {"type": "constant",
                                           "value": raw["initial_state"]["q"]["joint2"]}
    free = parse_config(raw, setup["cfg"].path).save(setup["tmp"] / "config_a_free.yaml")
    env = {**ros_env(), "HDFORCE_CACHE_DIR": str(setup["tmp"] / "cache")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "hdforce.cli", "run", "--config", str(free.path),
         "--duration", "60", "--out", str(setup["tmp"] / "sigint"), "--hosts", "netns",
         "--quiet", "--no-bag"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True)
    prefix = ""
    assert proc.stdout is not None
    try:
        for line in proc.stdout:
            if line.startswith("hosts:"):
                prefix = line.split(", ")[1].split("*")[0]
                break
        assert prefix.startswith("hdf"), prefix
        # The run prints this line once its namespaces exist.
        assert leftovers(prefix), f"no {prefix}* namespace after the run printed them"
        time.sleep(3.0)                   # the nodes are starting or running
        if proc.poll() is not None:       # say why, with the run's own output
            pytest.fail(f"the run ended before Ctrl-C (exit {proc.returncode}):\n"
                        f"{proc.stdout.read()}{_run_logs(setup['tmp'] / 'sigint')}")
        proc.send_signal(signal.SIGINT)
        rest = proc.communicate(timeout=120)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # It stopped on the Ctrl-C, not on an error of its own.
    assert proc.returncode != 0 and rest.strip().endswith("interrupted"), (
        f"exit {proc.returncode}:\n{rest}{_run_logs(setup['tmp'] / 'sigint')}")
    assert leftovers(prefix) == [], rest


def _run_logs(out: Path) -> str:
    """The last lines of each node's log of a run in ``out`` (for a failure message)."""
    parts = []
    for log in sorted((out / "logs").glob("*.log")):
        tail = log.read_text(errors="replace").splitlines()[-8:]
        parts.append(f"\n--- {log.name}:\n" + "\n".join(tail))
    return "".join(parts)


def test_netns_commands_and_the_not_permitted_message(monkeypatch: pytest.MonkeyPatch) -> None:
    from hdforce import netns

    plan = netns.make_plan(["joint1", "sim_bridge"], tag="abc123", octet=7)
    cmds = netns.setup_commands(plan)
    added = [c[3] for c in cmds if c[:3] == ["ip", "netns", "add"]]
    assert added == ["hdfabc123-switch", "hdfabc123-joint1", "hdfabc123-sim_bridge"]
    # nothing is created outside the run's namespaces: every link command has -n
    assert all(c[1] == "-n" and c[2].startswith("hdfabc123-") for c in cmds if c[1] != "netns")
    assert ["ip", "-n", "hdfabc123-joint1", "addr", "add", "10.213.7.1/24", "dev",
            "eth0"] in cmds
    assert netns.teardown_commands(plan)[-1] == ["ip", "netns", "delete", "hdfabc123-switch"]
    assert netns.exec_prefix(plan, "sim_bridge") == ["ip", "netns", "exec",
                                                     "hdfabc123-sim_bridge"]

    def denied(cmd: list[str], **kw: Any) -> subprocess.CompletedProcess[str]:
        return subprocess.CompletedProcess(cmd, 1, "", "mount --make-shared /run/netns "
                                                       "failed: Operation not permitted")

    monkeypatch.setattr(netns.subprocess, "run", denied)
    with pytest.raises(netns.NetnsError, match=r"not permitted.*root"):
        with netns.namespaces(["joint1"]):
            pass
