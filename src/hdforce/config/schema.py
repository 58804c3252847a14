"""The configuration file's JSON Schema, generated from the schema dataclasses.

``docs/config.schema.json`` is this module's output (a test checks that the committed file is
current); regenerate it after a schema change with::

    .venv/bin/python -m hdforce.config.schema docs/config.schema.json

The ``constraint`` section is validated by its type's module in :mod:`hdforce.constraints`
(not by pydantic): the schema lists the types and leaves the keys to them. Checks that relate
keys to each other (joint names, ``nominal`` overrides, a control period that is a multiple of
the physics step, ...) are in :mod:`hdforce.config.core` and not expressible here.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from pydantic import TypeAdapter

from hdforce.config.core import ConfigFile
from hdforce.config.sections import ConstantSignal, OnConstraintSignal, Signal
from hdforce.constraints import REGISTRY


def json_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a configuration file."""
    schema = TypeAdapter(ConfigFile).json_schema()
    defs = schema["$defs"]
    for cls in (Signal, ConstantSignal, OnConstraintSignal):
        defs[cls.__name__] = TypeAdapter(cls).json_schema()
    signals = [{"$ref": f"#/$defs/{cls.__name__}"}
               for cls in (Signal, ConstantSignal, OnConstraintSignal)]
    task = defs["TaskSection"]["properties"]
    task["references"]["additionalProperties"] = {"oneOf": signals}
    task["references"]["description"] = "q_d of every module (rad), by module name."
    task["force"] = {"oneOf": signals[:2], "description": "f_d (N)."}
    schema["properties"]["constraint"] = {
        "type": "object",
        "properties": {"type": {"enum": sorted(REGISTRY)}},
        "required": ["type"],
        "description": "The constraint surface; its keys depend on its type (see "
                       "hdforce.constraints, one module per type).",
    }
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "hdforce configuration"
    return schema


def render() -> str:
    """:func:`json_schema` as the text of ``docs/config.schema.json``."""
    return json.dumps(json_schema(), indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Write the schema to the path given (standard output without one)."""
    args = sys.argv[1:] if argv is None else argv
    text = render()
    if args:
        with open(args[0], "w", encoding="utf-8") as out:
            out.write(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
