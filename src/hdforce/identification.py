"""Self-calibration: one module identifies its own harmonic drive from its own data.

A module knows its two encoders (motor angle θ_m before the gear, link angle q), the motor
torque it commanded (τ_m, motor side) and its nominal rotor inertia J_m. From these alone, so
that identification stays decentralized and works on data recorded from a real robot, this
module fits the drive model the torque estimator uses (:mod:`hdforce.estimator`).

Method
------
Offline, the signals are smoothed and differentiated without phase lag (Savitzky-Golay,
``window`` samples, cubic): ω_m = θ̇_m, α_m = θ̈_m. The rotor's balance (the simulator's and a
real motor's; project signs, :mod:`hdforce.harmonic_drive`)::

    J_m α_m = τ_m - τ (1/N + ke'(θ_m)) - b_m ω_m - (c_m + μ |τ| / N) tanh(ω_m / (N s))

gives the transmitted joint torque τ (link side) in closed form,
``τ = R / (1/N + ke' + μ sign(R) tanh(·)/N)`` with ``R = τ_m - J_m α_m - b_m ω_m - c_m tanh(·)``.
The term ``τ ke'`` is the kinematic error's virtual work (the gear ratio ripples with θ_m).
The deflection the drive carries τ with is::

    δ = θ_m / N + ke(θ_m) - q,      ke(θ) = Σ_h c_h cos(hθ) + s_h sin(hθ)      (rad, link side)

and the drive splits τ into the paper's spring (eq. 13), a Dahl hysteresis element z in
parallel and structural damping::

    τ = τ_spring(δ; K_fo, C_f, K_go, C_g) + z + c_t δ̇,
    ż = σ_h (δ̇ - |δ̇| z / τ_h)                       (integrated exactly per sample)

The residual is taken in deflection space, where eq. 13 is closed form:
``r = δ - δ_law(τ - z - c_t δ̇)`` (scaled by the nominal K_fo, so in N·m). z goes through the
same Savitzky-Golay smoothing as τ and δ before it is compared with them: the element follows
the drive's vibration with minor loops that the smoothed signals do not carry (compared
unsmoothed, the fit took them for a softer, smaller element; docs/calibration.md).
``scipy.optimize.least_squares`` fits the parameters of :data:`PARAMETERS`; K_go and C_g are
held at their nominal values (over the torques a free-space excitation reaches, the wave
generator's softening cannot be told from the flexspline's K_fo and C_f). Standard errors come
from the Gauss-Newton covariance ``s² (JᵀJ)⁻¹``; ``s`` is the residual's rms.

Identifiability. A parameter whose standard error exceeds ``relative_se_limit`` of its value
(or, for the kinematic-error harmonics, whose amplitude is below ``ke_significance`` standard
errors) is *not identified*: it is reported by name with its standard error
(:attr:`DriveFit.not_identified`), held at its nominal value (C_f, rotor friction) or left out
(a kinematic-error harmonic, hysteresis, damping), and the fit is repeated without it. A
parameter the fit left on a bound goes first; each refit also restarts from the first guesses
and keeps the lower residual (a bad minimum of one pass is not inherited). K_fo
is required: when it is not identified, or when the deflection spans less than
``MIN_DEFLECTION_COUNTS`` link-encoder counts, :class:`IdentificationError` is raised. The
kinematic error is fitted only over at least ``MIN_WAVE_GENERATOR_TURNS`` revolutions. C_f
is fitted only where it can show: eq. 9's softening at the data sheet's C_f must bend the
deflection over the excitation's torques (1st to 99th percentile of N (τ_m - J_m α_m)) by at
least ``MIN_BEND_COUNTS`` link-encoder counts, ``|τ/K_fo - arctan(C_f τ)/(C_f K_fo)|``. Below
that its standard error can be small and its value still far off, because other model errors
take the shape of a slight curvature (a small-torque joint came out at 11 times the plant's
C_f); a C_f that bends the deflection by less than a few counts over these torques also does
not matter over them. It is then held at the data sheet's value and reported.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.signal import butter, savgol_filter, sosfiltfilt

from hdforce.config import EstimatorParams, ModuleParams
from hdforce.errors import HdforceError
from hdforce.estimator import HysteresisInput
from hdforce.harmonic_drive import deflection_array

FloatArray = NDArray[np.float64]

#: Smallest deflection span (rad) and number of link-encoder counts over which K_fo is fitted.
MIN_DEFLECTION_SPAN = 1e-5
MIN_DEFLECTION_COUNTS = 50

#: Fewest wave-generator revolutions over which a kinematic error is fitted.
MIN_WAVE_GENERATOR_TURNS = 3.0

#: Fewest link-encoder counts by which eq. 9's softening, at the data sheet's C_f, must bend
#: the deflection over the excitation's torques for C_f to be fitted (else it is held).
MIN_BEND_COUNTS = 5.0

#: Largest Dahl stroke exponent summed in one vectorized block (keeps exp() finite).
_BLOCK_EXPONENT = 500.0


class IdentificationError(HdforceError):
    """The data cannot identify the drive (too short, too weak an excitation, bad shapes)."""


@dataclass(frozen=True)
class ModuleRecording:
    """One module's own data, sampled at a constant period.

    Attributes
    ----------
    joint : str
    time : (k,) array
        Sample stamps (s), uniformly spaced.
    motor_angle, link_angle : (k,) arrays
        Encoder angles θ_m (rad, before the gear) and q (rad).
    motor_torque : (k,) array
        The motor torque applied from sample j to sample j+1 (N·m, motor side): the module's
        command answering sample j, saturated at the motor's limit.
    """

    joint: str
    time: FloatArray
    motor_angle: FloatArray
    link_angle: FloatArray
    motor_torque: FloatArray

    def __post_init__(self) -> None:
        shapes = {a.shape for a in (self.time, self.motor_angle, self.link_angle,
                                    self.motor_torque)}
        if len(shapes) != 1 or self.time.ndim != 1:
            raise IdentificationError(
                f"{self.joint}: time {self.time.shape}, motor angle {self.motor_angle.shape}, "
                f"link angle {self.link_angle.shape} and motor torque "
                f"{self.motor_torque.shape} must be equal 1-D arrays")
        if self.time.size < 2:
            raise IdentificationError(f"{self.joint}: {self.time.size} samples are too few")
        for name in ("time", "motor_angle", "link_angle", "motor_torque"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise IdentificationError(f"{self.joint}: {name} holds NaN or infinite values")
        dt = np.diff(self.time)
        if not (np.all(dt > 0) and np.ptp(dt) <= 1e-6 * float(np.mean(dt)) + 1e-12):
            raise IdentificationError(f"{self.joint}: the samples are not uniformly spaced "
                                      f"(periods {dt.min():.6g} to {dt.max():.6g} s); a gap "
                                      f"in the recording cannot be fitted across")

    @property
    def period(self) -> float:
        """Sample period (s)."""
        return float((self.time[-1] - self.time[0]) / (self.time.size - 1))


@dataclass(frozen=True)
class IdentificationOptions:
    """How to fit.

    Attributes
    ----------
    window : int
        Savitzky-Golay window (samples, odd) of the smoothing and the derivatives.
    trim : int
        Samples dropped at each end (filter edges, the start transient).
    harmonics : tuple of int
        Kinematic-error harmonics fitted (multiples of the wave-generator revolution).
    hysteresis, damping : bool
        Fit the Dahl element / the structural damping (off by default: the estimator has no
        deflection rate of its own to apply it with).
    relative_se_limit : float
        A parameter whose standard error exceeds this fraction of its value is not identified.
    ke_significance : float
        A kinematic-error harmonic is identified when its amplitude exceeds this many
        standard errors.
    element_input : EstimatorParams
        The torque estimator's settings that make the hysteresis element's input
        (:class:`hdforce.estimator.HysteresisInput`). With ``deflection_lowpass`` the fit
        drives the element with that same input, and identifies the effective element behind
        the filter. With ``link_tracker``, whose input is meant to be the true deflection, the
        fit drives it with the best estimate of the true deflection the recording gives:
        ``θ_m/N - q`` with q through a zero-phase low-pass at ``element_fit_hz``
        (non-causal: offline), and identifies the physical element. Fitted on the tracker's
        own input instead, the free link's vibration (which a 20 Hz tracker leaves out) came
        out as a soft element (1.2-1.7 N·m / 5·10³ N·m/rad against the plant's 0.8 / 5·10⁴;
        docs/calibration.md).
    element_fit_hz : float
        The zero-phase low-pass's cutoff (Hz), ``link_tracker`` only.
    """

    window: int = 31
    trim: int = 200
    harmonics: tuple[int, ...] = (1, 2)
    hysteresis: bool = True
    damping: bool = False
    relative_se_limit: float = 0.2
    ke_significance: float = 5.0
    element_input: EstimatorParams = field(default_factory=EstimatorParams)
    element_fit_hz: float = 50.0


@dataclass(frozen=True)
class DriveFit:
    """The identified drive of one module.

    Attributes
    ----------
    joint : str
    values, std_errors : dict name -> float
        Estimates and standard errors of the identified parameters (K_fo in N·m/rad, C_f in
        1/(N·m), ``ke_cos_h``/``ke_sin_h`` in rad, rotor friction ``motor_viscous`` in
        N·m·s/rad and ``motor_coulomb`` in N·m (motor side), ``drive_load`` dimensionless,
        ``hysteresis_torque`` in N·m, ``hysteresis_stiffness`` in N·m/rad, ``damping`` in
        N·m·s/rad).
    held : dict name -> float
        Parameters held at their nominal values (K_go, C_g, and any not identified).
    not_identified : dict name -> str
        Parameters the excitation could not identify: ``"value ± standard error"``.
    residual_rms : float
        RMS of the fit residual, as a torque (N·m; the deflection residual times K_fo).
    torque_rms : float
        RMS of the transmitted torque over the fitted samples (N·m), for scale.
    samples : int
    """

    joint: str
    values: dict[str, float]
    std_errors: dict[str, float]
    held: dict[str, float]
    not_identified: dict[str, str]
    residual_rms: float
    torque_rms: float
    samples: int

    def value(self, name: str) -> float:
        """The identified value, else the held one, else 0 (a left-out effect)."""
        if name in self.values:
            return self.values[name]
        return self.held.get(name, 0.0)

    def kinematic_error_harmonics(self) -> list[dict[str, float]]:
        """The identified harmonics in the configuration's form ``a sin(hθ + p)``."""
        out = []
        for name in sorted(self.values):
            if not name.startswith("ke_sin_"):
                continue
            h = int(name.rsplit("_", 1)[1])
            s = self.values[name]
            c = self.values[f"ke_cos_{h}"]
            out.append({"order": h, "amplitude": math.hypot(c, s),
                        "phase": math.atan2(c, s)})
        return out

    def kinematic_error(self, theta_m: FloatArray) -> FloatArray:
        """The fitted kinematic error (rad, link side) at wave-generator angles ``theta_m``."""
        out = np.zeros_like(np.asarray(theta_m, dtype=float))
        for hm in self.kinematic_error_harmonics():
            out += hm["amplitude"] * np.sin(hm["order"] * theta_m + hm["phase"])
        return out

    def nominal_section(self) -> dict[str, Any]:
        """The fit as a configuration's ``nominal.<joint>`` entry."""
        hd: dict[str, Any] = {"K_fo": self.value("K_fo"), "C_f": self.value("C_f"),
                              "K_go": self.value("K_go"), "C_g": self.value("C_g")}
        ke = self.kinematic_error_harmonics()
        if ke:
            hd["kinematic_error"] = ke
        if "hysteresis_torque" in self.values:
            hd["hysteresis"] = {"torque": self.values["hysteresis_torque"],
                                "stiffness": self.values["hysteresis_stiffness"]}
        if "drive_load" in self.values:
            hd["load_friction"] = self.values["drive_load"]
        return {"harmonic_drive": hd,
                "friction": {"motor_viscous": self.value("motor_viscous"),
                             "motor_coulomb": self.value("motor_coulomb")}}


