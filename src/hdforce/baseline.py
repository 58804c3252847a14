"""The free-space baseline τ_free(t) of eq. 15, as data.

Eq. 15 (corrected, docs/design.md §6): the constraint torque that module i feels is
``tau_c_i = tau_free_i(t) - tau_hat_i(t)``, where ``tau_hat_i`` is the joint torque estimated
(eq. 14) in the constrained run and ``tau_free_i`` the one estimated in a free-space run of the
same motion. :class:`FreeSpaceBaseline` holds that free-space table: one sample time axis and
one column of estimated torque per joint, with the joint names and a fingerprint of the
configuration it was recorded with (so that a stale baseline can be refused).

Interpolation: :meth:`FreeSpaceBaseline.at` is piecewise linear in time and *clamped* at the
ends (before the first sample it returns the first value, after the last sample the last
value); it never extrapolates.

File format (``.npz``, read with ``allow_pickle=False``): arrays ``time`` (k,) float64,
``torque`` (k, n) float64, ``names`` (n,) unicode, ``fingerprint`` 0-d unicode.
"""

from __future__ import annotations

import bisect
import math
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hdforce.atomic_file import replaced_atomically
from hdforce.errors import HdforceError

if TYPE_CHECKING:
    from hdforce.config import Config

FloatArray = NDArray[np.float64]

_KEYS = ("time", "torque", "names", "fingerprint")


class BaselineError(HdforceError):
    """A free-space baseline is malformed, unreadable or does not match its configuration.

    The message is one line naming the source (file or ``<memory>``) and the problem.
    """

    def __init__(self, source: str, problem: str) -> None:
        self.source = source
        self.problem = problem
        super().__init__(f"{source}: free-space baseline: {problem}")


def _reflect(edge: FloatArray, inner: FloatArray) -> FloatArray:
    """The odd reflection of ``inner`` (m, n; the samples next to an edge, in time order)
    about the value at the edge of a parabola fitted to ``edge`` (k, n; the last row at the
    edge)."""
    k = edge.shape[0]
    x = np.arange(k, dtype=np.float64) - (k - 1)
    at_edge = np.polyfit(x, edge, 2 if k > 3 else 1)[-1]     # the fit's value at x = 0
    out: FloatArray = 2.0 * at_edge - inner
    return out


def _zero_phase(time: FloatArray, column: FloatArray, cutoff_hz: float) -> FloatArray:
    """``column`` (k,) through :meth:`FreeSpaceBaseline.low_passed`'s zero-phase low-pass
    (resampled to the mean spacing, ends extended by the odd parabola reflection)."""
    from scipy.signal import butter, sosfiltfilt

    k = time.size
    dt = float(time[-1] - time[0]) / (k - 1)
    grid = time[0] + dt * np.arange(k)
    even = np.interp(grid, time, column)
    sos = butter(2, cutoff_hz, fs=1.0 / dt, output="sos")
    pad = min(k - 1, math.ceil(3.0 / (cutoff_hz * dt)))
    fit = max(2, min(k, math.ceil(1.0 / (cutoff_hz * dt))))
    ext = np.concatenate([_reflect(even[:fit][::-1], even[1:pad + 1][::-1]),
                          even, _reflect(even[-fit:], even[-pad - 1:-1][::-1])])
    smooth = sosfiltfilt(sos, ext, padtype=None)[pad:pad + k]
    return np.asarray(np.interp(time, grid, smooth), dtype=np.float64)


#: A step shape whose fast content (what the low-pass removes) peaks under this (of a
#: unit step) has no reversal in the run: its amplitude is not fitted (a held joint).
STEP_MIN_FAST = 0.05


