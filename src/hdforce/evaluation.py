"""Metrics and figures of a run, from its recorded streams (plain numpy + matplotlib).

The streams are the simulator's ground truth (evaluation only: no controller ever reads it)
and each module's telemetry, aligned by stamp. :func:`compute_metrics` gives the numbers of
``metrics.json``; :func:`plot_run` draws figures like the paper's Figs. 5-10.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hdforce.config import Config
from hdforce.reference import TaskReference

FloatArray = NDArray[np.float64]


@dataclass
class RunRecord:
    """Time series of one run, aligned on the sample stamps.

    Attributes
    ----------
    names : tuple of str
        Joint names.
    time : (k,) array
        Stamps (s) of the samples with ground truth.
    link_angle, joint_torque : (k, n) arrays
        True module angles (rad) and true transmitted torques (N·m).
    constraint_force : (k,) array
        True constraint force f (N).
    tau_hat : (k, n) array
        Each module's torque estimate for the same stamp (NaN where none came).
    motor_torque : (k, n) array
        Applied motor torques (N·m, motor side).
    telemetry : dict name -> (k, n_fields) array, optional
        Raw telemetry per joint (NaN rows where missing).
    link_velocity : (k, n) array, optional
        True module velocities (rad/s).
    drive_parts : (k, n, 6) array, optional
        The simulator's drive breakdown per joint (``hdforce.ros_common.DRIVE_PARTS``):
        spring, hysteresis and damping torque (N·m), kinematic error (rad), true motor and
        link angle (rad).
    """

    names: tuple[str, ...]
    time: FloatArray
    link_angle: FloatArray
    joint_torque: FloatArray
    constraint_force: FloatArray
    tau_hat: FloatArray
    motor_torque: FloatArray
    telemetry: dict[str, FloatArray] = field(default_factory=dict)
    telemetry_fields: tuple[str, ...] = ()
    link_velocity: FloatArray | None = None
    drive_parts: FloatArray | None = None


def _stats(x: FloatArray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"max": math.nan, "rms": math.nan}
    return {"max": float(np.max(np.abs(x))), "rms": float(np.sqrt(np.mean(x * x)))}


def reference_series(config: Config, time: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(q_d (k, n), f_d (k,)) of the configuration's task at ``time``."""
    ref = TaskReference(config)
    qd = np.zeros((time.size, len(config.joint_names)))
    fd = np.zeros(time.size)
    for k, t in enumerate(time):
        p = ref.at(float(t))
        qd[k] = p.q_d
        fd[k] = p.f_d if config.constraint.active else 0.0
    return qd, fd