# --------------------------------------------------------------------------------------------
# The model pieces (vectorized)


def dahl_response(delta: FloatArray, torque: float, stiffness: float,
                  z0: float = 0.0) -> FloatArray:
    """The Dahl element's torque (N·m) along a deflection path ``delta`` (rad), exactly.

    ``ż = σ (δ̇ - |δ̇| z / τ_h)`` over a straight step Δ gives
    ``z⁺ = s τ_h + (z - s τ_h) exp(-σ |Δ| / τ_h)``, s = sign Δ: stable for any step, so a
    recorded path can be replayed at its own sampling. Vectorized in blocks of bounded stroke.
    """
    d = np.asarray(delta, dtype=float)
    z = np.empty_like(d)
    if d.size == 0:
        return z
    z[0] = z0
    if d.size == 1:
        return z
    step = np.diff(d)
    c = stiffness / torque
    a_log = -c * np.abs(step)                  # log of the per-step decay
    b = np.sign(step) * torque                 # the target of each step
    # z_k = e^{A_k} (z_0 + Σ_{j<=k} b_j (1 - e^{a_j}) e^{-A_j}),  A_k = Σ_{i<=k} a_i
    A = np.cumsum(a_log)
    start = 0
    zs = z0
    n = step.size
    while start < n:
        base = A[start - 1] if start > 0 else 0.0
        # the block holds the steps whose accumulated exponent stays within the bound
        end = int(np.searchsorted(-(A - base), _BLOCK_EXPONENT, side="right"))
        if end <= start:
            # one step longer than the bound: its decay is total
            zs = float(b[start] * (-math.expm1(a_log[start])) + math.exp(a_log[start]) * zs)
            z[start + 1] = zs
            start += 1
            continue
        Ab = A[start:end] - base
        terms = b[start:end] * (-np.expm1(a_log[start:end])) * np.exp(-Ab)
        z[start + 1:end + 1] = np.exp(Ab) * (zs + np.cumsum(terms))
        zs = float(z[end])
        start = end
    return z


