"""FreeSpaceBaseline: interpolation, clamping, save/load and validation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hdforce.baseline import (
    BaselineError,
    FreeSpaceBaseline,
    coulomb_step_shapes,
    fit_step_amplitude,
)
from hdforce.errors import HdforceError

NAMES = ("joint1", "joint2")


def sample_baseline() -> FreeSpaceBaseline:
    t = np.array([0.0, 0.001, 0.003, 0.01, 0.5])
    tau = np.column_stack([np.sin(50 * t), 2.0 + np.cos(7 * t)])
    return FreeSpaceBaseline.from_samples(t, tau, NAMES, "abc123")


def test_interpolation_matches_np_interp_and_clamps() -> None:
    b = sample_baseline()
    ts = np.concatenate([np.linspace(-1.0, 1.0, 301), b.time])
    for j in range(2):
        ref = np.interp(ts, b.time, b.torque[:, j])  # independent: clamps at the ends
        got = np.array([b.at(j, float(t)) for t in ts])
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-15)
    assert b.at(0, -5.0) == b.torque[0, 0]
    assert b.at(1, 99.0) == b.torque[-1, 1]
    np.testing.assert_allclose(b.at_all(0.002), [b.at(0, 0.002), b.at(1, 0.002)], atol=0)
    assert b.at_all(0.002).shape == (2,)
    with pytest.raises(ValueError):
        b.at(0, float("nan"))
    with pytest.raises(IndexError):
        b.at(-1, 0.0)


def test_single_sample_is_constant() -> None:
    b = FreeSpaceBaseline.from_samples([1.0], [[4.0]], ("j",), "")
    assert b.at(0, -3.0) == 4.0 and b.at(0, 7.0) == 4.0


def test_arrays_are_private_copies() -> None:
    t = np.array([0.0, 1.0])
    tau = np.array([[1.0], [2.0]])
    b = FreeSpaceBaseline.from_samples(t, tau, ("j",), "x")
    t[1] = 5.0
    tau[0, 0] = 9.0
    assert b.time[1] == 1.0 and b.at(0, 0.0) == 1.0
    with pytest.raises(ValueError):
        b.torque[0, 0] = 3.0


def test_save_load_roundtrip(tmp_path: Path) -> None:
    b = sample_baseline()
    path = tmp_path / "free.npz"
    b.save(path)
    c = FreeSpaceBaseline.load(path)
    assert np.array_equal(c.time, b.time) and np.array_equal(c.torque, b.torque)
    assert c.names == NAMES and c.fingerprint == "abc123" and c.source == str(path)
    assert c.index("joint2") == 1
    c.check(NAMES, "abc123")


@pytest.mark.parametrize(
    ("times", "torques", "names", "needle"),
    [
        ([0.0, 1.0, 1.0], [[0.0]] * 3, ("j",), "strictly increasing"),
        ([0.0, 2.0, 1.0], [[0.0]] * 3, ("j",), "strictly increasing"),
        ([0.0, np.nan], [[0.0]] * 2, ("j",), "time holds non-finite"),
        ([0.0, 1.0], [[0.0], [np.inf]], ("j",), "non-finite value (sample 1, column 0)"),
        ([0.0, 1.0], [0.0, 1.0], ("j",), "torque must have shape (2, n)"),
        ([[0.0, 1.0]], [[0.0], [1.0]], ("j",), "time must have shape (k,)"),
        ([], np.zeros((0, 1)), ("j",), "time must have shape (k,)"),
        ([0.0, 1.0], [[0.0, 1.0], [1.0, 2.0]], ("j",), "1 names for 2 torque columns"),
        ([0.0, 1.0], [[0.0, 1.0], [1.0, 2.0]], ("j", "j"), "duplicate joint names"),
        ([0.0, 1.0], [[0.0], [1.0]], ("",), "non-empty strings"),
    ],
)
def test_validation_in_memory(times: object, torques: object, names: tuple[str, ...],
                              needle: str) -> None:
    with pytest.raises(BaselineError) as info:
        FreeSpaceBaseline.from_samples(times, torques, names, "fp")  # type: ignore[arg-type,unused-ignore]
    msg = str(info.value)
    assert needle in msg and "\n" not in msg and msg.startswith("<memory>:")
    assert isinstance(info.value, HdforceError)


def write_npz(path: Path, **arrays: object) -> None:
    np.savez(path, **arrays)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("arrays", "needle"),
    [
        ({"time": [0.0, 1.0], "torque": [[0.0], [1.0]], "names": np.array(["j"])},
         "missing array 'fingerprint'"),
        ({"time": [1.0, 0.0], "torque": [[0.0], [1.0]], "names": np.array(["j"]),
          "fingerprint": np.array("f")}, "strictly increasing"),
        ({"time": [0.0, 1.0], "torque": [[0.0], [np.nan]], "names": np.array(["j"]),
          "fingerprint": np.array("f")}, "non-finite"),
        ({"time": [0.0, 1.0], "torque": [[0.0], [1.0]], "names": np.array(["a", "b"]),
          "fingerprint": np.array("f")}, "2 names for 1 torque columns"),
        ({"time": [0.0, 1.0], "torque": [[0.0], [1.0]], "names": np.array([1.0]),
          "fingerprint": np.array("f")}, "names must be a 1-d array of strings"),
        ({"time": np.array(["a", "b"]), "torque": [[0.0], [1.0]], "names": np.array(["j"]),
          "fingerprint": np.array("f")}, "time must be real numbers"),
    ],
)
def test_validation_on_load(tmp_path: Path, arrays: dict[str, object], needle: str) -> None:
    path = tmp_path / "bad.npz"
    write_npz(path, **arrays)
    with pytest.raises(BaselineError) as info:
        FreeSpaceBaseline.load(path)
    msg = str(info.value)
    assert needle in msg and str(path) in msg and "\n" not in msg


def test_load_missing_and_garbage(tmp_path: Path) -> None:
    with pytest.raises(BaselineError, match="no such file"):
        FreeSpaceBaseline.load(tmp_path / "nope.npz")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a zip file at all")
    with pytest.raises(BaselineError, match=r"not a readable \.npz") as info:
        FreeSpaceBaseline.load(garbage)
    assert str(garbage) in str(info.value)


def test_check_refuses_other_joints_or_stale_fingerprint() -> None:
    b = sample_baseline()
    with pytest.raises(BaselineError, match="recorded for joints"):
        b.check(("joint1",))
    with pytest.raises(BaselineError, match="stale"):
        b.check(NAMES, "other")
    with pytest.raises(BaselineError, match="no joint 'joint3'"):
        b.index("joint3")


def test_low_passed_removes_the_fast_content_and_keeps_the_motion_to_the_ends() -> None:
    """A free-space torque at the task's 0.16 Hz plus a 5.7 Hz ripple (a kinematic error's)
    and noise: through 1.5 Hz the ripple is gone and the motion kept, up to the ends (odd
    extension about a fitted end value); only the joints asked for are filtered; 0 Hz returns
    the baseline itself; a cutoff at or above Nyquist is an error."""
    t = np.arange(0.0, 20.0 + 5e-4, 1e-3)
    slow = 3.0 + 5.0 * np.sin(1.0 * t) + 0.4 * t
    ripple = 0.5 * np.sin(2 * np.pi * 5.73 * t)
    noise = np.random.default_rng(0).normal(0.0, 0.05, t.size)
    b = FreeSpaceBaseline.from_samples(t, np.column_stack([slow + ripple + noise, slow]),
                                       ("j1", "j2"), "fp")
    f = b.low_passed(1.5)
    assert f.names == b.names and f.fingerprint == "fp" and np.array_equal(f.time, b.time)
    err = f.torque[:, 0] - slow
    print(f"low-passed: error rms {np.sqrt(np.mean(err ** 2)):.4f} N·m, max "
          f"{np.abs(err).max():.4f} N·m, at the ends {err[0]:.4f} / {err[-1]:.4f} N·m "
          f"(ripple 0.5 N·m, noise 0.05 N·m)")
    inner = (t >= t[0] + 1 / 1.5) & (t <= t[-1] - 1 / 1.5)
    assert np.abs(err[inner]).max() < 0.01
    # at the ends the extension's anchor is a parabola's fit over 1/1.5 s of the noisy
    # samples: within 30 % of the ripple's amplitude
    assert np.abs(err).max() < 0.15
    assert np.abs(f.torque[:, 1] - slow).max() < 0.02      # a smooth column stays, ends too
    only = b.low_passed(1.5, ["j2"])                        # the other column untouched
    assert np.array_equal(only.torque[:, 0], b.torque[:, 0])
    assert np.array_equal(only.torque[:, 1], f.torque[:, 1])
    assert b.low_passed(0.0) is b and b.low_passed(1.5, []) is b
    with pytest.raises(BaselineError, match="cutoff 600 Hz"):
        b.low_passed(600.0)
    with pytest.raises(BaselineError, match="too few"):
        FreeSpaceBaseline.from_samples([0.0, 1.0], [[0.0], [1.0]], ("j",), "x").low_passed(0.1)


def _friction_run() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """20 s of a link reversing every π s (q̇ = cos t): a smooth torque, a Coulomb flip of
    0.2 N·m (tanh(q̇ / 0.01)), a 5.73 Hz ripple and noise."""
    t = np.arange(0.0, 20.0 + 5e-4, 1e-3)
    smooth = 3.0 + 5.0 * np.sin(1.0 * t) + 0.25 * np.cos(t)
    shape = np.tanh(np.cos(t) / 0.01)
    fast = 0.3 * np.sin(2 * np.pi * 5.73 * t) + np.random.default_rng(1).normal(0, 0.03, t.size)
    return t, smooth, shape, smooth + 0.2 * shape + fast


def test_fit_step_amplitude_measures_the_coulomb_flip_against_an_independent_truth() -> None:
    """The fitted amplitude of a known step in a smooth motion with a ripple and noise is
    the step's (0.2 N·m) to 3 %; a step of the wrong sign gives 0 (a Coulomb friction
    opposes the motion); a shape that never reverses (a held joint) gives 0; shapes must
    match."""
    t, smooth, shape, column = _friction_run()
    c = fit_step_amplitude(t, column, shape, 1.5)
    print(f"fitted step {c:.4f} N·m (true 0.2)")
    assert c == pytest.approx(0.2, rel=0.03)
    assert fit_step_amplitude(t, smooth - 0.2 * shape, shape, 1.5) == 0.0
    assert fit_step_amplitude(t, column, np.tanh(np.full(t.size, 0.3) / 0.01), 1.5) == 0.0
    with pytest.raises(ValueError, match="one length"):
        fit_step_amplitude(t, column, shape[:-1], 1.5)


def test_low_passed_keeps_a_step_it_is_given_and_smears_it_otherwise() -> None:
    """Through 1.5 Hz, a column with the Coulomb flip loses the ripple either way; with the
    step's shape the flip survives (error under 15 % of the 0.4 N·m flip around each
    reversal), without it the filter spreads it (over 40 %). A malformed shape is an
    error that names the joint."""
    t, smooth, shape, column = _friction_run()
    truth = smooth + 0.2 * shape
    b = FreeSpaceBaseline.from_samples(t, column[:, None], ("j1",), "fp")
    kept = b.low_passed(1.5, steps={"j1": shape}).torque[:, 0] - truth
    plain = b.low_passed(1.5).torque[:, 0] - truth
    inner = (t >= 1.0) & (t <= 19.0)
    print(f"around the reversals: max error {np.abs(kept[inner]).max():.4f} N·m with the "
          f"step, {np.abs(plain[inner]).max():.4f} N·m without")
    assert np.abs(kept[inner]).max() < 0.15 * 0.4
    assert np.abs(plain[inner]).max() > 0.4 * 0.4
    with pytest.raises(BaselineError, match="step shape of j1"):
        b.low_passed(1.5, steps={"j1": shape[:10]})


def test_coulomb_step_shapes_follow_each_modules_reference_velocity() -> None:
    """The shape is tanh(q̇_d / v_s) with q̇_d from the task's reference (the same as
    TaskReference gives) and v_s the module's nominal velocity scale."""
    from hdforce.config import load_config
    from hdforce.reference import TaskReference

    cfg = load_config("config/config_a.yaml")
    times = np.array([0.0, 1.0, 3.0, 4.5, 7.9])
    shapes = coulomb_step_shapes(cfg, times, ["joint2"])
    assert list(shapes) == ["joint2"]
    ref = TaskReference(cfg)
    v_s = cfg.nominal.module("joint2").friction.coulomb_velocity_scale
    want = np.tanh(np.array([ref.at(float(x)).qdot_d[1] for x in times]) / v_s)
    np.testing.assert_allclose(shapes["joint2"], want, rtol=0, atol=1e-12)


