"""Self-calibration: the drive identification, its file, and the estimator that uses it.

Tier 1 (no ROS): the Dahl recursion against a fine numerical integration, the fit against the
*simulated plant* (hdforce_sim, which shares no code with the controllers' model) in a
closed-loop excitation, the estimator's calibrated terms against independent formulas, and
the calibration file's round trip and errors.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from hdforce.calibration import (
    apply_calibration,
    calibration_document,
    load_calibration,
    write_calibration,
)
from hdforce.config import (
    ConfigError,
    EstimatorParams,
    HysteresisParams,
    KinematicHarmonic,
    ModuleParams,
    load_config,
)
from hdforce.estimator import HysteresisInput, TorqueEstimator
from hdforce.identification import (
    IdentificationError,
    IdentificationOptions,
    ModuleRecording,
    dahl_response,
    identify_drive,
)
from hdforce.identify_cmd import excitation_config

CONFIG_A = "config/config_a.yaml"


def dahl_reference(delta: np.ndarray, torque: float, stiffness: float, substeps: int = 2000
                   ) -> np.ndarray:
    """ż = σ (δ̇ - |δ̇| z / τ_h) by explicit Euler with many substeps per segment."""
    z = np.zeros_like(delta)
    zz = 0.0
    for k in range(1, delta.size):
        d = (delta[k] - delta[k - 1]) / substeps
        for _ in range(substeps):
            zz += stiffness * (d - abs(d) * zz / torque)
        z[k] = zz
    return z


def test_dahl_response_matches_a_fine_integration() -> None:
    t = np.linspace(0.0, 1.0, 400)
    delta = 3e-5 * np.sin(2 * math.pi * 2 * t) + 1e-5 * np.sin(2 * math.pi * 7 * t)
    ref = dahl_reference(delta, 0.8, 5e4)
    got = dahl_response(delta, 0.8, 5e4)
    assert np.max(np.abs(got - ref)) < 1e-3 * 0.8
    # the loop saturates towards ±τ_h on long strokes and never leaves the band
    assert np.max(np.abs(got)) <= 0.8
    long = np.concatenate([np.linspace(0, 1e-3, 200), np.linspace(1e-3, -1e-3, 400)])
    z = dahl_response(long, 0.8, 5e4)
    assert z[199] == pytest.approx(0.8, rel=1e-6)
    assert z[-1] == pytest.approx(-0.8, rel=1e-6)


def test_dahl_response_handles_strokes_far_longer_than_one_block() -> None:
    # thousands of saturating reversals: the blocked evaluation must stay finite and exact
    delta = 1e-3 * np.sign(np.sin(np.arange(20000) * 0.37))
    z = dahl_response(delta, 0.5, 1e6)
    assert np.all(np.isfinite(z))
    steps = np.diff(delta)
    moving = np.flatnonzero(steps != 0) + 1
    assert np.allclose(z[moving], 0.5 * np.sign(steps[moving - 1]))


def simulate_excitation(config_path: str, seconds: float, overrides: dict | None = None
                        ) -> tuple[object, dict[str, ModuleRecording]]:
    """The excitation of `hdforce identify` on the simulated plant, without ROS."""
    from hdforce_sim.physics import Physics

    from hdforce.control_law import JointModuleLaw, ModuleSample
    from hdforce.controller_gains import gains_for

    cfg = load_config(config_path)
    if overrides:
        cfg = cfg.with_overrides(overrides)
    exc = excitation_config(cfg)
    view = exc.controller_view()
    laws = [JointModuleLaw(view, j, gains_for(view), None) for j in exc.joint_names]
    steps = round(seconds / exc.simulation.control_period) + 1
    n = len(laws)
    t = np.zeros(steps)
    th = np.zeros((steps, n))
    q = np.zeros((steps, n))
    tm = np.zeros((steps, n))
    with Physics(exc, constrained=False) as ph:
        for k in range(steps):
            s = ph.sample()
            t[k] = s.stamp
            th[k] = s.motor_angle
            q[k] = s.link_angle
            cmd = np.array([law.update(ModuleSample(s.stamp, float(s.motor_angle[i]),
                                                    float(s.link_angle[i])),
                                       exc.simulation.control_period).motor_torque
                            for i, law in enumerate(laws)])
            tm[k] = ph.set_motor_torques(cmd)
            ph.step()
    recs = {j: ModuleRecording(j, t, th[:, i], q[:, i], tm[:, i])
            for i, j in enumerate(exc.joint_names)}
    return cfg, recs


@pytest.fixture(scope="module")
def told_25_percent_stiff() -> tuple[object, dict[str, ModuleRecording], list]:
    """Realistic plant (config a); the controllers told K_fo 25 % above the plant's, no
    kinematic error: the excitation and each module's fit."""
    cfg = load_config(CONFIG_A)
    k_plant = cfg.plant.modules[0].harmonic_drive.K_fo
    over = {"nominal": {j: {"harmonic_drive": {"K_fo": 1.25 * k_plant}}
                        for j in cfg.joint_names}}
    told, recs = simulate_excitation(CONFIG_A, 16.0, over)
    fits = [identify_drive(recs[j], told.nominal.module(j))  # type: ignore[attr-defined]
            for j in told.joint_names]  # type: ignore[attr-defined]
    return told, recs, fits


