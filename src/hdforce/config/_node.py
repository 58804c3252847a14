"""YAML reading and the mapping reader that the constraint types' ``parse`` use.

The constraint section has its own schema in :mod:`hdforce.constraints` (one module per type);
:class:`Node` is the :class:`~hdforce.constraints.base.ConfigNode` it is given. Its number
checks are the schema's (:func:`hdforce.config._schema.check_number`), so the messages match.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import yaml
from pydantic_core import PydanticCustomError

from hdforce.config._schema import check_number, kind
from hdforce.errors import ConfigError

_MISSING = object()


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads ``1.0e4`` and ``1e-5`` as floats (YAML 1.2), not strings."""


_Loader.add_implicit_resolver(  # type: ignore[no-untyped-call]
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                |\.[0-9_]+(?:[eE][-+][0-9]+)?
                |[-+]?\.(?:inf|Inf|INF)
                |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."),
)


def read_yaml(text: str) -> Any:
    """Parse YAML text with floats read as in YAML 1.2 (``1e4`` is a number)."""
    return yaml.load(text, Loader=_Loader)



def number(value: Any, file: str, key: str) -> float:
    """``value`` as a finite float, or the one-line error naming ``key``."""
    try:
        return check_number(value)
    except PydanticCustomError as exc:
        raise ConfigError(file, key, str((exc.context or {})["problem"])) from None


class Node:
    """A mapping from the YAML file with its dotted path, for precise error messages."""

    def __init__(self, data: Any, key: str, file: str) -> None:
        self.key = key
        self.file = file
        if not isinstance(data, Mapping):
            raise ConfigError(file, key or "<top>", f"must be a mapping, got {kind(data)}")
        self.data: Mapping[str, Any] = data
        self.used: set[str] = set()

    def _sub(self, name: str) -> str:
        return f"{self.key}.{name}" if self.key else name

    def error(self, name: str, problem: str) -> ConfigError:
        return ConfigError(self.file, self._sub(name), problem)

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        self.used.add(name)
        if name not in self.data:
            if default is _MISSING:
                raise self.error(name, "is required")
            return default
        return self.data[name]

    def number(self, name: str, default: Any = _MISSING, *, gt: float | None = None,
               ge: float | None = None, le: float | None = None,
               lt: float | None = None) -> float:
        x = number(self.raw(name, default), self.file, self._sub(name))
        for op, bound, bad in ((">", gt, gt is not None and not x > gt),
                               (">=", ge, ge is not None and not x >= ge),
                               ("<=", le, le is not None and not x <= le),
                               ("<", lt, lt is not None and not x < lt)):
            if bad:
                raise self.error(name, f"must be {op} {bound:g}, got {x:g}")
        return x

    def string(self, name: str, default: Any = _MISSING,
               choices: Sequence[str] | None = None) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str) or not value:
            raise self.error(name, f"must be a non-empty string, got {kind(value)}")
        if choices is not None and value not in choices:
            raise self.error(name, f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    def vector(self, name: str, length: int, default: Any = _MISSING) -> tuple[float, ...]:
        value = self.raw(name, default)
        if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != length:
            raise self.error(name, f"must be a list of {length} numbers, got {kind(value)}")
        return tuple(number(v, self.file, f"{self._sub(name)}[{i}]")
                     for i, v in enumerate(value))

    def finish(self) -> None:
        """Reject keys that the schema does not know (a typo must not pass silently)."""
        unknown = sorted(set(self.data) - self.used, key=str)
        if unknown:
            raise ConfigError(self.file, self._sub(str(unknown[0])), "unknown key")