@dataclass
class _Signals:
    """The preprocessed samples of one module (after trimming)."""

    theta: FloatArray      # θ_m (rad)
    delta_meas: FloatArray   # θ_m/N - q (rad)
    delta_smooth: FloatArray  # the same, smoothed (hysteresis input)
    delta_rate: FloatArray   # its derivative (rad/s)
    omega: FloatArray      # ω_m (rad/s)
    alpha: FloatArray      # α_m (rad/s²)
    torque_cmd: FloatArray  # τ_m acting around each sample (N·m, motor side)
    smooth_sign: FloatArray  # tanh(ω_m / (N s))
    starts: tuple[int, ...] = (0,)  # first index of each recorded segment

    @staticmethod
    def join(parts: list[_Signals]) -> _Signals:
        """The segments one after the other (the hysteresis restarts at each)."""
        starts = tuple(int(x) for x in np.cumsum([0] + [p.theta.size for p in parts[:-1]]))
        cat = {name: np.concatenate([getattr(p, name) for p in parts])
               for name in ("theta", "delta_meas", "delta_smooth", "delta_rate", "omega",
                            "alpha", "torque_cmd", "smooth_sign")}
        return _Signals(**cat, starts=starts)

    def segments(self) -> list[slice]:
        ends = (*self.starts[1:], self.theta.size)
        return [slice(a, b) for a, b in zip(self.starts, ends, strict=True)]