def test_identifies_the_plant_stiffness_and_kinematic_error(told_25_percent_stiff) -> None:
    cfg, _recs, fits = told_25_percent_stiff
    for i, j in enumerate(cfg.joint_names):  # type: ignore[attr-defined]
        plant = cfg.plant.modules[i]  # type: ignore[attr-defined]
        fit = fits[i]
        assert fit.joint == j
        k = plant.harmonic_drive.K_fo
        assert abs(fit.values["K_fo"] - k) < 0.03 * k, (j, fit.values["K_fo"])
        assert fit.std_errors["K_fo"] < 0.01 * k
        got = {h["order"]: h for h in fit.kinematic_error_harmonics()}
        for h in plant.transmission.kinematic_error:
            assert h.order in got, (j, h.order, fit.not_identified)
            assert abs(got[h.order]["amplitude"] - h.amplitude) < 0.10 * h.amplitude
            # same harmonic in phase (mod 2π)
            dphi = math.remainder(got[h.order]["phase"] - h.phase, 2 * math.pi)
            assert abs(dphi) < 0.15
        # C_f where the excitation's torques show it (joint1, 1-25 N·m), held and named where
        # they do not (joint2, 0-7 N·m: eq. 9 bends its deflection by 0.15 link counts)
        if j == "joint1":
            assert "C_f" not in fit.not_identified
            c_f = plant.harmonic_drive.C_f
            assert abs(fit.values["C_f"] - c_f) < 0.1 * c_f, fit.values["C_f"]
        else:
            assert "link-encoder counts" in fit.not_identified["C_f"]
            assert fit.held["C_f"] == cfg.nominal.module(j).harmonic_drive.C_f  # type: ignore[attr-defined]
        # the hysteresis element is the plant's: the fit compares the element smoothed like
        # the torque it is part of (unsmoothed, joint1's came out 0.70 N·m / 3.5·10⁴ N·m/rad,
        # its minor loops in the drive's vibration taken for a softer element)
        hys = plant.transmission.hysteresis
        assert abs(fit.values["hysteresis_torque"] - hys.torque) < 0.10 * hys.torque, (
            j, fit.values["hysteresis_torque"])
        assert abs(fit.values["hysteresis_stiffness"] - hys.stiffness) < 0.15 * hys.stiffness, (
            j, fit.values["hysteresis_stiffness"])