def test_baseline_from_record_keeps_the_friction_step_of_a_calibrated_joint() -> None:
    """hdforce's baseline from a free-space record (config a, joint1 told a hysteresis
    element, i.e. calibrated): joint1's column keeps a 0.2 N·m Coulomb flip at its reference's
    reversals through the 1.5 Hz filter when ``baseline_friction_step`` is set; joint2,
    on the data sheet, keeps its raw column either way."""
    from hdforce.config import Config, load_config
    from hdforce.evaluation import RunRecord
    from hdforce.nodes.graph import baseline_from_record

    told = {"nominal": {"joint1": {"harmonic_drive": {"hysteresis": {"torque": 0.5,
                                                                     "stiffness": 5e4}}}}}
    cfg = load_config("config/config_a.yaml").with_overrides(told)
    t = np.arange(0.0, 20.0 + 5e-4, 1e-3)
    shape = coulomb_step_shapes(cfg, t, ["joint1"])["joint1"]
    smooth = 3.0 + 5.0 * np.sin(t)
    ripple = 0.3 * np.sin(2 * np.pi * 5.73 * t)
    tau_hat = np.column_stack([smooth + 0.2 * shape + ripple, smooth + ripple])
    zeros = np.zeros_like(tau_hat)
    rec = RunRecord(names=cfg.joint_names, time=t, link_angle=zeros, joint_torque=zeros,
                    constraint_force=np.zeros(t.size), tau_hat=tau_hat, motor_torque=zeros)
    def told_step(keep: bool) -> Config:
        return cfg.with_overrides({"controller": {"estimator": {"baseline_friction_step": keep}}})

    plain = baseline_from_record(told_step(False), rec, "k")
    kept = baseline_from_record(told_step(True), rec, "k")
    inner = (t >= 2.0) & (t <= 19.0)
    truth = smooth + 0.2 * shape
    err_kept = np.abs(kept.torque[inner, 0] - truth[inner]).max()
    err_plain = np.abs(plain.torque[inner, 0] - truth[inner]).max()
    print(f"joint1 around its reversals: max error {err_kept:.4f} N·m kept, "
          f"{err_plain:.4f} N·m smeared")
    assert err_kept < 0.04 < 0.12 < err_plain
    assert np.array_equal(kept.torque[:, 1], tau_hat[:, 1])
    assert np.array_equal(plain.torque[:, 1], tau_hat[:, 1])