def fit_step_amplitude(time: ArrayLike, column: ArrayLike, shape: ArrayLike,
                       cutoff_hz: float) -> float:
    """Least-squares amplitude c >= 0 of the step ``shape`` in the fast content of ``column``.

    Both go through the same zero-phase low-pass as :meth:`FreeSpaceBaseline.low_passed`;
    c minimizes ``|HP(column) - c HP(shape)|²`` with ``HP(x) = x - LP(x)``, over the whole
    record. What the filter would smear is the step's fast part, so that is where it is
    measured; the smooth rest of the column (the motion's torque) has little there. A Coulomb
    friction opposes the motion, so a negative fit is no step of that kind: 0. So is a shape
    with no reversal (its fast part peaks under :data:`STEP_MIN_FAST`).

    Parameters
    ----------
    time : (k,) array_like
        Sample times (s), strictly increasing, k >= 3.
    column : (k,) array_like
        Free-space torque estimate (N·m).
    shape : (k,) array_like
        The step's shape, dimensionless (e.g. tanh(q̇_d / v_s), from -1 to 1).
    cutoff_hz : float
        The low-pass's cutoff (Hz).

    Returns
    -------
    float
        c (N·m per unit of shape).
    """
    t = np.asarray(time, dtype=np.float64)
    y = np.asarray(column, dtype=np.float64)
    s = np.asarray(shape, dtype=np.float64)
    if not (t.ndim == y.ndim == s.ndim == 1 and t.size == y.size == s.size):
        raise ValueError(f"time, column and shape must be 1-D of one length, got "
                         f"{t.shape}, {y.shape}, {s.shape}")
    fast_s = s - _zero_phase(t, s, cutoff_hz)
    if not np.max(np.abs(fast_s)) >= STEP_MIN_FAST:
        return 0.0
    fast_y = y - _zero_phase(t, y, cutoff_hz)
    c = float(fast_y @ fast_s) / float(fast_s @ fast_s)
    return max(0.0, c)


def _step_shape(shape: ArrayLike, k: int, joint: str) -> FloatArray:
    s = np.asarray(shape, dtype=np.float64)
    if s.shape != (k,) or not np.all(np.isfinite(s)):
        raise BaselineError("<memory>", f"step shape of {joint} must be {k} finite values, "
                                        f"got shape {s.shape}")
    return s


def coulomb_step_shapes(config: Config, times: ArrayLike,
                        joints: Sequence[str]) -> dict[str, FloatArray]:
    """The link's Coulomb friction along the task, per joint: ``tanh(q̇_d,i(t) / v_s,i)``.

    q̇_d,i is the joint's reference velocity (every module computes the task's reference) and
    v_s,i its nominal ``friction.coulomb_velocity_scale``: the shape of the friction's flip
    when the link reverses, which the free-space run and the constrained run of the same
    task both go through at the same time (their links follow one reference). The amplitude
    is the plant's, unknown to the module: :func:`fit_step_amplitude` measures it.

    Parameters
    ----------
    config : Config
    times : (k,) array_like
        Sample times (s).
    joints : sequence of str

    Returns
    -------
    dict
        Joint name to (k,) array.
    """
    from hdforce.reference import TaskReference

    ref = TaskReference(config)
    t = np.asarray(times, dtype=np.float64)
    qdot = np.array([ref.at_lists(float(x)).qdot_d for x in t], dtype=np.float64)
    out: dict[str, FloatArray] = {}
    for name in joints:
        i = config.nominal.index(name)
        v_s = config.nominal.module(name).friction.coulomb_velocity_scale
        out[name] = np.tanh(qdot[:, i] / v_s)
    return out


