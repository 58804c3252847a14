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

This is the simulator's own drive model (the plant): it imports nothing of the controllers'.
What the callback adds to ``qfrc_passive`` (see ``passive.c``), per module ``i``:

* kinematic error ``ke_i = Σ_k a_k sin(o_k theta_m_i + p_k)`` (rad, link side);
* deflection ``delta_i = theta_m_i / N_i + ke_i - q_i`` with ``q = T r`` (module from relative
  angles), and its rate;
* transmitted torque ``tau_i = spring(delta_i) + z_i + c_t delta_dot_i`` (N·m, link side), the
  spring being the paper's law (:class:`hdforce_sim.drive.PaperSpring`) or the catalog's
  piecewise-linear curve (:class:`hdforce_sim.drive.CatalogSpring`), ``z_i`` the Dahl hysteresis
  state (an actuator activation with user dynamics, ``mjcb_act_dyn``, so that RK4 integrates it
  with the rest of the state) and ``c_t`` the structural damping;
* rotor: ``-tau_i / N_i - tau_i dke/dtheta - b_m w_i - c_m tanh(w_i / S_i)
  - (c_d + mu |tau_i| / N_i) tanh(w_i / S_i)`` minus the brake's
  ``k_b (theta_m_i - theta_b_i) + c_b w_i`` when engaged;
* links: ``Q_r = Tᵀ Q_q`` with ``Q_q,i = tau_i - b_l v_i - c_l tanh(v_i / s_i)``;
* hysteresis: ``dz_i/dt = sigma_h (delta_dot_i - |delta_dot_i| z_i / tau_h)``, i.e.
  ``r (tau_h sign(delta_dot_i) - z_i)`` with the relaxation rate ``r = sigma_h |delta_dot_i| /
  tau_h`` capped at ``1 / physics_dt``: a fast stroke (a rotor stopped by its brake) made the
  equation too stiff for RK4 and diverged (measured); capped, z still settles within a step.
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
#: Largest number of kinematic-error harmonics per module (HDF_MAXH in passive.c).
MAXH = 4
#: Per-module entries of the torque breakdown: tau, spring, hysteresis, damping, kinematic error.
PARTS = 5

_SOURCE = Path(__file__).with_name("passive.c")
_ENV = "HDFORCE_SIM_PASSIVE"

_I = ctypes.c_int * MAXN
_D = ctypes.c_double * MAXN
_DH = ctypes.c_double * (MAXN * MAXH)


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
        ("spring_type", _I),
        ("cat_K1", _D),
        ("cat_K2", _D),
        ("cat_K3", _D),
        ("cat_T1", _D),
        ("cat_T2", _D),
        ("ke_n", _I),
        ("ke_order", _DH),
        ("ke_amp", _DH),
        ("ke_phase", _DH),
        ("damping", _D),
        ("drive_coulomb", _D),
        ("drive_load", _D),
        ("hys_act", _I),
        ("hys_adr", _I),
        ("hys_tau", _D),
        ("hys_sigma", _D),
        ("hys_rate_max", ctypes.c_double),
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


def _catalog_torque(p: PassiveParams, i: int, delta: float) -> float:
    a = abs(delta)
    d1 = p.cat_T1[i] / p.cat_K1[i]
    d2 = d1 + (p.cat_T2[i] - p.cat_T1[i]) / p.cat_K2[i]
    if a <= d1:
        t = p.cat_K1[i] * a
    elif a <= d2:
        t = p.cat_T1[i] + p.cat_K2[i] * (a - d1)
    else:
        t = p.cat_T2[i] + p.cat_K3[i] * (a - d2)
    return math.copysign(t, delta)


def simulator_torque_python(p: PassiveParams, i: int, delta: float) -> float:
    """Module ``i``'s spring torque at deflection ``delta`` (N·m), as ``hdf_simulator_torque``."""
    if p.spring_type[i] == 1:
        return _catalog_torque(p, i, delta)
    if abs(delta) <= p.d_lim[i]:
        return _torque_from_deflection(p, i, delta)
    return math.copysign(p.tau_lim[i] + p.k_end[i] * (abs(delta) - p.d_lim[i]), delta)