def _signals(recs: ModuleRecording | Sequence[ModuleRecording], module: ModuleParams,
             opts: IdentificationOptions) -> _Signals:
    """The preprocessed samples of one or more gap-free segments of one module."""
    parts = [recs] if isinstance(recs, ModuleRecording) else list(recs)
    if not parts:
        raise IdentificationError(f"{module.name}: no recording to identify from")
    w = opts.window
    if w < 5 or w % 2 == 0:
        raise IdentificationError(f"{parts[0].joint}: window must be odd and >= 5, got {w}")
    need = 2 * opts.trim + 20 * w
    # segments too short for the filters' edges are skipped (a recorder's gaps)
    usable = [r for r in parts if r.time.size >= 2 * opts.trim + 4 * w]
    total = sum(r.time.size for r in usable)
    if total < need:
        raise IdentificationError(f"{parts[0].joint}: {total} usable samples are too few to "
                                  f"identify the drive (need at least {need})")
    return _Signals.join([_segment_signals(r, module, opts) for r in usable])


def _segment_signals(rec: ModuleRecording, module: ModuleParams, opts: IdentificationOptions
                     ) -> _Signals:
    w = opts.window
    T = rec.period
    N = module.gear_ratio
    th = rec.motor_angle
    dm = th / N - rec.link_angle
    omega = savgol_filter(th, w, 3, deriv=1, delta=T)
    alpha = savgol_filter(th, w, 3, deriv=2, delta=T)
    d_r = savgol_filter(dm, w, 3, deriv=1, delta=T)
    tm = rec.motor_torque
    # the torque acting around sample k: the mean of the periods before and after it,
    # smoothed like the angles (the fit compares smoothed signals: the model holds for the
    # drive's slow motion, not for the minor loops of its vibration)
    around = savgol_filter(np.concatenate([[tm[0]], 0.5 * (tm[:-1] + tm[1:])]), w, 3)
    # the hysteresis element's input: the estimator's low-passed deflection, or the true
    # deflection's best offline estimate for the link tracker (IdentificationOptions)
    if opts.element_input.hysteresis_input == "link_tracker":
        if not 0.0 < opts.element_fit_hz < 0.5 / T:
            raise IdentificationError(f"{rec.joint}: element_fit_hz {opts.element_fit_hz:g} Hz "
                                      f"is not below the samples' Nyquist frequency "
                                      f"({0.5 / T:g} Hz)")
        sos = butter(2, opts.element_fit_hz, fs=1.0 / T, output="sos")
        d_h = th / N - sosfiltfilt(sos, rec.link_angle)
    else:
        d_h = HysteresisInput(opts.element_input, N, T).series(th, rec.link_angle)
    dm = savgol_filter(dm, w, 3)
    sel = slice(opts.trim, th.size - opts.trim)
    scale = N * module.friction.coulomb_velocity_scale
    return _Signals(theta=th[sel], delta_meas=dm[sel], delta_smooth=d_h[sel],
                    delta_rate=d_r[sel], omega=omega[sel], alpha=alpha[sel],
                    torque_cmd=around[sel], smooth_sign=np.tanh(omega[sel] / scale))


