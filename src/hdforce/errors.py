"""Every error that hdforce raises on purpose.

Each error's message is one line that says what went wrong and where (file, key, topic,
joint), so that a command-line entry point can print ``str(error)`` and exit non-zero
without a traceback.
"""

from __future__ import annotations


def first_line(exc: BaseException | str) -> str:
    """The first non-empty line of an error's message ('' when it has none)."""
    lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
    return lines[0] if lines else ""


class HdforceError(Exception):
    """Base class of every error hdforce raises on purpose."""


class ConfigError(HdforceError):
    """A configuration file is missing, malformed or has an invalid value.

    The message names the file, the dotted key and the problem, e.g.
    ``config/config_a.yaml: robot.modules[0].gear_ratio: must be > 0, got -1``.
    """

    def __init__(self, file: str, key: str, problem: str) -> None:
        self.file = file
        self.key = key
        self.problem = problem
        where = f"{file}: {key}" if key else file
        super().__init__(f"{where}: {problem}")


class SynthesisError(HdforceError):
    """The LMI synthesis is infeasible or the solver failed."""


class GainsError(HdforceError):
    """A gains file is missing, malformed or does not match its configuration."""


class BagError(HdforceError):
    """A bag is missing, truncated, foreign or holds a type the typestore does not know."""


class SimulationError(HdforceError):
    """The physics cannot be built from a configuration or diverged."""
