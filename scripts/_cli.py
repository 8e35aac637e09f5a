"""Shared command-line parsing for the scripts: a dataclass of arguments becomes flags.

Each field ``some_name: T = default`` becomes ``--some-name`` (``bool`` fields are
store-true flags), and the docstring under the field becomes its ``--help`` text.
Supported types: ``str``, ``int``, ``float``, ``bool`` and their ``| None`` forms.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
from typing import Any, TypeVar

T = TypeVar("T")

#: The Gymnasium id of each task name the scripts accept.
TASKS: dict[str, str] = {"pour": "sst/Pour-v0", "scoop": "sst/Scoop-v0"}


def task_env_id(task: str) -> str:
    """The Gymnasium id of ``--task``, or an exit naming the tasks there are."""
    if task not in TASKS:
        raise SystemExit(f"--task {task!r} is unknown; use one of {list(TASKS)}.")
    return TASKS[task]

_TYPES = {"str": str, "int": int, "float": float}


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of the dataclass ``cls``."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for a, b in zip(body, body[1:]):
        if (
            isinstance(a, ast.AnnAssign)
            and isinstance(a.target, ast.Name)
            and isinstance(b, ast.Expr)
            and isinstance(b.value, ast.Constant)
        ):
            docs[a.target.id] = str(b.value.value)
    return docs


def parse_dataclass_args(cls: type[T], description: str | None, argv: list[str] | None = None) -> T:
    """Parse ``argv`` (default: ``sys.argv[1:]``) into an instance of the dataclass ``cls``."""
    parser = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    docs = field_docs(cls)
    for field in dataclasses.fields(cls):
        flag = "--" + field.name.replace("_", "-")
        kind = field.type if isinstance(field.type, str) else field.type.__name__
        kind = kind.replace(" | None", "").replace("None | ", "")
        help_text = docs.get(field.name, "")
        if kind == "bool":
            parser.add_argument(flag, action="store_true", help=help_text)
        elif kind in _TYPES:
            default: Any = field.default
            parser.add_argument(flag, type=_TYPES[kind], default=default, help=help_text)
        else:  # pragma: no cover - guards against a new field type
            raise TypeError(f"unsupported argument type {field.type!r} for --{field.name}")
    return cls(**vars(parser.parse_args(argv)))


def check_at_least(args: Any, minimums: dict[str, int], *, seed: str | None = None) -> None:
    """Exit naming the first option of ``args`` below its minimum.

    Args:
        args: The parsed arguments (a dataclass instance).
        minimums: ``{field_name: minimum}``, e.g. ``{"frames": 1}`` for ``--frames``.
        seed: A field holding a numpy seed, which must lie in ``[0, 2**32)``.
    """
    for name, low in minimums.items():
        value = getattr(args, name)
        if value < low:
            raise SystemExit(f"--{name.replace('_', '-')} must be at least {low}; got {value}")
    if seed is not None and not 0 <= getattr(args, seed) < 2**32:
        value = getattr(args, seed)
        raise SystemExit(f"--{seed.replace('_', '-')} must be at least 0 and below 2**32 (numpy's seed range); got {value}")
