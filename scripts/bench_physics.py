"""Benchmark and accuracy figures of the MuJoCo physics (hdforce_sim.physics).

Prints
  * physics steps per second (RK4 steps incl. the passive callback) for 2 and 6 modules, with
    the C callback and with the pure-Python fallback (run in a subprocess, since the callback
    backend is process-wide);
  * the harmonic-drive torque error: a 2 s trajectory of config_a at physics_dt = 0.5 ms against
    a reference run at 0.05 ms with the same commands, and the exact re-evaluation of the
    compliance law on the simulated state;
  * the constraint-force error against the independent Lagrange multiplier of
    tests/test_physics_verification.py (config_a and config_b);
  * the energy drift without friction and input over 10 s (free space and on the wall).

Usage: python scripts/bench_physics.py [--quick]
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from hdforce.config import Config, load_config, parse_config
from hdforce.errors import HdforceError

ROOT = Path(__file__).resolve().parents[1]


def _cfg(name: str) -> Config:
    return load_config(ROOT / "config" / name)


def _chain(n: int) -> Config:
    raw = copy.deepcopy(_cfg("config_a.yaml").raw)
    proto = raw["plant"]["modules"][0]
    mods = []
    for i in range(n):
        m = copy.deepcopy(proto)
        m["name"] = f"j{i}"
        m["link"] = {"length": 0.4, "mass": 1.0, "com": 0.2, "inertia": 0.0134}
        mods.append(m)
    raw["plant"]["modules"] = mods
    raw["task"]["references"] = {f"j{i}": {"type": "constant", "value": 0.3} for i in range(n)}
    raw["initial_state"] = {"q": {f"j{i}": 0.3 for i in range(n)}}
    raw["constraint"] = {"type": "none"}
    return parse_config(raw, f"<chain{n}>")


def speed(seconds: float) -> dict[str, float]:
    """Physics steps/s of this process's backend for config_a (2, on the wall) and 6 modules."""
    from hdforce_sim.physics import Physics
    out: dict[str, float] = {}
    for label, cfg in (("2 modules (config_a, wall)", _cfg("config_a.yaml")),
                       ("6 modules (free)", _chain(6))):
        ph = Physics(cfg)
        hold = ph.ground_truth().joint_torque / 100.0
        ph.set_motor_torques(hold)
        periods = max(1, int(seconds / ph.control_period))
        t0 = time.perf_counter()
        for _ in range(periods):
            ph.step()
        wall = time.perf_counter() - t0
        out[label] = periods * cfg.simulation.substeps / wall
        out["backend"] = 1.0 if ph.passive_backend == "c" else 0.0
        ph.close()
    return out


def _commands(t: float, hold: np.ndarray) -> np.ndarray:
    out: np.ndarray = hold + np.array([0.1 * math.sin(3.0 * t),
                                       -0.06 * math.cos(2.0 * t) + 0.03])
    return out


def torque_accuracy(seconds: float, constrained: bool, friction: bool = True) -> dict[str, float]:
    """Harmonic-drive torque errors (N·m) of config_a at physics_dt = 0.5 ms.

    ``local``: from each sampled state, one control period at 0.5 ms against the same period at
    0.05 ms (the integration error of one period); ``global``: the whole trajectory against a
    whole reference run at 0.05 ms (includes the slow phase drift of the lightly damped
    harmonic-drive modes); ``reeval``: the reported torque against the compliance law
    re-evaluated on the simulated deflection. Both runs use the same equality solref (that of
    0.5 ms), so they simulate the same physical system. The smoothed motor-side Coulomb
    friction (slope ``motor_coulomb / coulomb_velocity_scale`` on the rotor inertia) is the
    stiffest term and dominates the one-period error when friction is on.
    """
    from hdforce_sim.physics import Physics

    from hdforce.harmonic_drive import Compliance
    base = _cfg("config_a.yaml")
    if not friction:
        zero = {"link_viscous": 0.0, "link_coulomb": 0.0, "motor_viscous": 0.0,
                "motor_coulomb": 0.0}
        base = base.with_overrides({"plant": {"modules": [
            dict(m, friction=dict(m["friction"], **zero)) for m in base.raw["plant"]["modules"]]}})
    ph = Physics(base, constrained=constrained)
    ref_cfg = base.with_overrides({"simulation": {"physics_dt": 0.00005}})
    ref = Physics(ref_cfg, constrained=constrained)
    ref_local = Physics(ref_cfg, constrained=constrained)
    ref.model.eq_solref[:] = ph.model.eq_solref
    ref_local.model.eq_solref[:] = ph.model.eq_solref
    comp = [Compliance(m.harmonic_drive, m.gear_ratio) for m in base.plant.modules]
    hold = ph.ground_truth().joint_torque / 100.0
    local = glob = reeval = tmax = 0.0
    for k in range(int(seconds / ph.control_period)):
        cmd = _commands(k * ph.control_period, hold)
        ref_local.data.qpos[:] = ph.data.qpos
        ref_local.data.qvel[:] = ph.data.qvel
        ref_local.data.qacc_warmstart[:] = ph.data.qacc_warmstart
        for p in (ph, ref, ref_local):
            p.set_motor_torques(cmd)
            p.step()
        gt = ph.ground_truth()
        local = max(local, float(np.max(np.abs(
            gt.joint_torque - ref_local.ground_truth().joint_torque))))
        glob = max(glob, float(np.max(np.abs(gt.joint_torque - ref.ground_truth().joint_torque))))
        exact = [c.simulator_torque(float(d)) for c, d in zip(comp, gt.deflection, strict=True)]
        reeval = max(reeval, float(np.max(np.abs(gt.joint_torque - exact))))
        tmax = max(tmax, float(np.max(np.abs(gt.joint_torque))))
    for p in (ph, ref, ref_local):
        p.close()
    return {"local": local, "global": glob, "reeval": reeval, "tmax": tmax}