@dataclass(frozen=True, eq=False)
class FreeSpaceBaseline:
    """Estimated joint torques of a free-space run, τ_free (eq. 15), over time.

    Build one with :meth:`from_samples` or :meth:`load`; the constructor validates too.

    Attributes
    ----------
    time : (k,) ndarray
        Sample times (s), strictly increasing, finite; k >= 1. Read-only.
    torque : (k, n) ndarray
        Estimated joint torque τ_free in free space (N·m, link side), finite. Read-only.
    names : tuple of str
        The n joint names, in column order (unique, non-empty).
    fingerprint : str
        Fingerprint of the configuration the baseline was recorded with (opaque string).
    source : str
        Where it came from (file path or ``<memory>``), for error messages.
    """

    time: FloatArray
    torque: FloatArray
    names: tuple[str, ...]
    fingerprint: str
    source: str = "<memory>"
    _t: list[float] = field(init=False, repr=False, default_factory=list)
    _cols: list[list[float]] = field(init=False, repr=False, default_factory=list)

    def __post_init__(self) -> None:
        src = self.source
        time = np.array(self.time, dtype=np.float64, copy=True)
        torque = np.array(self.torque, dtype=np.float64, copy=True)
        if time.ndim != 1 or time.shape[0] < 1:
            raise BaselineError(src, f"time must have shape (k,) with k >= 1, got {time.shape}")
        k = time.shape[0]
        if torque.ndim != 2 or torque.shape[0] != k or torque.shape[1] < 1:
            raise BaselineError(
                src, f"torque must have shape ({k}, n) with n >= 1, got {torque.shape}")
        if not np.all(np.isfinite(time)):
            raise BaselineError(src, "time holds non-finite values")
        if k > 1 and not np.all(np.diff(time) > 0.0):
            i = int(np.argmin(np.diff(time) > 0.0))
            raise BaselineError(src, f"time must be strictly increasing (sample {i + 1}: "
                                     f"{time[i + 1]:g} s after {time[i]:g} s)")
        if not np.all(np.isfinite(torque)):
            i, j = np.argwhere(~np.isfinite(torque))[0]
            raise BaselineError(src, f"torque holds a non-finite value (sample {i}, column {j})")
        names = tuple(self.names)
        if len(names) != torque.shape[1]:
            raise BaselineError(src, f"{len(names)} names for {torque.shape[1]} torque columns")
        for nm in names:
            if not isinstance(nm, str) or not nm:
                raise BaselineError(src, f"joint names must be non-empty strings, got {nm!r}")
        if len(set(names)) != len(names):
            raise BaselineError(src, f"duplicate joint names in {list(names)}")
        if not isinstance(self.fingerprint, str):
            raise BaselineError(src, f"fingerprint must be a string, got "
                                     f"{type(self.fingerprint).__name__}")
        time.setflags(write=False)
        torque.setflags(write=False)
        object.__setattr__(self, "time", time)
        object.__setattr__(self, "torque", torque)
        object.__setattr__(self, "names", names)
        # Python lists for a fast scalar lookup at 1 kHz (bisect on floats, no numpy call).
        object.__setattr__(self, "_t", time.tolist())
        object.__setattr__(self, "_cols", [torque[:, j].tolist() for j in range(len(names))])

    # ------------------------------------------------------------------ construction / IO

    @classmethod
    def from_samples(cls, times: ArrayLike, torques: ArrayLike, names: tuple[str, ...] | list[str],
                     fingerprint: str) -> FreeSpaceBaseline:
        """Build from recorded samples.

        Parameters
        ----------
        times : (k,) array_like
            Sample times (s), strictly increasing.
        torques : (k, n) array_like
            Estimated free-space joint torques (N·m).
        names : sequence of n str
        fingerprint : str

        Raises
        ------
        BaselineError
            If the samples are malformed.
        """
        return cls(time=np.asarray(times, dtype=np.float64),
                   torque=np.asarray(torques, dtype=np.float64),
                   names=tuple(names), fingerprint=fingerprint)

    def low_passed(self, cutoff_hz: float, joints: Sequence[str] | None = None,
                   steps: Mapping[str, ArrayLike] | None = None) -> FreeSpaceBaseline:
        """The baseline with the columns of ``joints`` (default: all) through a zero-phase
        low-pass at ``cutoff_hz`` (Hz); 0 or no joint = unchanged.

        A second-order Butterworth run forwards and backwards (4th order, no phase lag), on
        the samples resampled to their mean spacing. The ends are extended over
        ``3 / cutoff_hz`` seconds by an odd reflection about the value that a parabola fitted
        to the last ``1 / cutoff_hz`` seconds takes at the end, so that the trend holds
        there without anchoring on one noisy sample (the baseline is read up to the end of the
        run it was recorded for). What it removes is what does not repeat in the constrained
        run of the same motion: the drive's
        vibration, the encoders' noise and the kinematic error's ripple, which follows the
        wave-generator angle, not the time (the constrained run's deflection moves that angle
        by tenths of a radian). Needs at least 3 samples and a cutoff under Nyquist.

        ``steps`` keeps a step that *does* repeat: for a joint in it, a shape s(t)
        (dimensionless, sampled at :attr:`time`; the link's Coulomb friction along the task,
        :func:`coulomb_step_shapes`) whose amplitude c is fitted to the column's fast content
        (:func:`fit_step_amplitude`), and the column becomes ``LP(τ − c s) + c s``: the
        filter no longer smears the friction's flip at a velocity reversal over ~1 / cutoff
        seconds.
        """
        cols = list(range(self.n)) if joints is None else [self.index(j) for j in joints]
        if cutoff_hz == 0.0 or not cols:
            return self
        t = self.time
        if t.size < 3:
            raise BaselineError("<memory>", f"{t.size} sample(s) are too few to filter")
        dt = float(t[-1] - t[0]) / (t.size - 1)
        if not 0.0 < cutoff_hz < 0.5 / dt:
            raise BaselineError("<memory>", f"filter cutoff {cutoff_hz:g} Hz is not in "
                                            f"(0, {0.5 / dt:g}) Hz")
        back = np.array(self.torque)
        for j in cols:
            column = back[:, j]
            shape = None
            if steps is not None and self.names[j] in steps:
                shape = _step_shape(steps[self.names[j]], t.size, self.names[j])
            if shape is None:
                back[:, j] = _zero_phase(t, column, cutoff_hz)
                continue
            c = fit_step_amplitude(t, column, shape, cutoff_hz)
            back[:, j] = _zero_phase(t, column - c * shape, cutoff_hz) + c * shape
        return FreeSpaceBaseline.from_samples(t, back, self.names, self.fingerprint)

    def save(self, path: str | Path) -> None:
        """Write the baseline to ``path`` (``.npz``; the suffix is appended if missing).

        The file is written aside and renamed into place, so a process reading the same
        (cached) path never sees half of it.
        """
        target = Path(path)
        if target.suffix != ".npz":
            target = target.with_name(target.name + ".npz")
        with replaced_atomically(target) as tmp:
            np.savez(tmp, time=self.time, torque=self.torque,
                     names=np.array(self.names, dtype=np.str_),
                     fingerprint=np.array(self.fingerprint, dtype=np.str_))

    @classmethod
    def load(cls, path: str | Path) -> FreeSpaceBaseline:
        """Read and validate a baseline written by :meth:`save`.

        Raises
        ------
        BaselineError
            One line naming the file: missing, unreadable, not an npz, a key missing, or any
            of the constructor's checks failing.
        """
        src = str(path)
        try:
            with np.load(Path(path), allow_pickle=False) as data:
                missing = [key for key in _KEYS if key not in data.files]
                if missing:
                    raise BaselineError(src, f"missing array {missing[0]!r}")
                time = np.asarray(data["time"])
                torque = np.asarray(data["torque"])
                names_arr = np.asarray(data["names"])
                fp_arr = np.asarray(data["fingerprint"])
        except FileNotFoundError:
            raise BaselineError(src, "no such file") from None
        except BaselineError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise BaselineError(src, f"not a readable .npz file ({type(exc).__name__})") from None
        for key, arr in (("time", time), ("torque", torque)):
            if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
                raise BaselineError(src, f"{key} must be real numbers, got dtype {arr.dtype}")
        if names_arr.dtype.kind != "U" or names_arr.ndim != 1:
            raise BaselineError(src, "names must be a 1-d array of strings")
        if fp_arr.dtype.kind != "U" or fp_arr.ndim != 0:
            raise BaselineError(src, "fingerprint must be a single string")
        return cls(time=time.astype(np.float64), torque=torque.astype(np.float64),
                   names=tuple(str(s) for s in names_arr), fingerprint=str(fp_arr),
                   source=src)

    def check(self, names: tuple[str, ...], fingerprint: str | None = None) -> None:
        """Refuse a baseline recorded for other joints or another configuration.

        Raises
        ------
        BaselineError
            If ``names`` differ from :attr:`names`, or ``fingerprint`` is given and differs.
        """
        if tuple(names) != self.names:
            raise BaselineError(self.source, f"recorded for joints {list(self.names)}, "
                                             f"not {list(names)}")
        if fingerprint is not None and fingerprint != self.fingerprint:
            raise BaselineError(self.source, f"stale: fingerprint {self.fingerprint!r} does not "
                                             f"match the configuration's {fingerprint!r}")

    # ------------------------------------------------------------------ lookup

    @property
    def n(self) -> int:
        """Number of joints (columns)."""
        return len(self.names)

    def index(self, name: str) -> int:
        """Column of joint ``name``; :class:`BaselineError` names the known ones."""
        try:
            return self.names.index(name)
        except ValueError:
            raise BaselineError(self.source, f"no joint {name!r}; known: "
                                             f"{', '.join(self.names)}") from None

    def at(self, joint_index: int, t: float) -> float:
        """τ_free of joint ``joint_index`` at time ``t`` (N·m).

        Linear interpolation between samples, clamped at the ends (constant before the first
        and after the last sample). A non-finite ``t`` raises :class:`ValueError`, an index
        outside ``0..n-1`` :class:`IndexError`.
        """
        if not 0 <= joint_index < len(self._cols):
            raise IndexError(f"joint index {joint_index} out of range for {len(self._cols)} "
                             f"joints ({self.source})")
        col = self._cols[joint_index]
        times = self._t
        if not math.isfinite(t):
            raise ValueError(f"baseline lookup at non-finite time {t}")
        if t <= times[0]:
            return col[0]
        if t >= times[-1]:
            return col[-1]
        i = bisect.bisect_right(times, t)  # times[i-1] <= t < times[i]
        t0 = times[i - 1]
        t1 = times[i]
        w = (t - t0) / (t1 - t0)
        return col[i - 1] + w * (col[i] - col[i - 1])

    def at_all(self, t: float) -> FloatArray:
        """τ_free of every joint at time ``t``, shape (n,) (N·m); see :meth:`at`."""
        return np.array([self.at(j, t) for j in range(self.n)], dtype=np.float64)