def test_calibration_file_round_trip_and_overlay(told_25_percent_stiff, tmp_path: Path) -> None:
    _, _, fits = told_25_percent_stiff
    doc = calibration_document(fits, config_name="config_a", source="test",
                               hysteresis_input="link_tracker")
    path = write_calibration(tmp_path / "calibration.yaml", doc)
    assert load_calibration(path) == doc
    cal = apply_calibration(load_config(CONFIG_A), path)
    for f in fits:
        hd = cal.nominal.module(f.joint).harmonic_drive
        assert hd.K_fo == f.values["K_fo"]
        assert len(hd.kinematic_error) == len(f.kinematic_error_harmonics())
        assert hd.hysteresis.torque == f.values["hysteresis_torque"]
        # the drive's load friction, for the rotor-balance blend (the plant's is 0.01)
        assert hd.load_friction == f.values["drive_load"]
        assert 0.005 < hd.load_friction < 0.02, (f.joint, hd.load_friction)
    # the plant is untouched
    assert cal.plant == load_config(CONFIG_A).plant
    # an element fitted for one estimator input is refused by a configuration running the
    # other, and a file from before the key (the low-pass's) by the default configuration
    lowpass = load_config(CONFIG_A).with_overrides(
        {"controller": {"estimator": {"hysteresis_input": "deflection_lowpass"}}})
    with pytest.raises(ConfigError, match=r"calibration\.yaml: hysteresis_input: the "
                                          r"hysteresis element .* was fitted for the estimator "
                                          r"input link_tracker, .* runs deflection_lowpass"):
        apply_calibration(lowpass, path)
    legacy = dict(doc)
    del legacy["hysteresis_input"]
    old = write_calibration(tmp_path / "legacy.yaml", legacy)
    assert apply_calibration(lowpass, old).nominal.module("joint1").harmonic_drive.K_fo == \
        fits[0].values["K_fo"]
    with pytest.raises(ConfigError, match=r"legacy\.yaml: hysteresis_input: .* fitted for the "
                                          r"estimator input deflection_lowpass"):
        apply_calibration(load_config(CONFIG_A), old)
    # without an element the input does not matter
    bare = {**legacy, "nominal": {j: {"harmonic_drive": {"K_fo": 9100.0}}
                                  for j in legacy["nominal"]}}
    apply_calibration(load_config(CONFIG_A), write_calibration(tmp_path / "bare.yaml", bare))


def test_weak_excitation_is_an_error_naming_the_parameter() -> None:
    cfg = load_config(CONFIG_A)
    rng = np.random.default_rng(1)
    k = 4000
    t = np.arange(k) * 1e-3
    rec = ModuleRecording("joint1", t, rng.normal(0, 1e-6, k), rng.normal(0, 1e-8, k),
                          np.zeros(k))
    with pytest.raises(IdentificationError, match="too weak to identify K_fo"):
        identify_drive(rec, cfg.nominal.module("joint1"))


@pytest.mark.parametrize("bad, match", [
    ("nan", "NaN"), ("gap", "not uniformly spaced"), ("short", "too few"),
    ("shape", "must be equal"),
])
def test_bad_recordings_are_one_line_errors(bad: str, match: str) -> None:
    k = 9000
    t = np.arange(k) * 1e-3
    a = np.zeros(k)
    kw = dict(time=t, motor_angle=a.copy(), link_angle=a.copy(), motor_torque=a.copy())
    if bad == "nan":
        kw["link_angle"][5] = math.nan
    elif bad == "gap":
        kw["time"] = np.concatenate([t[:100], t[101:] + 0.0, [t[-1] + 2e-3]])
    elif bad == "short":
        kw = {k2: v[:300] for k2, v in kw.items()}
    elif bad == "shape":
        kw["motor_torque"] = a[:-1]
    with pytest.raises(IdentificationError, match=match) as info:
        rec = ModuleRecording("joint1", **kw)
        identify_drive(rec, load_config(CONFIG_A).nominal.module("joint1"))
    assert "\n" not in str(info.value)


