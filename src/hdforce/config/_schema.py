"""The building blocks of the configuration schema and the translation of pydantic's errors.

The schema is the configuration dataclasses themselves: pydantic (v2) validates a plain
dataclass through a :class:`pydantic.TypeAdapter`, reading the ``Annotated`` metadata of its
fields (``NUM``, ``Gt(0)``, ...) and its ``__pydantic_config__`` (unknown keys forbidden).
The validators here give the project's own messages; :func:`validate` turns the first
pydantic error into the one-line :class:`~hdforce.errors.ConfigError`
``<file>: <dotted.key>: <problem>``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, TypeVar

from pydantic import BeforeValidator, ConfigDict, TypeAdapter, ValidationError
from pydantic_core import PydanticCustomError

from hdforce.errors import ConfigError

T = TypeVar("T")

#: ``__pydantic_config__`` of every schema dataclass: a typo must not pass silently.
FORBID = ConfigDict(extra="forbid")


def kind(value: Any) -> str:
    """A short description of a YAML value for an error message."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"boolean {value}"
    if isinstance(value, (int, float)):
        return f"number {value}"
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, Sequence):
        return f"a list of {len(value)}"
    return type(value).__name__


def _fail(problem: str) -> PydanticCustomError:
    return PydanticCustomError("hdforce", "{problem}", {"problem": problem})


def check_number(value: Any) -> float:
    """A finite number (int or float, not bool) as float, or the project's error."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(f"must be a number, got {kind(value)}")
    try:
        x = float(value)
    except OverflowError:
        raise _fail(f"must be finite, got an integer of {len(str(value))} digits") from None
    if not math.isfinite(x):
        raise _fail(f"must be finite, got {x}")
    return x


def _integer(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(f"must be an integer, got {kind(value)}")
    return value


def _boolean(value: Any) -> bool:
    if not isinstance(value, bool):
        raise _fail(f"must be true or false, got {kind(value)}")
    return value


def _string(value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise _fail(f"must be a non-empty string, got {kind(value)}")
    return value


def _optional_string(value: Any) -> str | None:
    if value is not None and (not isinstance(value, str) or not value):
        raise _fail(f"must be a non-empty string or null, got {kind(value)}")
    return value


def _mapping(value: Any) -> Any:
    if not isinstance(value, Mapping):
        raise _fail(f"must be a mapping, got {kind(value)}")
    return value


def _name(value: Any) -> str:
    name = _string(value)
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", name):
        raise _fail(f"must be letters, digits and _ starting with a letter (it names ROS "
                    f"topics), got {name!r}")
    return name


def _is_list(value: Any) -> bool:
    return isinstance(value, Sequence) and not isinstance(value, str)


def number_list(length: int) -> BeforeValidator:
    """A list of exactly ``length`` numbers (each element then validated as ``NUM``)."""
    def check(value: Any) -> Any:
        if not _is_list(value) or len(value) != length:
            raise _fail(f"must be a list of {length} numbers, got {kind(value)}")
        return value
    return BeforeValidator(check)


def non_empty_list(what: str) -> BeforeValidator:
    """A non-empty list of ``what``."""
    def check(value: Any) -> Any:
        if not _is_list(value) or not value:
            raise _fail(f"must be a non-empty list of {what}")
        return value
    return BeforeValidator(check)


def sequence(what: str, most: int) -> BeforeValidator:
    """A list of at most ``most`` ``what``."""
    def check(value: Any) -> Any:
        if not _is_list(value):
            raise _fail(f"must be a list of {what}, got {kind(value)}")
        if len(value) > most:
            raise _fail(f"at most {most} {what}, got {len(value)}")
        return value
    return BeforeValidator(check)


NUM = BeforeValidator(check_number)
INT = BeforeValidator(_integer)
BOOL = BeforeValidator(_boolean)
STR = BeforeValidator(_string)
OPT_STR = BeforeValidator(_optional_string)
MAP = BeforeValidator(_mapping)
NAME = BeforeValidator(_name)

#: A finite number. Bounds go before the validator (``Annotated[float, Gt(0), NUM]``): the
#: validator then runs first and the bound lands on the float itself (``exclusiveMinimum`` in
#: the JSON Schema).
Number = Annotated[float, NUM]


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _bound(op: str, ctx: Mapping[str, Any], name: str, value: Any) -> str:
    return f"must be {op} {_fmt(ctx[name])}, got {_fmt(value)}"


def _problem(err: Mapping[str, Any]) -> tuple[str, bool]:
    """The project's wording of one pydantic error; True when it is about a key itself."""
    kind_, ctx, value = err["type"], err.get("ctx") or {}, err.get("input")
    if kind_ == "hdforce":
        return str(ctx["problem"]), False
    if kind_ == "missing":
        return "is required", True
    if kind_ in ("unexpected_keyword_argument", "extra_forbidden"):
        return "unknown key", True
    if kind_ in ("dataclass_type", "dict_type", "model_type"):
        return f"must be a mapping, got {kind(value)}", False
    if kind_ == "greater_than":
        return _bound(">", ctx, "gt", value), False
    if kind_ == "greater_than_equal":
        return _bound(">=", ctx, "ge", value), False
    if kind_ == "less_than":
        return _bound("<", ctx, "lt", value), False
    if kind_ == "less_than_equal":
        return _bound("<=", ctx, "le", value), False
    if kind_ == "literal_error":
        choices = re.findall(r"'([^']*)'", str(ctx.get("expected", "")))
        return f"must be one of {', '.join(choices)}; got {value!r}", False
    return str(err["msg"]), False


def dotted(prefix: str, loc: Sequence[int | str]) -> str:
    """``prefix`` and a pydantic location as the dotted key (``a.b[0].c``)."""
    key = prefix
    for part in loc:
        if isinstance(part, int):
            key = f"{key}[{part}]"
        else:
            key = f"{key}.{part}" if key else str(part)
    return key


def config_error(exc: ValidationError, file: str, prefix: str) -> ConfigError:
    """The first error of ``exc`` as one line naming the file and the dotted key."""
    err = exc.errors(include_url=False)[0]
    problem, _ = _problem(err)
    return ConfigError(file, dotted(prefix, err["loc"]) or "<top>", problem)


def validate(adapter: TypeAdapter[T], data: Any, file: str, prefix: str) -> T:
    """``data`` validated by ``adapter``; :class:`ConfigError` names ``prefix`` + the key."""
    try:
        return adapter.validate_python(data)
    except ValidationError as exc:
        raise config_error(exc, file, prefix) from None


def adapter(cls: type[T]) -> TypeAdapter[T]:
    """A cached :class:`TypeAdapter` of a schema dataclass."""
    found = _ADAPTERS.get(cls)
    if found is None:
        found = _ADAPTERS[cls] = TypeAdapter(cls)
    return found


_ADAPTERS: dict[Any, TypeAdapter[Any]] = {}



def _nullable_list(value: Any) -> Any:
    if value is not None and not _is_list(value):
        raise _fail(f"must be a list of centers, got {kind(value)}")
    return value


NULLABLE_LIST = BeforeValidator(_nullable_list)
