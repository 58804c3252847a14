"""The joint modules' passive forces (harmonic drive, friction, brake) as a MuJoCo callback.

MuJoCo calls ``mjcb_passive`` at every integrator stage (four times per RK4 step), so the
harmonic-drive spring is applied exactly where the integrator evaluates it. The callback is
written in C (``passive.c`` beside this file), compiled at first use with the system C compiler
into ``$XDG_CACHE_HOME/hdforce`` (``~/.cache/hdforce``) and loaded with ctypes. When no compiler
works, a pure-Python version of the same callback is used (about 3x slower per step; a warning is
logged once). ``HDFORCE_SIM_PASSIVE=python`` forces the fallback, ``=c`` forces C (an error when
it cannot be built).

``mjcb_passive`` is one global of the process. Several models can be simulated at once: each
registers its :class:`PassiveParams` under its ``mjModel`` pointer, and the callback does nothing
for a model that is not registered. One process uses one backend.

What the callback adds to ``qfrc_passive`` (see ``passive.c``), per module ``i``:

* deflection ``delta_i = theta_m_i / N_i - q_i`` with ``q = T r`` (module from relative angles);
* transmitted torque ``tau_i = Compliance.simulator_torque(delta_i)`` (N·m, link side);
* rotor: ``-tau_i / N_i - b_m w_i - c_m tanh(w_i / s_i)`` minus the brake's
  ``k_b (theta_m_i - theta_b_i) + c_b w_i`` when engaged;
* links: ``Q_r = Tᵀ Q_q`` with ``Q_q,i = tau_i - b_l v_i - c_l tanh(v_i / s_i)``.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import math
import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from hdforce.errors import SimulationError

_LOG = logging.getLogger(__name__)

#: Largest number of modules per model (HDF_MAXN in passive.c).
MAXN = 16

_SOURCE = Path(__file__).with_name("passive.c")
_ENV = "HDFORCE_SIM_PASSIVE"

_I = ctypes.c_int * MAXN
_D = ctypes.c_double * MAXN


class PassiveParams(ctypes.Structure):
    """Per-model parameters of the callback; the layout of ``hdf_params`` in passive.c.

    Array fields have ``MAXN`` entries of which the first ``n`` are used; ``T`` is row major
    with row stride ``MAXN``. Angles in rad, torques in N·m, viscous coefficients in
    N·m·s/rad, brake stiffness in N·m/rad (motor side).
    """

    _fields_ = [
        ("n", ctypes.c_int),
        ("rotor_qadr", _I),
        ("rotor_dadr", _I),
        ("link_qadr", _I),
        ("link_dadr", _I),
        ("T", ctypes.c_double * (MAXN * MAXN)),
        ("N", _D),
        ("K_fo", _D),
        ("C_f", _D),
        ("K_go", _D),
        ("C_g", _D),
        ("tau_lim", _D),
        ("d_lim", _D),
        ("k_end", _D),
        ("link_viscous", _D),
        ("link_coulomb", _D),
        ("motor_viscous", _D),
        ("motor_coulomb", _D),
        ("vscale", _D),
        ("mvscale", _D),
        ("brake_on", _I),
        ("brake_angle", _D),
        ("brake_k", _D),
        ("brake_c", _D),
    ]


# --------------------------------------------------------------------------------------------
# Pure-Python mirror of passive.c


def _deflection(p: PassiveParams, i: int, tau: float) -> float:
    n, cf, cg = p.N[i], p.C_f[i], p.C_g[i]
    tg = tau / n
    wg = math.copysign(1.0 - math.exp(-cg * abs(tg)), tg) / (cg * p.K_go[i])
    return float(math.atan(cf * tau) / (cf * p.K_fo[i]) + wg / n)


def _compliance(p: PassiveParams, i: int, tau: float) -> float:
    n, cf = p.N[i], p.C_f[i]
    return float(1.0 / (p.K_fo[i] * (1.0 + (cf * tau) * (cf * tau)))
                 + math.exp(-p.C_g[i] * abs(tau) / n) / (p.K_go[i] * n * n))


def _torque_from_deflection(p: PassiveParams, i: int, delta: float) -> float:
    s = 1.0 if delta >= 0.0 else -1.0
    target = abs(delta)
    n = p.N[i]
    wg_max = 1.0 / (p.C_g[i] * p.K_go[i] * n)
    arg = p.C_f[i] * p.K_fo[i] * (target - wg_max)
    tau = math.tan(arg) / p.C_f[i] if arg > 0.0 else 0.0
    for _ in range(100):
        err = _deflection(p, i, tau) - target
        if abs(err) <= 1e-14:
            break
        step = err / _compliance(p, i, tau)
        tau -= step
        if abs(step) <= 1e-15 * max(1.0, abs(tau)):
            break
    return s * tau


def simulator_torque_python(p: PassiveParams, i: int, delta: float) -> float:
    """``Compliance.simulator_torque`` of module ``i`` from the registered parameters (N·m)."""
    if abs(delta) <= p.d_lim[i]:
        return _torque_from_deflection(p, i, delta)
    return math.copysign(p.tau_lim[i] + p.k_end[i] * (abs(delta) - p.d_lim[i]), delta)


def eval_python(p: PassiveParams, qpos: np.ndarray, qvel: np.ndarray, qfrc: np.ndarray,
                tau_out: np.ndarray | None = None) -> None:
    """Add the passive forces at ``(qpos, qvel)`` to ``qfrc`` (nv,), as ``hdf_eval`` does.

    ``tau_out`` (n,), when given, receives the transmitted torques (N·m, link side).
    """
    n = p.n
    stride = MAXN
    Qq = [0.0] * n
    for i in range(n):
        q = 0.0
        v = 0.0
        for j in range(n):
            q += p.T[i * stride + j] * qpos[p.link_qadr[j]]
            v += p.T[i * stride + j] * qvel[p.link_dadr[j]]
        th = float(qpos[p.rotor_qadr[i]])
        w = float(qvel[p.rotor_dadr[i]])
        tau = simulator_torque_python(p, i, th / p.N[i] - q)
        if tau_out is not None:
            tau_out[i] = tau
        s = p.vscale[i]
        fr = -tau / p.N[i] - p.motor_viscous[i] * w \
            - p.motor_coulomb[i] * math.tanh(w / p.mvscale[i])
        if p.brake_on[i]:
            fr -= p.brake_k[i] * (th - p.brake_angle[i]) + p.brake_c[i] * w
        qfrc[p.rotor_dadr[i]] += fr
        Qq[i] = tau - p.link_viscous[i] * v - p.link_coulomb[i] * math.tanh(v / s)
    for j in range(n):
        Qr = 0.0
        for i in range(n):
            Qr += p.T[i * stride + j] * Qq[i]
        qfrc[p.link_dadr[j]] += Qr


# --------------------------------------------------------------------------------------------
# The C library


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hdforce"


def compile_c_library() -> Path:
    """Compile passive.c into the cache (once per source, MuJoCo version and compiler).

    A concurrent first compile is safe: each process compiles into its own temporary file and
    renames it into place atomically.

    Raises
    ------
    SimulationError
        When no C compiler is found or the compile fails.
    """
    wanted = os.environ.get("CC")
    names = [wanted] if wanted else ["cc", "gcc", "clang"]
    cc = next((p for p in (shutil.which(x) for x in names) if p), None)
    if cc is None:
        raise SimulationError(f"no C compiler ({', '.join(names)}) found for {_SOURCE.name}")
    include = Path(mujoco.__path__[0]) / "include"
    source = _SOURCE.read_bytes()
    key = hashlib.sha256(source + f"|{mujoco.__version__}|{cc}|{include}".encode()).hexdigest()
    out_dir = _cache_dir()
    target = out_dir / f"passive-{key[:20]}.so"
    if target.exists():
        return target
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".passive-", suffix=".so", dir=out_dir)
    os.close(fd)
    cmd = [cc, "-O2", "-shared", "-fPIC", f"-I{include}", str(_SOURCE), "-o", tmp, "-lm"]
    try:
        try:
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise SimulationError(f"compiling {_SOURCE} failed: {exc}") from None
        if res.returncode != 0:
            first = (res.stderr.strip().splitlines() or ["?"])[0]
            raise SimulationError(f"compiling {_SOURCE} failed: {first}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


class _Backend:
    """One process-wide passive-force backend ("c" or "python")."""

    def __init__(self, kind: str, lib: ctypes.CDLL | None) -> None:
        self.kind = kind
        self.lib = lib
        self._py_registry: dict[int, PassiveParams] = {}
        self._callback: Any = None
        if lib is not None:
            lib.hdf_register.argtypes = [ctypes.c_void_p, ctypes.POINTER(PassiveParams)]
            lib.hdf_register.restype = ctypes.c_int
            lib.hdf_unregister.argtypes = [ctypes.c_void_p]
            lib.hdf_unregister.restype = None
            lib.hdf_eval.argtypes = [ctypes.POINTER(PassiveParams), ctypes.c_void_p,
                                     ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
            lib.hdf_eval.restype = None
            lib.hdf_simulator_torque.argtypes = [ctypes.POINTER(PassiveParams), ctypes.c_int,
                                                 ctypes.c_double]
            lib.hdf_simulator_torque.restype = ctypes.c_double
            if lib.hdf_maxn() != MAXN:
                raise SimulationError("passive.c and passive.py disagree on MAXN")
            self._callback = lib.hdf_passive
        else:
            self._callback = self._python_callback

    def _python_callback(self, m: Any, d: Any) -> None:
        p = self._py_registry.get(m._address)
        if p is not None:
            eval_python(p, d.qpos, d.qvel, d.qfrc_passive)

    def install(self) -> None:
        """(Re)install the callback as mjcb_passive."""
        mujoco.set_mjcb_passive(self._callback)

    def register(self, model: mujoco.MjModel, params: PassiveParams) -> None:
        if self.lib is not None:
            if self.lib.hdf_register(ctypes.c_void_p(model._address), ctypes.byref(params)) != 0:
                raise SimulationError("the passive-force registry is full (64 models)")
        else:
            self._py_registry[model._address] = params
        self.install()

    def unregister(self, address: int) -> None:
        if self.lib is not None:
            self.lib.hdf_unregister(ctypes.c_void_p(address))
        else:
            self._py_registry.pop(address, None)

    def eval(self, params: PassiveParams, qpos: np.ndarray, qvel: np.ndarray,
             nv: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Passive forces (nv,) and transmitted torques (n,) at a state, by this backend."""
        qfrc = np.zeros(nv)
        tau = np.zeros(n)
        if self.lib is not None:
            qp = np.ascontiguousarray(qpos, dtype=np.float64)
            qv = np.ascontiguousarray(qvel, dtype=np.float64)
            self.lib.hdf_eval(ctypes.byref(params), qp.ctypes.data, qv.ctypes.data,
                              qfrc.ctypes.data, tau.ctypes.data)
        else:
            eval_python(params, qpos, qvel, qfrc, tau)
        return qfrc, tau