def test_estimator_subtracts_the_calibrated_kinematic_error() -> None:
    cfg = load_config(CONFIG_A)
    mod = cfg.nominal.module("joint1")
    harmonics = (KinematicHarmonic(order=1, amplitude=4e-5, phase=0.4),
                 KinematicHarmonic(order=2, amplitude=1.2e-4, phase=-0.9))
    cal = replace(mod, harmonic_drive=replace(mod.harmonic_drive, kinematic_error=harmonics))
    plain = TorqueEstimator(mod, EstimatorParams())
    calibrated = TorqueEstimator(cal, EstimatorParams())
    N = mod.gear_ratio
    for theta in np.linspace(-40.0, 40.0, 37):
        ke = 4e-5 * math.sin(theta + 0.4) + 1.2e-4 * math.sin(2 * theta - 0.9)
        q = theta / N - 2e-3                      # 2 mrad of measured deflection
        expected = plain.estimate(theta, q - ke).tau  # the deflection the drive carries
        assert calibrated.estimate(theta, q).tau == pytest.approx(expected, rel=1e-12,
                                                                   abs=1e-9)


def _causal_lowpass_reference(x: np.ndarray, cutoff_hz: float, period: float) -> np.ndarray:
    """First-order causal low-pass (exact discretization) started at x[0], by
    scipy.signal.lfilter: the independent reference of the ``deflection_lowpass`` input."""
    from scipy.signal import lfilter

    a = math.exp(-2.0 * math.pi * cutoff_hz * period)
    y, _ = lfilter([1.0 - a], [1.0, -a], x, zi=[a * x[0]])
    return np.asarray(y)


def _alpha_beta_reference(y: np.ndarray, bandwidth_hz: float, damping: float,
                          period: float) -> np.ndarray:
    """The alpha-beta tracker's angle as a linear system (scipy.signal.dlsim), started on
    y[0] at rest: the independent reference of HysteresisInput's link tracker."""
    from scipy.signal import dlsim

    from hdforce.velocity_observer import observer_gains

    l1, l2 = observer_gains(bandwidth_hz, damping, period)
    # s_k = F s_(k-1) + G y_k with s = (angle, velocity); the output is s_k's angle
    F = np.array([[1.0 - l1, period * (1.0 - l1)], [-l2 / period, 1.0 - l2]])
    G = np.array([[l1], [l2 / period]])
    _, out, _ = dlsim((F, G, F[:1], G[:1], period), y[1:], x0=np.array([y[0], 0.0]))
    return np.concatenate([[y[0]], out[:, 0]])


def _told_an_element(kind: str) -> tuple[ModuleParams, ModuleParams, EstimatorParams]:
    """Config a's nominal joint1, the same told a 0.6 N·m / 3·10⁴ N·m/rad Dahl element, and
    the estimator's settings with the element's input ``kind``."""
    mod = load_config(CONFIG_A).nominal.module("joint1")
    hys = HysteresisParams(torque=0.6, stiffness=3e4)
    cal = replace(mod, harmonic_drive=replace(mod.harmonic_drive, hysteresis=hys))
    return mod, cal, EstimatorParams(hysteresis_input=kind)


@pytest.mark.parametrize("kind", ["link_tracker", "deflection_lowpass"])
def test_estimator_hysteresis_equals_the_offline_recursion(kind: str) -> None:
    """The online element (its input filter + exact Dahl step) is the offline recursion on
    an independently computed input."""
    mod, cal, params = _told_an_element(kind)
    period = 1e-3
    est = TorqueEstimator(cal, params, period)
    spring = TorqueEstimator(mod, params)
    rng = np.random.default_rng(3)
    k = 3000
    t = np.arange(k) * period
    delta = 2e-3 * np.sin(2 * math.pi * 0.7 * t) + rng.normal(0, 2e-6, k)
    theta = 30.0 * np.sin(0.5 * t)
    q = theta / mod.gear_ratio - delta
    got = np.array([est.estimate(a, b).tau - spring.estimate(a, b).tau
                    for a, b in zip(theta, q, strict=True)])
    if kind == "link_tracker":
        x = theta / mod.gear_ratio - _alpha_beta_reference(
            q, params.hysteresis_tracker_hz, params.hysteresis_tracker_damping, period)
    else:
        x = _causal_lowpass_reference(theta / mod.gear_ratio - q,
                                      params.hysteresis_filter_hz, period)
    ref = dahl_response(x, 0.6, 3e4)
    assert np.max(np.abs(got - ref)) < 1e-9
    # the batch form the identification runs is the same recursion
    series = HysteresisInput(params, mod.gear_ratio, period).series(theta, q)
    assert np.max(np.abs(series - x)) < 1e-12
    with pytest.raises(ValueError, match="period"):
        TorqueEstimator(cal, params)