def compute_metrics(config: Config, record: RunRecord, window: tuple[float, float],
                    loop: Mapping[str, Any],
                    faults: Sequence[Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """The ``metrics.json`` content of a run.

    Parameters
    ----------
    config : Config
    record : RunRecord
    window : (t0, t1)
        Evaluation window (s).
    loop : mapping
        ``mode``, ``processes``, ``cycles``, ``real_time_factor``, ``missed_commands`` and any
        other loop figures, copied as given.
    faults : sequence of mappings, optional
        The run's faults (``what``, ``node``, ``t`` in simulation s, ``response``), copied as
        given into ``faults`` (an empty list when none).
    """
    t = record.time
    sel = (t >= window[0]) & (t <= window[1])
    qd, fd = reference_series(config, t)
    pos_err = record.link_angle - qd
    tau_err = record.tau_hat - record.joint_torque
    metrics: dict[str, Any] = {
        "config": config.name,
        "config_path": config.path,
        "law": config.controller.law,
        "duration_s": float(t[-1]) if t.size else 0.0,
        "window_s": [float(window[0]), float(window[1])],
        "samples_in_window": int(np.count_nonzero(sel)),
    }
    if config.constraint.active:
        metrics["force_error_n"] = _stats((record.constraint_force - fd)[sel])
    else:
        metrics["force_error_n"] = {"max": math.nan, "rms": math.nan}
    metrics["position_error_rad"] = {
        j: _stats(pos_err[sel, i]) for i, j in enumerate(record.names)}
    te: dict[str, Any] = {}
    for i, j in enumerate(record.names):
        s = _stats(tau_err[sel, i])
        peak = float(np.max(np.abs(record.joint_torque[sel, i]))) if np.any(sel) else math.nan
        s["peak_true_torque"] = peak
        s["rms_percent_of_peak"] = 100.0 * s["rms"] / peak if peak > 0 else math.nan
        te[j] = s
    metrics["torque_estimate_error_nm"] = te
    causes = torque_error_causes(config, record)
    if causes is not None:
        metrics["torque_estimate_causes"] = {
            j: {name: _percent(_stats(part[sel, i]), te[j]["peak_true_torque"])
                for name, part in causes.items()}
            for i, j in enumerate(record.names)}
    metrics["velocity_estimate_error_rad_s"] = _velocity_errors(record, sel)
    metrics["loop"] = dict(loop)
    metrics["faults"] = [dict(f) for f in faults or []]
    return metrics


def _percent(stats: dict[str, float], peak: float) -> dict[str, float]:
    out = dict(stats)
    out["rms_percent_of_peak"] = 100.0 * stats["rms"] / peak if peak > 0 else math.nan
    return out


def _velocity_errors(record: RunRecord, sel: NDArray[np.bool_]) -> dict[str, Any]:
    """Per joint: the link velocity the module used (telemetry ``qdot_hat``) minus the true
    one (rad/s), where both were recorded."""
    out: dict[str, Any] = {}
    if record.link_velocity is None or "qdot_hat" not in record.telemetry_fields:
        return out
    col = record.telemetry_fields.index("qdot_hat")
    for i, j in enumerate(record.names):
        tele = record.telemetry.get(j)
        if tele is None:
            continue
        out[j] = _stats((tele[:, col] - record.link_velocity[:, i])[sel])
    return out


#: The causes :func:`torque_error_causes` splits the torque-estimate error into.
TORQUE_ERROR_CAUSES: tuple[str, ...] = ("encoders", "kinematic_error", "compliance_model",
                                        "hysteresis", "damping")


def torque_error_causes(config: Config, record: RunRecord) -> dict[str, FloatArray] | None:
    """The torque-estimate error τ̂ - τ split into its causes, (k, n) each (N·m).

    With f̂ the controllers' whole estimator (``config.nominal``, including a calibrated
    kinematic error ke_c and hysteresis element) run on the *true* angles, g its spring alone
    (eq. 14) as a function of a deflection, the true deflection ``δ = θ_m/N + ke - q``, the
    plant's spring torque τ_s, hysteresis torque z and damping torque τ_d
    (τ = τ_s + z + τ_d):

    * ``encoders``: τ̂ - f̂(true angles) (quantization and noise);
    * ``kinematic_error``: g(θ_m/N + ke_c - q) - g(δ) (the kinematic error the estimator
      does not know: all of it without a calibration);
    * ``compliance_model``: g(δ) - τ_s (the told law vs the drive's spring);
    * ``hysteresis``: ẑ - z, ẑ = f̂ - g(θ_m/N + ke_c - q) the estimator's hysteresis element
      (0 without a calibration); ``damping``: -τ_d.

    They add up to τ̂ - τ exactly (in ``estimator.wave_generator_torque: command`` mode f̂ is
    evaluated with a zero command, so ``encoders`` then also holds the command's share). None
    when the record holds no drive breakdown.
    """
    parts = record.drive_parts
    if parts is None:
        return None
    from dataclasses import replace

    from hdforce.config import HysteresisParams
    from hdforce.estimator import TorqueEstimator

    k, n = record.tau_hat.shape
    period = float(np.median(np.diff(record.time))) if k > 1 else \
        config.simulation.control_period
    out = {name: np.full((k, n), math.nan) for name in TORQUE_ERROR_CAUSES}
    for i, j in enumerate(record.names):
        mod = config.nominal.module(j)
        full = TorqueEstimator(mod, config.controller.estimator, period)
        spring_only = replace(mod, harmonic_drive=replace(
            mod.harmonic_drive, kinematic_error=(), hysteresis=HysteresisParams()))
        g = TorqueEstimator(spring_only, config.controller.estimator)
        for r in range(k):
            spring, hys, damp, ke, theta, q = parts[r, i]
            if not (math.isfinite(theta) and math.isfinite(q)):
                continue
            at_true = full.estimate(theta, q, 0.0).tau           # f̂(true angles)
            told = g.estimate(theta, q - full.kinematic_error(theta), 0.0).tau
            true_spring = g.estimate(theta, q - ke, 0.0).tau     # g(δ)
            out["encoders"][r, i] = record.tau_hat[r, i] - at_true
            out["kinematic_error"][r, i] = told - true_spring
            out["compliance_model"][r, i] = true_spring - spring
            out["hysteresis"][r, i] = (at_true - told) - hys
            out["damping"][r, i] = -damp
    return out


def _per_joint_figure(plt: Any, record: RunRecord, title: str, ylabel: str,
                      curves: list[tuple[FloatArray, str, str]], path: Path) -> Path:
    """One subplot per joint; ``curves`` are (values (k, n), matplotlib style, label)."""
    n = len(record.names)
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.5 * n), sharex=True, squeeze=False)
    for i, j in enumerate(record.names):
        ax = axes[i, 0]
        for values, style, label in curves:
            ax.plot(record.time, values[:, i], style, lw=0.9, label=label or None)
        ax.set_ylabel(f"{j} {ylabel}")
        if any(label for _, _, label in curves):
            ax.legend(loc="upper right", fontsize=8)
        ax.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_run(config: Config, record: RunRecord, out_dir: Path, prefix: str = "") -> list[Path]:
    """Figures like the paper's: position tracking, position error, force tracking and error,
    torque estimate. Returns the PNG paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    t = record.time
    qd, fd = reference_series(config, t)
    paths = [
        _per_joint_figure(plt, record, f"{config.name}: position tracking", "angle (rad)",
                          [(qd, "r--", "desired"), (record.link_angle, "b-", "actual")],
                          out_dir / f"{prefix}position_tracking.png"),
        _per_joint_figure(plt, record, f"{config.name}: position tracking error",
                          "error (mrad)", [(1e3 * (record.link_angle - qd), "b-", "")],
                          out_dir / f"{prefix}position_error.png"),
    ]
    if config.constraint.active:
        fig, axes = plt.subplots(2, 1, figsize=(8, 5.2), sharex=True)
        axes[0].plot(t, fd, "r--", label="desired f_d")
        axes[0].plot(t, record.constraint_force, "b-", lw=0.9, label="actual f")
        axes[0].set_ylabel("force (N)")
        axes[0].legend(loc="upper right", fontsize=8)
        axes[0].grid(True, alpha=0.3)
        axes[1].plot(t, record.constraint_force - fd, "b-", lw=0.9)
        axes[1].set_ylabel("force error (N)")
        axes[1].set_xlabel("time (s)")
        axes[1].grid(True, alpha=0.3)
        late = t >= min(5.0, t[-1]) if t.size else t
        if np.any(late):
            err = np.abs(record.constraint_force[late] - fd[late])
            lim = float(np.nanmax(err)) if np.any(np.isfinite(err)) else 1.0
            axes[1].set_ylim(-1.5 * lim - 1e-6, 1.5 * lim + 1e-6)
            axes[1].set_title("error (y axis scaled to t >= 5 s)", fontsize=8)
        fig.suptitle(f"{config.name}: force tracking")
        fig.tight_layout()
        p = out_dir / f"{prefix}force_tracking.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    paths.append(_per_joint_figure(
        plt, record, f"{config.name}: joint torque estimate", "torque (N·m)",
        [(record.joint_torque, "r--", "true"), (record.tau_hat, "b-", "estimated (eq. 14)")],
        out_dir / f"{prefix}torque_estimate.png"))
    return paths


def plot_latency(loop: Mapping[str, Any], out_dir: Path, prefix: str = "") -> list[Path]:
    """The command-latency histogram of a real-time run (``loop.latency_histogram``: bin edges
    in µs and counts, from the bridge); no figure for a lockstep run or without a histogram.
    Returns the PNG paths written (0 or 1)."""
    hist = loop.get("latency_histogram")
    if loop.get("mode") != "realtime" or not isinstance(hist, Mapping):
        return []
    edges = np.asarray(hist.get("edges_us", []), dtype=float)
    counts = np.asarray(hist.get("counts", []), dtype=float)
    if edges.size != counts.size + 1 or counts.size == 0:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.stairs(counts, edges, fill=True, alpha=0.7)
    ax.set_xscale("log")
    ax.set_xlabel("command latency: arrival at the bridge minus sample publication (µs)")
    ax.set_ylabel("commands")
    lat = loop.get("latency_us", {})
    ax.set_title(f"p50 {lat.get('p50', math.nan):.0f} µs, p99 {lat.get('p99', math.nan):.0f} µs, "
                 f"max {lat.get('max', math.nan):.0f} µs; late {loop.get('late_commands', 0)}")
    ax.grid(True, alpha=0.3, which="both")
    path = out_dir / f"{prefix}command_latency.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