def constraint_error(seconds: float) -> dict[str, tuple[float, float, float]]:
    """Per config: (rms error, max error, max |lambda|) of f vs the KKT multiplier (N)."""
    sys.path.insert(0, str(ROOT / "tests"))
    import test_physics_verification as tv
    from hdforce_sim.physics import Physics
    out = {}
    for name in ("config_a.yaml", "config_b.yaml"):
        cfg = _cfg(name)
        ph = Physics(cfg)
        ref = tv.Ref.of(cfg)
        dof, qadr = tv._order(ph), tv._qorder(ph)
        G = ph.ground_truth().joint_torque / ref.N
        errs, lams = [], []
        for k in range(1, int(seconds / ph.control_period) + 1):
            t = k * ph.control_period
            ph.set_motor_torques(G + np.array([0.08 * math.sin(3 * t),
                                               -0.05 * math.cos(2 * t)]))
            ph.step()
            if k % 10 == 0:
                gt = ph.ground_truth()
                d = ph.data
                lam = tv._kkt_multiplier(ref, d.qpos[qadr], d.qvel[dof],
                                         d.ctrl[ph.built.actuator], cfg.constraint.type, cfg)
                errs.append(gt.constraint_force - lam)
                lams.append(abs(lam))
        e = np.array(errs)
        out[name] = (float(np.sqrt(np.mean(e**2))), float(np.max(np.abs(e))), max(lams))
        ph.close()
    return out


def energy_drift(seconds: float) -> dict[str, tuple[float, float]]:
    """(max |E - E0|, max kinetic energy) in J over ``seconds`` without friction and input."""
    sys.path.insert(0, str(ROOT / "tests"))
    import test_physics_verification as tv
    from hdforce_sim.physics import Physics
    out = {}
    base = tv._no_friction(_cfg("config_a.yaml"))
    free = tv._free(base).with_overrides(
        {"initial_state": {"qdot": {"joint1": 1.0, "joint2": -1.5}}})
    for label, cfg, constrained in (("free space", free, False), ("on the wall", base, True)):
        ph = Physics(cfg, constrained=constrained)
        ref = tv.Ref.of(cfg)
        e0, _ = tv._total_energy(ph, ref)
        worst = kin_max = 0.0
        for k in range(1, int(seconds / ph.control_period) + 1):
            ph.step()
            if k % 250 == 0:
                e, kin = tv._total_energy(ph, ref)
                worst = max(worst, abs(e - e0))
                kin_max = max(kin_max, kin)
        out[label] = (worst, kin_max)
        ph.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter runs")
    ap.add_argument("--speed-json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    try:
        if args.speed_json:
            print(json.dumps(speed(0.5 if args.quick else 2.0)))
            return 0
        scale = 0.25 if args.quick else 1.0
        print("physics steps per second (RK4, passive callback at every stage):")
        for kind in ("c", "python"):
            env = dict(os.environ, HDFORCE_SIM_PASSIVE=kind)
            cmd = [sys.executable, __file__, "--speed-json"] + (["--quick"] if args.quick
                                                                 else [])
            res = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
            if res.returncode != 0:
                print(f"  {kind}: failed: {(res.stderr.strip().splitlines() or ['?'])[-1]}")
                continue
            figures = json.loads(res.stdout.strip().splitlines()[-1])
            figures.pop("backend")
            for label, v in figures.items():
                print(f"  {kind:6s} {label:28s} {v:10.0f} steps/s")
        for where, constrained, friction in (("free space, no friction", False, False),
                                              ("free space", False, True),
                                              ("on the wall", True, True)):
            acc = torque_accuracy(2.0 * scale, constrained, friction)
            print(f"HD torque, config_a {where}, {2 * scale:g} s at dt 0.5 ms vs 0.05 ms "
                  f"(|tau| up to {acc['tmax']:.3g} N·m):")
            print(f"  one control period from the same state: max error {acc['local']:.3g} N·m")
            print(f"  whole trajectory (incl. phase drift):    max error {acc['global']:.3g} N·m")
            print(f"  reported vs exact law on the state:      max error {acc['reeval']:.3g} N·m")
        for name, (rms, mx, lam) in constraint_error(5.0 * scale).items():
            print(f"constraint force vs independent multiplier, {name}: rms {rms * 1e3:.3g} mN, "
                  f"max {mx * 1e3:.3g} mN (|f| up to {lam:.3g} N)")
        for label, (worst, kin) in energy_drift(10.0 * scale).items():
            print(f"energy drift without friction/input, {10 * scale:g} s, {label}: "
                  f"{worst:.3g} J = {worst / kin:.2g} of the max kinetic energy {kin:.3g} J")
    except HdforceError as exc:
        print(f"bench_physics: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