@pytest.mark.parametrize("kind", ["link_tracker", "deflection_lowpass"])
def test_the_element_state_round_trips_and_its_small_motion_spring(kind: str) -> None:
    """What the loop check (hdforce.loop_stability) reads and writes: the input filter's and
    the element's state, written into a fresh estimator, continue the same estimates; the
    small-motion element is the spring σ_h about its centre, which the exact Dahl step
    approaches for small steps from the centre of its loop; reset undoes it."""
    mod, cal, params = _told_an_element(kind)
    period = 1e-3
    a, b = TorqueEstimator(cal, params, period), TorqueEstimator(cal, params, period)
    t = np.arange(400) * period
    theta = 30.0 * np.sin(0.5 * t)
    q = theta / mod.gear_ratio - 1e-4 * np.sin(2 * math.pi * 3.0 * t)
    for k in range(200):
        a.estimate(theta[k], q[k])
    assert a.hysteresis_input is not None and b.hysteresis_input is not None
    assert all(math.isnan(v) for v in b.hysteresis_input.state)
    b.hysteresis_input.set_state(a.hysteresis_input.state)
    b.set_element_state(*a.element_state)
    for k in range(200, 400):
        assert b.estimate(theta[k], q[k]).tau == a.estimate(theta[k], q[k]).tau
    with pytest.raises(ValueError, match="state values"):
        b.hysteresis_input.set_state((0.0, 0.0, 0.0))
    # a fresh filter's state (NaN) written back leaves the filter to start on the next sample
    c = TorqueEstimator(cal, params, period)
    assert c.hysteresis_input is not None
    c.hysteresis_input.set_state(TorqueEstimator(cal, params, period)
                                 .hysteresis_input.state)   # type: ignore[union-attr]
    fresh = TorqueEstimator(cal, params, period)
    for k in range(50):
        assert c.estimate(theta[k], q[k]).tau == fresh.estimate(theta[k], q[k]).tau
    # the small-motion spring against the exact step from the centre of the loop: the filter
    # held on (θ0, q0) at rest, then the motor moved by N h (h link-side); the input moves by
    # h through the tracker (q unchanged, no residual) or by (1 - α) h through the low-pass
    N = mod.gear_ratio
    theta0, h = 1.0, 1e-7
    q0 = theta0 / N - 1e-4
    held = (q0, 0.0) if kind == "link_tracker" else (theta0 / N - q0,)
    dx = h if kind == "link_tracker" else (1.0 - math.exp(
        -2.0 * math.pi * params.hysteresis_filter_hz * period)) * h
    centre = theta0 / N - q0
    exact = TorqueEstimator(cal, params, period)
    spring = TorqueEstimator(cal, params, period)
    for est in (exact, spring):
        est.hysteresis_input.set_state(held)          # type: ignore[union-attr]
    exact.set_element_state(centre, 0.0)
    spring.small_motion_element(centre)
    bare = TorqueEstimator(mod, params)
    m1 = theta0 + N * h
    got = spring.estimate(m1, q0).tau - bare.estimate(m1, q0).tau
    step = exact.estimate(m1, q0).tau - bare.estimate(m1, q0).tau
    assert got == pytest.approx(3e4 * dx, rel=1e-6)
    # the exact step is 0.6 (1 - exp(-3e4 dx / 0.6)): below the spring by σ dx / (2 τ_h)
    assert step == pytest.approx(0.6 * (1.0 - math.exp(-3e4 * dx / 0.6)), rel=1e-6)
    assert 0.0 < (got - step) / got < 3e4 * dx / 0.6
    spring.reset()
    fresh = TorqueEstimator(cal, params, period)
    for k in range(400):
        assert spring.estimate(theta[k], q[k]).tau == fresh.estimate(theta[k], q[k]).tau
    with pytest.raises(ValueError, match="no hysteresis element"):
        bare.small_motion_element(0.0)