class _Model:
    """The residual of one module's drive model over free parameters ``names``."""

    def __init__(self, sig: _Signals, module: ModuleParams, names: list[str],
                 fixed: dict[str, float], harmonics: tuple[int, ...], window: int) -> None:
        self.sig = sig
        self.window = window
        self.N = module.gear_ratio
        self.J = module.rotor_inertia
        self.names = names
        self.fixed = fixed
        self.harmonics = harmonics
        self.k_ref = module.harmonic_drive.K_fo
        self.cos = {h: np.cos(h * sig.theta) for h in harmonics}
        self.sin = {h: np.sin(h * sig.theta) for h in harmonics}

    def params(self, x: FloatArray) -> dict[str, float]:
        p = dict(self.fixed)
        p.update(zip(self.names, (float(v) for v in x), strict=True))
        return p

    def torque(self, p: Mapping[str, float]) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(δ, transmitted torque τ, hysteresis torque z) for parameters ``p``."""
        s = self.sig
        N = self.N
        ke = np.zeros_like(s.theta)
        dke = np.zeros_like(s.theta)
        for h in self.harmonics:
            c = p.get(f"ke_cos_{h}", 0.0)
            si = p.get(f"ke_sin_{h}", 0.0)
            if c or si:
                ke += c * self.cos[h] + si * self.sin[h]
                dke += h * (si * self.cos[h] - c * self.sin[h])
        R = (s.torque_cmd - self.J * s.alpha - p["motor_viscous"] * s.omega
             - p["motor_coulomb"] * s.smooth_sign)
        tau = R / (1.0 / N + dke + p.get("drive_load", 0.0) * np.sign(R) * s.smooth_sign / N)
        if p.get("hysteresis_torque", 0.0) > 0.0:
            x = s.delta_smooth + ke
            z = np.empty_like(x)
            for seg in s.segments():
                # smoothed like the torque and the deflection it is compared with: the
                # element follows the drive's vibration (its minor loops), which the
                # smoothed signals do not carry
                z[seg] = savgol_filter(dahl_response(x[seg], p["hysteresis_torque"],
                                                     abs(p["hysteresis_stiffness"])),
                                       self.window, 3)
        else:
            z = np.zeros_like(tau)
        delta = s.delta_meas + ke
        return delta, tau, z

    def residual(self, x: FloatArray) -> FloatArray:
        p = self.params(x)
        delta, tau, z = self.torque(p)
        tau_s = tau - z
        if "damping" in p:
            tau_s = tau_s - p["damping"] * (self.sig.delta_rate + self._dke_rate(p))
        r: FloatArray = (delta - deflection_array(tau_s, p["K_fo"], p["C_f"], p["K_go"],
                                                  p["C_g"], self.N)) * self.k_ref
        return r

    def _dke_rate(self, p: Mapping[str, float]) -> FloatArray:
        s = self.sig
        out = np.zeros_like(s.theta)
        for h in self.harmonics:
            c = p.get(f"ke_cos_{h}", 0.0)
            si = p.get(f"ke_sin_{h}", 0.0)
            out += h * (si * self.cos[h] - c * self.sin[h])
        return out * s.omega


#: Every parameter the fit can free, with the scale of its search.
PARAMETERS: tuple[str, ...] = ("K_fo", "C_f", "motor_viscous", "motor_coulomb", "drive_load",
                               "hysteresis_torque", "hysteresis_stiffness", "damping")


def _initial(module: ModuleParams, opts: IdentificationOptions) -> dict[str, float]:
    hd = module.harmonic_drive
    fr = module.friction
    x: dict[str, float] = {"K_fo": hd.K_fo, "C_f": hd.C_f,
                           "motor_viscous": max(fr.motor_viscous, 1e-6),
                           "motor_coulomb": max(fr.motor_coulomb, 1e-4), "drive_load": 0.005}
    for h in opts.harmonics:
        x[f"ke_cos_{h}"] = 0.0
        x[f"ke_sin_{h}"] = 0.0
    if opts.hysteresis:
        x["hysteresis_torque"] = 0.5
        x["hysteresis_stiffness"] = 5.0 * hd.K_fo
    if opts.damping:
        x["damping"] = 0.0
    return x


def _scales(module: ModuleParams, names: list[str]) -> FloatArray:
    hd = module.harmonic_drive
    table = {"K_fo": hd.K_fo, "C_f": hd.C_f, "motor_viscous": 1e-5, "motor_coulomb": 1e-3,
             "drive_load": 1e-2, "hysteresis_torque": 1.0, "hysteresis_stiffness": 5 * hd.K_fo,
             "damping": 1.0}
    return np.array([table.get(n, 1e-4) for n in names])


#: Physical bounds of the free parameters (unlisted: unbounded), in their own units.
_BOUNDS: dict[str, tuple[float, float]] = {
    "K_fo": (0.0, np.inf), "C_f": (0.0, np.inf), "motor_viscous": (0.0, np.inf),
    "motor_coulomb": (0.0, np.inf), "drive_load": (0.0, 0.5),
    "hysteresis_torque": (1e-3, np.inf), "hysteresis_stiffness": (1.0, np.inf),
    "damping": (0.0, np.inf)}


def _solve(model: _Model, x0: dict[str, float], scales: FloatArray
           ) -> tuple[dict[str, float], dict[str, float], float]:
    names = model.names
    lo = np.array([_BOUNDS.get(n, (-np.inf, np.inf))[0] for n in names]) / scales
    hi = np.array([_BOUNDS.get(n, (-np.inf, np.inf))[1] for n in names]) / scales
    x_init = np.clip(np.array([x0[n] for n in names]) / scales, lo, hi)

    def fun(xs: FloatArray) -> FloatArray:
        return model.residual(xs * scales)

    sol = least_squares(fun, x_init, bounds=(lo, hi), method="trf", x_scale=1.0, max_nfev=200)
    dof = max(1, sol.fun.size - len(names))
    s2 = float(sol.fun @ sol.fun) / dof
    est = sol.x * scales
    se = parameter_std_errors(np.asarray(sol.jac, dtype=float), s2) * scales
    return (dict(zip(names, (float(v) for v in est), strict=True)),
            dict(zip(names, (float(v) for v in se), strict=True)), math.sqrt(s2))


def parameter_std_errors(jac: FloatArray, s2: float, rcond: float = 1e-9) -> FloatArray:
    """Standard errors sqrt(diag(s² (JᵀJ)⁻¹)) of a least-squares fit, from the SVD of J.

    A parameter that moves along a direction the data do not see (a singular value below
    ``rcond`` times the largest, or a zero column) gets an infinite standard error, never 0.
    """
    if jac.size == 0 or not np.all(np.isfinite(jac)):
        return np.full(jac.shape[1], np.inf)
    _, sv, vt = np.linalg.svd(jac, full_matrices=False)
    if sv[0] == 0.0:
        return np.full(jac.shape[1], np.inf)
    good = sv > rcond * sv[0]
    var = (vt[good].T ** 2) @ (1.0 / sv[good] ** 2) * s2
    blind = np.any(np.abs(vt[~good]) > 1e-6, axis=0) if np.any(~good) else \
        np.zeros(jac.shape[1], dtype=bool)
    out: FloatArray = np.where(blind, np.inf, np.sqrt(var))
    return out


def identify_drive(rec: ModuleRecording | Sequence[ModuleRecording], module: ModuleParams,
                   options: IdentificationOptions | None = None) -> DriveFit:
    """Fit one module's drive from its own recording (see the module docstring).

    Parameters
    ----------
    rec : ModuleRecording or sequence of them
        The module's encoders and motor torque: one gap-free recording, or several segments
        of one (e.g. between the messages a recorder lost); segments shorter than the filters
        need are skipped.
    module : ModuleParams
        The module's *nominal* parameters: gear ratio, rotor inertia, the data sheet's
        compliance (initial guess; K_go and C_g are held), friction (initial guess).
    options : IdentificationOptions, optional

    Raises
    ------
    IdentificationError
        Bad shapes, too few samples, or K_fo not identifiable (named, with its standard
        error).
    """
    opts = options or IdentificationOptions()
    sig = _signals(rec, module, opts)
    joint = rec.joint if isinstance(rec, ModuleRecording) else rec[0].joint
    hd = module.harmonic_drive
    x0 = _initial(module, opts)
    held: dict[str, float] = {"K_go": hd.K_go, "C_g": hd.C_g}
    not_identified: dict[str, str] = {}
    harmonics = opts.harmonics
    span = float(np.percentile(sig.delta_meas, 99) - np.percentile(sig.delta_meas, 1))
    bits = module.encoders.link_bits
    # one link-encoder count (rad); without quantization, the K_fo span's share of a count
    count = 2.0 * math.pi / 2.0 ** bits if bits else MIN_DEFLECTION_SPAN / MIN_DEFLECTION_COUNTS
    need = max(MIN_DEFLECTION_COUNTS * count, MIN_DEFLECTION_SPAN)
    if not span >= need:
        raise IdentificationError(
            f"{joint}: the excitation is too weak to identify K_fo: the deflection spans "
            f"{span * 1e6:.3g} µrad (1st to 99th percentile), need {need * 1e6:.3g} µrad")
    load = module.gear_ratio * (sig.torque_cmd - module.rotor_inertia * sig.alpha)
    bend = max(_softening_bend(float(t), hd.K_fo, hd.C_f)
               for t in np.percentile(load, [1.0, 99.0]))
    if bend < MIN_BEND_COUNTS * count:
        x0.pop("C_f")
        held["C_f"] = hd.C_f
        not_identified["C_f"] = (
            f"the excitation's torques bend eq. 9 by {bend * 1e6:.3g} µrad at the data sheet's "
            f"C_f, {bend / count:.2g} link-encoder counts (need {MIN_BEND_COUNTS:g}); held at "
            f"{hd.C_f:g}")
    turns = float(np.ptp(sig.theta)) / (2.0 * math.pi)
    if harmonics and turns < MIN_WAVE_GENERATOR_TURNS:
        for h in harmonics:
            x0.pop(f"ke_cos_{h}")
            x0.pop(f"ke_sin_{h}")
            not_identified[f"kinematic_error_{h}"] = (
                f"the wave generator turned {turns:.2g} revolutions (need "
                f"{MIN_WAVE_GENERATOR_TURNS:g})")
        harmonics = ()
    start = dict(x0)
    for npass in range(len(x0) + 1):
        names = list(x0)
        model = _Model(sig, module, names, held, harmonics, opts.window)
        values, errors, s = _solve(model, x0, _scales(module, names))
        if npass:
            # also from the first guesses: the last fit may have left the remaining
            # parameters in a worse minimum (the lower residual wins)
            again = _solve(model, {n: start[n] for n in names}, _scales(module, names))
            if again[2] < s:
                values, errors, s = again
        weak = _weak_parameters(values, errors, opts, _at_bound(values, module))
        if not weak:
            break
        for name in weak:
            shown = f"{values[name]:.4g} ± {errors[name]:.2g}"
            if name == "K_fo":
                raise IdentificationError(
                    f"{joint}: the excitation is too weak to identify K_fo "
                    f"({shown} N·m/rad)")
            not_identified[name] = shown
            x0.pop(name)
            if name == "C_f":
                held["C_f"] = hd.C_f
            elif name in ("motor_viscous", "motor_coulomb"):
                held[name] = getattr(module.friction, name)
            elif name == "hysteresis_torque":
                x0.pop("hysteresis_stiffness", None)
            elif name == "hysteresis_stiffness":
                x0.pop("hysteresis_torque", None)
                not_identified.setdefault("hysteresis_torque", "left out with the stiffness")
        for name in list(x0):
            # start the refit where the last fit ended
            x0[name] = values[name]
    else:  # pragma: no cover - the loop removes at least one parameter per pass
        raise IdentificationError(f"{joint}: the fit did not settle")
    p = model.params(np.array([values[n] for n in names]))
    _, tau, _ = model.torque(p)
    return DriveFit(joint=joint, values=values, std_errors=errors, held=held,
                    not_identified=not_identified, residual_rms=s,
                    torque_rms=float(np.sqrt(np.mean(tau ** 2))), samples=int(tau.size))


def _softening_bend(tau: float, K_fo: float, C_f: float) -> float:
    """How far eq. 9's softening moves the flexspline's deflection at ``tau`` (N·m) from the
    linear spring's: ``|τ/K_fo - arctan(C_f τ)/(C_f K_fo)|`` (rad)."""
    if C_f <= 0.0:
        return 0.0
    return abs(tau / K_fo - math.atan(C_f * tau) / (C_f * K_fo))