_BACKEND: _Backend | None = None
_LOCK = threading.Lock()


def load_c_library() -> ctypes.CDLL:
    """Compile (if needed) and load passive.c.

    Raises
    ------
    SimulationError
        When it cannot be compiled or loaded.
    """
    path = compile_c_library()
    try:
        return ctypes.CDLL(str(path))
    except OSError as exc:
        raise SimulationError(f"cannot load {path}: {exc}") from None


def backend() -> _Backend:
    """The process's passive-force backend, chosen at first use (see the module docstring)."""
    global _BACKEND
    with _LOCK:
        if _BACKEND is None:
            choice = os.environ.get(_ENV, "auto").strip().lower()
            if choice not in ("auto", "c", "python"):
                raise SimulationError(f"{_ENV} must be auto, c or python; got {choice!r}")
            lib: ctypes.CDLL | None = None
            if choice != "python":
                try:
                    lib = load_c_library()
                except SimulationError as exc:
                    if choice == "c":
                        raise
                    _LOG.warning("hdforce_sim: using the pure-Python passive-force callback "
                                 "(slow): %s", exc)
            _BACKEND = _Backend("c" if lib is not None else "python", lib)
        return _BACKEND


@contextlib.contextmanager
def callback_suspended() -> Iterator[None]:
    """Remove mjcb_passive for the duration (then restore it).

    ``MjSpec.compile`` evaluates the model once; a Python callback cannot be called with the
    not yet wrapped model and makes the compile fail, so models are compiled without one.
    """
    prev = mujoco.get_mjcb_passive()
    mujoco.set_mjcb_passive(None)
    try:
        yield
    finally:
        mujoco.set_mjcb_passive(prev)


def python_evaluator() -> Callable[[PassiveParams, np.ndarray, np.ndarray, int, int],
                                   tuple[np.ndarray, np.ndarray]]:
    """The pure-Python evaluation, whatever the backend (for comparisons)."""
    def ev(params: PassiveParams, qpos: np.ndarray, qvel: np.ndarray, nv: int,
           n: int) -> tuple[np.ndarray, np.ndarray]:
        qfrc = np.zeros(nv)
        tau = np.zeros(n)
        eval_python(params, qpos, qvel, qfrc, tau)
        return qfrc, tau
    return ev