def test_the_link_tracker_input_carries_the_motor_side_vibration_of_a_slow_link() -> None:
    """A link moving slowly (0.1 rad/s, as a link held by the surface) read by a 20-bit
    encoder with 2 µrad noise, and a drive vibrating at 100 Hz with 5 µrad on the motor side:
    the tracker's input follows the true deflection within the link encoder's filtered noise,
    while the 50 Hz low-pass of the measured deflection cuts the vibration and keeps part of
    the noise."""
    cfg = load_config(CONFIG_A)
    mod = cfg.nominal.module("joint1")
    N = mod.gear_ratio
    period = 1e-3
    t = np.arange(4000) * period
    q_true = 0.1 * t
    delta = 1e-4 + 5e-6 * np.sin(2 * math.pi * 100.0 * t)
    count = 2 * math.pi / 2**20
    q = np.round((q_true + np.random.default_rng(5).normal(0, 2e-6, t.size)) / count) * count
    theta = N * (q_true + delta)
    late = slice(500, None)
    trk = HysteresisInput(EstimatorParams(), N, period).series(theta, q)
    lp = HysteresisInput(EstimatorParams(hysteresis_input="deflection_lowpass"), N,
                         period).series(theta, q)
    e_trk = float(np.sqrt(np.mean((trk - delta)[late] ** 2)))
    e_lp = float(np.sqrt(np.mean((lp - delta)[late] ** 2)))
    e_raw = float(np.sqrt(np.mean((theta / N - q - delta)[late] ** 2)))
    print(f"input error rms: tracker {e_trk * 1e6:.2f} µrad, low-pass {e_lp * 1e6:.2f} µrad, "
          f"raw {e_raw * 1e6:.2f} µrad")
    assert e_trk < 0.5 * e_lp and e_trk < 0.5 * e_raw


def test_calibration_errors_name_the_file_and_key(tmp_path: Path) -> None:
    cfg = load_config(CONFIG_A)
    p = tmp_path / "cal.yaml"
    p.write_text("hdforce_calibration: 1\nnominal:\n  joint9: {harmonic_drive: {K_fo: 1.0}}\n")
    with pytest.raises(ConfigError, match=r"cal\.yaml: nominal\.joint9: unknown joint"):
        apply_calibration(cfg, p)
    p.write_text("hdforce_calibration: 1\nnominal:\n  joint1: {harmonic_drive: {K_fo: -3}}\n")
    with pytest.raises(ConfigError, match=r"cal\.yaml: .*K_fo"):
        apply_calibration(cfg, p)
    p.write_text("hdforce_calibration: 1\nnominal:\n  joint1: {link: {mass: 3}}\n")
    with pytest.raises(ConfigError, match=r"cal\.yaml: nominal\.joint1\.link"):
        apply_calibration(cfg, p)
    p.write_text("nominal: {}\n")
    with pytest.raises(ConfigError, match="hdforce_calibration"):
        apply_calibration(cfg, p)
    with pytest.raises(ConfigError, match="no such calibration file"):
        apply_calibration(cfg, tmp_path / "missing.yaml")


def test_plant_drive_effects_belong_under_transmission() -> None:
    cfg = load_config(CONFIG_A)
    raw = dict(cfg.raw)
    import copy

    raw = copy.deepcopy(cfg.raw)
    raw["plant"]["modules"][0]["harmonic_drive"]["hysteresis"] = {"torque": 0.5}
    from hdforce.config import parse_config

    with pytest.raises(ConfigError, match=r"plant\.modules\[0\]\.harmonic_drive\.hysteresis"):
        parse_config(raw, "x.yaml")