def _at_bound(values: Mapping[str, float], module: ModuleParams) -> set[str]:
    """The parameters a fit left on (within 10⁻⁶ of their search scale of) a bound."""
    names = [n for n in values if n in _BOUNDS]
    out: set[str] = set()
    for n, scale in zip(names, _scales(module, names), strict=True):
        lo, hi = _BOUNDS[n]
        if values[n] - lo <= 1e-6 * scale or hi - values[n] <= 1e-6 * scale:
            out.add(n)
    return out


def _weak_parameters(values: dict[str, float], errors: dict[str, float],
                     opts: IdentificationOptions, at_bound: set[str] | None = None
                     ) -> list[str]:
    """The parameters to take out next, the least identified first.

    A parameter the fit left on a bound (a viscous friction of 0, say) goes first: the data
    pushed it past what is physical, so its standard error says nothing, and while it is
    free the others can settle in a worse minimum (docs/calibration.md, "When the data
    cannot tell", has the case that showed it).
    """
    bound = at_bound or set()
    weak: list[str] = [n for n in values if n in bound]
    if weak:
        return weak[:1]
    for name, v in values.items():
        if name.startswith("ke_"):
            continue
        if not errors[name] < opts.relative_se_limit * abs(v):
            weak.append(name)
    for name in values:
        if name.startswith("ke_sin_"):
            h = name.rsplit("_", 1)[1]
            c, s = values[f"ke_cos_{h}"], values[name]
            amp = math.hypot(c, s)
            se = math.hypot(errors[f"ke_cos_{h}"], errors[name]) / math.sqrt(2.0)
            if not amp > opts.ke_significance * se:
                weak += [f"ke_cos_{h}", name]
    # remove the least identified first: one at a time, so the others can settle
    def looseness(n: str) -> float:
        r = errors[n] / max(abs(values[n]), 1e-300)
        return math.inf if math.isnan(r) else r

    weak.sort(key=looseness, reverse=True)
    return weak[:1] if weak and not weak[0].startswith("ke_") else weak[:2]



