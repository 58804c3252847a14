"""Controller gains of one joint module: the ``Gains`` dataclass, YAML save/load, fingerprint.

The gains are the full-order dynamic output-feedback controller of eq. 45 (state space
``A_c, B_c, C_c, D_c``), synthesized by :func:`hdforce.lmi.synthesize` for the augmented plant
of the configuration's ``controller.synthesis`` section, and the closed-loop Lyapunov matrix
``P`` (the paper's P₁, eq. 62) used by the adaptation signal ``B_eᵀ P₁ x_e`` (eqs. 41-44 as
corrected, docs/design.md §6).

A gains file records the fingerprint of the synthesis section it was made from;
:func:`load_gains` refuses a file whose fingerprint does not match the configuration
("stale gains"), so that a node never runs with gains that belong to other settings.

``hdforce gains`` also writes a ``loop`` section: per module, the figures of the stability
check of the sampled loop (:mod:`hdforce.loop_stability`) for the configuration it was run on
(its fingerprint is in ``loop.config_fingerprint``). It is a report, not an input: it takes no
part in the fingerprint or the staleness test, and a file without it (older files, or gains
written by ``hdforce run``) loads the same (``Gains.loop`` is then empty).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from hdforce.atomic_file import replaced_atomically
from hdforce.config import Config, SynthesisParams
from hdforce.errors import GainsError

Array = NDArray[np.float64]


#: Version of the gains-file layout written by :func:`save_gains`.
FORMAT_VERSION = 1


def synthesis_fingerprint(params: SynthesisParams) -> str:
    """SHA-256 (hex, 16 chars) of the parsed synthesis settings (defaults filled in).

    The parsed dataclass is hashed rather than the raw YAML, so that writing a default value
    explicitly or leaving it out gives the same fingerprint.
    """
    payload = dataclasses.asdict(params)
    text = json.dumps(payload, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Gains:
    """Dynamic output-feedback controller of one module (eq. 45) and its certificate.

    The controller reads the measurement ``y`` of the augmented plant (for the project's
    ``position_integral`` plant ``y = [∫e, e, ė]`` with ``e = q - q_d``, rad·s, rad, rad/s) and
    outputs the acceleration command ``v`` (rad/s²):

        ẋ_c = A_c x_c + B_c y,    v = C_c x_c + D_c y.

    Attributes
    ----------
    A_c : ndarray, shape (n_c, n_c)
    B_c : ndarray, shape (n_c, n_y)
    C_c : ndarray, shape (n_u, n_c)
    D_c : ndarray, shape (n_u, n_y)
    P : ndarray, shape (n + n_c, n + n_c)
        Closed-loop Lyapunov matrix P₁ ≻ 0 of the bounded-real inequality
        ``[[A_eᵀP + P A_e, P B_e, C_eᵀ], [*, -γ I, D_eᵀ], [*, *, -γ I]] ≺ 0`` (closed-loop
        state ``x_e = [x; x_c]``).
    B_e : ndarray, shape (n + n_c, 1)
        Closed-loop input column of the disturbance acceleration w (the adaptation signal is
        ``B_eᵀ P x_e``).
    gamma : float
        H∞ bound certified by the LMI (the re-solve level ``gamma_margin · γ_min``).
    gamma_min : float
        Smallest γ of the LMI (first solve).
    hinf_norm : float
        True closed-loop H∞ norm from w, n to z, computed independently (:mod:`hdforce.hinf`).
    poles : ndarray of complex, shape (n + n_c,)
        Closed-loop eigenvalues (1/s).
    solve_time_s : float
        Wall time of both solver calls (s).
    plant : str
        ``position_integral`` or ``paper_literal``.
    fingerprint : str
        :func:`synthesis_fingerprint` of the settings the gains were made from.
    solver, cvxpy_version : str
        Provenance.
    loop : dict
        The ``loop`` section as written by ``hdforce gains`` (stability figures per module,
        :func:`hdforce.loop_stability.loop_section`); empty when the file has none.
    """

    A_c: Array
    B_c: Array
    C_c: Array
    D_c: Array
    P: Array
    gamma: float
    hinf_norm: float
    poles: NDArray[np.complex128]
    solve_time_s: float
    plant: str
    fingerprint: str
    B_e: Array = field(default_factory=lambda: np.zeros((0, 1)))
    gamma_min: float = math.nan
    solver: str = "CLARABEL"
    cvxpy_version: str = ""
    loop: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def order(self) -> int:
        """Controller order n_c."""
        return int(self.A_c.shape[0])


def _matrix_list(m: Array) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.atleast_2d(m)]


def gains_to_dict(g: Gains) -> dict[str, Any]:
    """The YAML-ready mapping that :func:`save_gains` writes."""
    return {
        "format_version": FORMAT_VERSION,
        "plant": g.plant,
        "fingerprint": g.fingerprint,
        "gamma": float(g.gamma),
        "gamma_min": float(g.gamma_min),
        "hinf_norm": float(g.hinf_norm),
        "poles": {"real": [float(p.real) for p in g.poles],
                  "imag": [float(p.imag) for p in g.poles]},
        "solve_time_s": float(g.solve_time_s),
        "solver": g.solver,
        "cvxpy_version": g.cvxpy_version,
        "A_c": _matrix_list(g.A_c),
        "B_c": _matrix_list(g.B_c),
        "C_c": _matrix_list(g.C_c),
        "D_c": _matrix_list(g.D_c),
        "P": _matrix_list(g.P),
        "B_e": _matrix_list(g.B_e),
        **({"loop": g.loop} if g.loop else {}),
    }


def save_gains(g: Gains, path: str | Path) -> None:
    """Write ``g`` as YAML (matrices as nested lists of floats, exact round trip).

    Raises
    ------
    GainsError
        The file cannot be written.
    """
    text = "# hdforce gains (hdforce gains); regenerate when controller.synthesis changes\n"
    text += yaml.safe_dump(gains_to_dict(g), sort_keys=False, default_flow_style=None,
                           width=120)
    # Written aside and renamed: a process reading the same cached file never sees half of it.
    try:
        with replaced_atomically(path) as tmp:
            tmp.write_text(text)
    except OSError as exc:
        raise GainsError(f"{path}: cannot write gains: {exc.strerror}") from None


def _matrix(data: dict[str, Any], key: str, file: str, shape: tuple[int | None, int | None]
            ) -> Array:
    if key not in data:
        raise GainsError(f"{file}: {key}: is required")
    raw = data[key]
    try:
        m = np.array(raw, dtype=float)
    except (TypeError, ValueError):
        raise GainsError(f"{file}: {key}: must be a matrix (list of lists of numbers)") from None
    if m.ndim != 2:
        raise GainsError(f"{file}: {key}: must be a matrix (list of lists of numbers)")
    for axis, want in enumerate(shape):
        if want is not None and m.shape[axis] != want:
            raise GainsError(f"{file}: {key}: has shape {m.shape[0]}x{m.shape[1]}, expected "
                             f"{shape[0] if shape[0] is not None else m.shape[0]}x"
                             f"{shape[1] if shape[1] is not None else m.shape[1]}")
    if not np.all(np.isfinite(m)):
        raise GainsError(f"{file}: {key}: has non-finite entries")
    return m


def _number(data: dict[str, Any], key: str, file: str) -> float:
    v = data.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise GainsError(f"{file}: {key}: must be a number")
    return float(v)


def load_gains(path: str | Path, config: Config | None = None) -> Gains:
    """Read and validate a gains file written by :func:`save_gains`.

    Parameters
    ----------
    path : str or Path
    config : Config, optional
        When given, the file's fingerprint must match ``config.controller.synthesis``.

    Raises
    ------
    GainsError
        One line naming the file and what is wrong (missing, malformed, bad shape, non-finite,
        or stale).
    """
    file = str(path)
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise GainsError(f"{file}: no such gains file (make one with hdforce gains)") from None
    except OSError as exc:
        raise GainsError(f"{file}: cannot read gains: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError:
        raise GainsError(f"{file}: invalid YAML") from None
    if not isinstance(data, dict):
        raise GainsError(f"{file}: must be a mapping of gains")
    if data.get("format_version") != FORMAT_VERSION:
        raise GainsError(f"{file}: format_version: expected {FORMAT_VERSION}, got "
                         f"{data.get('format_version')!r}")
    plant = data.get("plant")
    fingerprint = data.get("fingerprint")
    if not isinstance(plant, str) or not isinstance(fingerprint, str):
        raise GainsError(f"{file}: plant and fingerprint must be strings")
    A_c = _matrix(data, "A_c", file, (None, None))
    nc = A_c.shape[0]
    if A_c.shape[1] != nc:
        raise GainsError(f"{file}: A_c: must be square, has shape {A_c.shape[0]}x{A_c.shape[1]}")
    B_c = _matrix(data, "B_c", file, (nc, None))
    C_c = _matrix(data, "C_c", file, (None, nc))
    D_c = _matrix(data, "D_c", file, (C_c.shape[0], B_c.shape[1]))
    n_e = 2 * nc  # full-order controller: n_c = n
    P = _matrix(data, "P", file, (n_e, n_e))
    if not np.allclose(P, P.T, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(P).max()))):
        raise GainsError(f"{file}: P: must be symmetric")
    B_e = _matrix(data, "B_e", file, (n_e, None))
    poles_raw = data.get("poles")
    if (not isinstance(poles_raw, dict) or not isinstance(poles_raw.get("real"), list)
            or not isinstance(poles_raw.get("imag"), list)):
        raise GainsError(f"{file}: poles: must be a mapping with lists real and imag")
    try:
        re_p = np.array(poles_raw["real"], dtype=float)
        im_p = np.array(poles_raw["imag"], dtype=float)
    except (TypeError, ValueError):
        raise GainsError(f"{file}: poles: must hold numbers") from None
    if re_p.shape != (n_e,) or im_p.shape != (n_e,):
        raise GainsError(f"{file}: poles: must hold {n_e} values in real and in imag")
    poles = re_p + 1j * im_p
    if not np.all(np.isfinite(poles)):
        raise GainsError(f"{file}: poles: must hold {n_e} finite values")
    loop = data.get("loop", {})
    if not isinstance(loop, dict):
        raise GainsError(f"{file}: loop: must be a mapping (stability figures per module)")
    gamma = _number(data, "gamma", file)
    hinf = _number(data, "hinf_norm", file)
    if not (math.isfinite(gamma) and math.isfinite(hinf) and gamma > 0 and hinf > 0):
        raise GainsError(f"{file}: gamma and hinf_norm must be finite and > 0")
    gains = Gains(
        A_c=A_c, B_c=B_c, C_c=C_c, D_c=D_c, P=P, gamma=gamma, hinf_norm=hinf, poles=poles,
        solve_time_s=_number(data, "solve_time_s", file), plant=plant, fingerprint=fingerprint,
        B_e=B_e, gamma_min=float(data.get("gamma_min", math.nan)),
        solver=str(data.get("solver", "")), cvxpy_version=str(data.get("cvxpy_version", "")),
        loop=loop)
    if config is not None:
        want = synthesis_fingerprint(config.controller.synthesis)
        if fingerprint != want or plant != config.controller.synthesis.plant:
            raise GainsError(
                f"{file}: stale gains: fingerprint {fingerprint} does not match "
                f"controller.synthesis of {config.path} ({want}); regenerate with "
                f"hdforce gains --config {config.path} --out {file}")
    return gains