def run_cli(*args: str) -> tuple[int, str]:
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "hdforce.cli", *args], capture_output=True,
                       text=True, timeout=120)
    return p.returncode, p.stderr.strip()


def test_identify_refuses_a_bag_without_the_modules_topics(tmp_path: Path) -> None:
    from hdforce.bag import BagWriter

    bag = tmp_path / "bag"
    with BagWriter(bag) as w:
        w.add_topic("/clock", "rosgraph_msgs/msg/Clock")
    code, err = run_cli("identify", "--config", CONFIG_A, "--bag", str(bag), "--out",
                        str(tmp_path / "cal.yaml"))
    assert code == 2
    assert err.count("\n") == 0 and "no topic /joint1/motor_encoder" in err
    code, err = run_cli("identify", "--config", CONFIG_A, "--bag", str(tmp_path / "nope"),
                        "--out", str(tmp_path / "cal.yaml"))
    assert code == 2 and "no such bag" in err and err.count("\n") == 0
    assert not (tmp_path / "cal.yaml").exists()


def test_a_second_identify_in_the_same_directory_is_refused(tmp_path: Path) -> None:
    """Two identifies with their --out in one directory would share its excitation config
    and bag (one fitted the other's configuration, once): the second is refused before it
    writes anything."""
    import fcntl

    work = tmp_path / "identify"
    work.mkdir()
    with open(work / ".lock", "w") as held:    # as a running identify holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        code, err = run_cli("identify", "--config", CONFIG_A, "--out",
                            str(tmp_path / "cal.yaml"))
    assert code == 2, err
    assert err.count("\n") == 0 and "another hdforce identify" in err and str(work) in err
    assert not (work / "excitation.yaml").exists() and not (tmp_path / "cal.yaml").exists()


def test_a_bag_with_a_second_writer_is_refused(tmp_path: Path) -> None:
    """Another run on the same ROS domain writes the same topics with the same stamps: its
    samples would silently mix with the module's own; a repeated identical one is fine."""
    from rclpy.serialization import serialize_message

    from hdforce import ros_common as common
    from hdforce.bag import BagWriter
    from hdforce.errors import BagError
    from hdforce.identify_cmd import recordings_from_bag

    cfg = load_config(CONFIG_A)
    period_ns = 1_000_000

    def write(path: Path, foreign: bool) -> None:
        with BagWriter(path) as w:
            for j in cfg.joint_names:
                topics = (common.motor_encoder_topic(j), common.link_encoder_topic(j),
                          common.effort_command_topic(j))
                for t in topics:
                    w.add_topic(t, "sensor_msgs/msg/JointState")
            ts = 1
            for k in range(300):
                ns = k * period_ns
                for j in cfg.joint_names:
                    msgs = [(common.motor_encoder_topic(j),
                             common.joint_state(ns, [j], [0.01 * k])),
                            (common.link_encoder_topic(j),
                             common.joint_state(ns, [j], [1e-4 * k])),
                            (common.effort_command_topic(j), common.effort_message(ns, j, 0.1))]
                    if k == 150:    # a republished sample: the same message again
                        msgs.append(msgs[0])
                    if foreign and k == 200:
                        msgs.append((common.link_encoder_topic(j),
                                     common.joint_state(ns, [j], [0.5])))
                    for topic, msg in msgs:
                        w.write(topic, serialize_message(msg), ts)
                        ts += 1

    write(tmp_path / "own", False)
    recs = recordings_from_bag(tmp_path / "own", cfg)
    assert [r.time.size for r in recs["joint1"]] == [300]
    write(tmp_path / "mixed", True)
    with pytest.raises(BagError, match=r"link_encoder: two different messages for the sample "
                                       r"at t = 0\.200 s: a second writer"):
        recordings_from_bag(tmp_path / "mixed", cfg)