@dataclass(frozen=True)
class FitCurves:
    """What a figure of one module's fit shows (all (k,) arrays over the fitted samples).

    Attributes
    ----------
    deflection : the deflection δ = θ_m/N + ke - q with the fitted ke (rad)
    torque_measured : τ from the rotor's balance (N·m)
    torque_fitted : the fitted drive's τ_spring(δ) + z (+ damping) (N·m)
    wave_generator_angle : θ_m mod 2π (rad)
    ke_measured : δ_law(τ - z) - (θ_m/N - q), the kinematic error the data show (rad)
    ke_fitted : the fitted ke(θ_m) (rad)
    """

    deflection: FloatArray
    torque_measured: FloatArray
    torque_fitted: FloatArray
    wave_generator_angle: FloatArray
    ke_measured: FloatArray
    ke_fitted: FloatArray


def fit_curves(rec: ModuleRecording | Sequence[ModuleRecording], module: ModuleParams,
               fit: DriveFit, options: IdentificationOptions | None = None) -> FitCurves:
    """Measured vs fitted torque-deflection curve and kinematic error of ``fit``."""
    from hdforce.harmonic_drive import Compliance

    opts = options or IdentificationOptions()
    sig = _signals(rec, module, opts)
    names = list(fit.values)
    model = _Model(sig, module, names, dict(fit.held), opts.harmonics, opts.window)
    p = model.params(np.array([fit.values[n] for n in names]))
    delta, tau, z = model.torque(p)
    law = Compliance(replace(module.harmonic_drive, K_fo=p["K_fo"], C_f=p["C_f"],
                             K_go=p["K_go"], C_g=p["C_g"]), module.gear_ratio)
    damping = p.get("damping", 0.0) * (sig.delta_rate + model._dke_rate(p))
    spring = np.array([law.torque_from_deflection(float(d)) if abs(d) < law.max_deflection()
                       else math.nan for d in delta])
    ke_fit = delta - sig.delta_meas
    ke_meas = deflection_array(tau - z - damping, p["K_fo"], p["C_f"], p["K_go"], p["C_g"],
                               module.gear_ratio) - sig.delta_meas
    return FitCurves(deflection=delta, torque_measured=tau, torque_fitted=spring + z + damping,
                     wave_generator_angle=np.mod(sig.theta, 2.0 * math.pi),
                     ke_measured=ke_meas, ke_fitted=ke_fit)