def _deflection_state(p: PassiveParams, i: int, qpos: Any,
                      qvel: Any) -> tuple[float, float, float, float]:
    """(delta, delta_dot, ke, dke/dtheta) of module ``i``."""
    q = 0.0
    v = 0.0
    for j in range(p.n):
        q += p.T[i * MAXN + j] * qpos[p.link_qadr[j]]
        v += p.T[i * MAXN + j] * qvel[p.link_dadr[j]]
    th = float(qpos[p.rotor_qadr[i]])
    w = float(qvel[p.rotor_dadr[i]])
    ke = 0.0
    dke = 0.0
    for k in range(p.ke_n[i]):
        o = p.ke_order[i * MAXH + k]
        a = p.ke_amp[i * MAXH + k]
        arg = o * th + p.ke_phase[i * MAXH + k]
        ke += a * math.sin(arg)
        dke += a * o * math.cos(arg)
    return th / p.N[i] + ke - q, w * (1.0 / p.N[i] + dke) - v, ke, dke


def eval_python(p: PassiveParams, qpos: np.ndarray, qvel: np.ndarray, act: np.ndarray | None,
                qfrc: np.ndarray, parts: np.ndarray | None = None) -> None:
    """Add the passive forces at ``(qpos, qvel, act)`` to ``qfrc`` (nv,), as ``hdf_eval`` does.

    ``parts`` (5 n,), when given, receives per module [tau, spring torque, hysteresis torque,
    damping torque, kinematic error] (N·m, N·m, N·m, N·m, rad).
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
        delta, ddelta, ke, dke = _deflection_state(p, i, qpos, qvel)
        tau_s = simulator_torque_python(p, i, delta)
        z = float(act[p.hys_adr[i]]) if (p.hys_adr[i] >= 0 and act is not None) else 0.0
        tau_d = p.damping[i] * ddelta
        tau = tau_s + z + tau_d
        if parts is not None:
            parts[PARTS * i:PARTS * i + PARTS] = (tau, tau_s, z, tau_d, ke)
        s = p.vscale[i]
        sm = math.tanh(w / p.mvscale[i])
        fr = -tau / p.N[i] - tau * dke - p.motor_viscous[i] * w - p.motor_coulomb[i] * sm \
            - (p.drive_coulomb[i] + p.drive_load[i] * abs(tau) / p.N[i]) * sm
        if p.brake_on[i]:
            fr -= p.brake_k[i] * (th - p.brake_angle[i]) + p.brake_c[i] * w
        qfrc[p.rotor_dadr[i]] += fr
        Qq[i] = tau - p.link_viscous[i] * v - p.link_coulomb[i] * math.tanh(v / s)
    for j in range(n):
        Qr = 0.0
        for i in range(n):
            Qr += p.T[i * stride + j] * Qq[i]
        qfrc[p.link_dadr[j]] += Qr


def hysteresis_rate_python(p: PassiveParams, i: int, qpos: Any, qvel: Any, act: Any) -> float:
    """dz/dt of module ``i``'s hysteresis state, as ``hdf_hysteresis_rate``."""
    _, ddelta, _, _ = _deflection_state(p, i, qpos, qvel)
    z = float(act[p.hys_adr[i]])
    r = p.hys_sigma[i] * abs(ddelta) / p.hys_tau[i]
    if r <= p.hys_rate_max:
        return float(p.hys_sigma[i] * (ddelta - abs(ddelta) * z / p.hys_tau[i]))
    return float(p.hys_rate_max * (math.copysign(p.hys_tau[i], ddelta) - z))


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
        self._act_callback: Any = None
        if lib is not None:
            lib.hdf_register.argtypes = [ctypes.c_void_p, ctypes.POINTER(PassiveParams)]
            lib.hdf_register.restype = ctypes.c_int
            lib.hdf_unregister.argtypes = [ctypes.c_void_p]
            lib.hdf_unregister.restype = None
            lib.hdf_eval.argtypes = [ctypes.POINTER(PassiveParams), ctypes.c_void_p,
                                     ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                                     ctypes.c_void_p]
            lib.hdf_eval.restype = None
            lib.hdf_simulator_torque.argtypes = [ctypes.POINTER(PassiveParams), ctypes.c_int,
                                                 ctypes.c_double]
            lib.hdf_simulator_torque.restype = ctypes.c_double
            lib.hdf_hysteresis_rate.argtypes = [ctypes.POINTER(PassiveParams), ctypes.c_int,
                                                ctypes.c_void_p, ctypes.c_void_p,
                                                ctypes.c_void_p]
            lib.hdf_hysteresis_rate.restype = ctypes.c_double
            if lib.hdf_maxn() != MAXN or lib.hdf_maxh() != MAXH:
                raise SimulationError("passive.c and passive.py disagree on MAXN or MAXH")
            self._callback = lib.hdf_passive
            self._act_callback = lib.hdf_act_dyn
        else:
            self._callback = self._python_callback
            self._act_callback = self._python_act_dyn

    def _python_callback(self, m: Any, d: Any) -> None:
        p = self._py_registry.get(m._address)
        if p is not None:
            eval_python(p, d.qpos, d.qvel, d.act, d.qfrc_passive)

    def _python_act_dyn(self, m: Any, d: Any, actuator: int) -> float:
        p = self._py_registry.get(m._address)
        if p is not None:
            for i in range(p.n):
                if p.hys_act[i] == actuator:
                    return hysteresis_rate_python(p, i, d.qpos, d.qvel, d.act)
        return 0.0

    def install(self) -> None:
        """(Re)install the callbacks as mjcb_passive and mjcb_act_dyn."""
        mujoco.set_mjcb_passive(self._callback)
        mujoco.set_mjcb_act_dyn(self._act_callback)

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
             act: np.ndarray, nv: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Passive forces (nv,) and the torque breakdown (n, 5) at a state, by this backend.

        The breakdown's columns: transmitted torque, spring, hysteresis and damping torque
        (N·m, link side) and the kinematic error (rad).
        """
        qfrc = np.zeros(nv)
        parts = np.zeros(PARTS * n)
        if self.lib is not None:
            qp = np.ascontiguousarray(qpos, dtype=np.float64)
            qv = np.ascontiguousarray(qvel, dtype=np.float64)
            ac = np.ascontiguousarray(act, dtype=np.float64) if len(act) else None
            self.lib.hdf_eval(ctypes.byref(params), qp.ctypes.data, qv.ctypes.data,
                              None if ac is None else ac.ctypes.data,
                              qfrc.ctypes.data, parts.ctypes.data)
        else:
            eval_python(params, qpos, qvel, act, qfrc, parts)
        return qfrc, parts.reshape(n, PARTS)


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
    prev_act = mujoco.get_mjcb_act_dyn()
    mujoco.set_mjcb_passive(None)
    mujoco.set_mjcb_act_dyn(None)
    try:
        yield
    finally:
        mujoco.set_mjcb_passive(prev)
        mujoco.set_mjcb_act_dyn(prev_act)


def python_evaluator() -> Callable[[PassiveParams, np.ndarray, np.ndarray, np.ndarray, int, int],
                                   tuple[np.ndarray, np.ndarray]]:
    """The pure-Python evaluation, whatever the backend (for comparisons)."""
    def ev(params: PassiveParams, qpos: np.ndarray, qvel: np.ndarray, act: np.ndarray,
           nv: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        qfrc = np.zeros(nv)
        parts = np.zeros(PARTS * n)
        eval_python(params, qpos, qvel, act, qfrc, parts)
        return qfrc, parts.reshape(n, PARTS)
    return ev