def test_run_refuses_a_bad_calibration_before_starting(tmp_path: Path) -> None:
    cal = tmp_path / "cal.yaml"
    cal.write_text("hdforce_calibration: 1\nnominal:\n  joint1: {harmonic_drive: "
                   "{C_f: 0}}\n")
    code, err = run_cli("run", "--config", CONFIG_A, "--calibration", str(cal), "--duration",
                        "1", "--out", str(tmp_path / "out"), "--quiet")
    assert code == 2 and err.count("\n") == 0
    assert "cal.yaml" in err and "C_f" in err


def test_brake_times_from_a_runs_fault_record() -> None:
    import json

    from hdforce.identify_cmd import brake_times

    faults = [{"joint": "joint1", "t": 7.503, "why": "no command"},
              {"joint": "joint1", "t": 9.0, "why": "again"},
              {"joint": "joint2", "t": 8.0, "why": "no command"}]
    loop = {"bridge_counters": {"faults": json.dumps(faults)}}
    assert brake_times({"hdforce.loop_json": json.dumps(loop)}) == {"joint1": 7.503,
                                                                    "joint2": 8.0}
    assert brake_times({}) == {}
    assert brake_times({"hdforce.loop_json": "not json"}) == {}


def test_weak_parameters_take_a_parameter_left_on_a_bound_first() -> None:
    from hdforce.identification import _at_bound, _weak_parameters

    mod = load_config(CONFIG_A).nominal.module("joint2")
    # the fit that dropped config a's joint2 hysteresis element: the rotor's viscous
    # friction at its bound 0, the element diverged (its torque unidentified)
    values = {"K_fo": 8965.0, "C_f": 0.0438, "motor_viscous": 6e-32, "motor_coulomb": 6.3e-4,
              "hysteresis_torque": 2.0e4, "hysteresis_stiffness": 37.0}
    errors = {"K_fo": 19.0, "C_f": 0.0029, "motor_viscous": 3.2e-6, "motor_coulomb": 5.5e-5,
              "hysteresis_torque": math.inf, "hysteresis_stiffness": 11.0}
    assert _at_bound(values, mod) == {"motor_viscous"}
    assert _weak_parameters(values, errors, IdentificationOptions(),
                            _at_bound(values, mod)) == ["motor_viscous"]
    # without one on a bound, the least identified goes first, as before
    inside = dict(values, motor_viscous=1e-5)
    assert _at_bound(inside, mod) == set()
    assert _weak_parameters(inside, errors, IdentificationOptions(),
                            _at_bound(inside, mod)) == ["hysteresis_torque"]


def test_identify_in_the_graph_fits_every_drive_of_config_a(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    """`hdforce identify --in-process` on the realistic config a: every module's drive.

    This excitation's joint2 fit once fell into a minimum without its hysteresis element (the
    rotor's viscous friction at 0 while the element diverged; C_f 0.051 for the plant's
    0.010, residual 9 % of the torque); the refit from the first guesses with the bound
    parameter held finds 1.04 N·m and 2.9 %.
    """
    from hdforce.identify_cmd import identify

    monkeypatch.setenv("HDFORCE_CACHE_DIR", str(tmp_path / "cache"))
    cfg = load_config(CONFIG_A)
    doc = identify(cfg, tmp_path / "calibration.yaml", in_process=True, progress=False,
                   log=lambda s: None)
    for i, j in enumerate(cfg.joint_names):
        plant = cfg.plant.modules[i]
        hd = doc["nominal"][j]["harmonic_drive"]
        fit = doc["fit"][j]
        k = plant.harmonic_drive.K_fo
        assert abs(hd["K_fo"] - k) < 0.03 * k, (j, hd["K_fo"])
        assert hd.get("hysteresis", {}).get("torque", 0.0) > 0.1, (j, fit)
        assert fit["residual_rms"] < 0.05 * fit["torque_rms"], (j, fit)
