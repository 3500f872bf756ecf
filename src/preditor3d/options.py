"""Command-line options made from the stages' config dataclasses, so each default and each help text
lives once: in the dataclass field and the docstring under it (nerfstudio's habit, without its
dependency).

The CLI names which fields it exposes, under which flag and with which parser (ranges are the CLI's:
they say what a user may type); the default, the help text and, for a ``Literal`` field, the allowed
values come from the dataclass. :func:`from_args` builds the config back from the parsed arguments.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import typing
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Callable, Sequence


@dataclass(frozen=True)
class Opt:
    """One option made from a config field: ``flag`` (default ``--field-name``), an argparse ``type``
    that parses and range-checks, and text added after the field's docstring."""

    field: str
    flag: str | None = None
    type: Callable[[str], Any] | None = None
    metavar: str | None = None
    extra_help: str = ""


@lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (a string statement right after its annotation)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):  # no source (frozen app): options still work, without help
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for stmt, nxt in zip(body, body[1:] + [None]):
            if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name) and isinstance(nxt, ast.Expr)
                    and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str)):
                docs[stmt.target.id] = " ".join(nxt.value.value.split())
    return docs


def default_of(cls: type, name: str) -> Any:
    """A field's default value (calling its default factory)."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    raise ValueError(f"{cls.__name__}.{name} has no default")


def _choices(cls: type, name: str) -> tuple | None:
    hint = typing.get_type_hints(cls).get(name)
    while typing.get_origin(hint) is typing.Union or type(hint).__name__ == "UnionType":  # Optional[Literal]
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        hint = args[0] if len(args) == 1 else None
    return typing.get_args(hint) if typing.get_origin(hint) is typing.Literal else None


def _finite_float(text: str) -> float:
    v = float(text)
    if v != v or v in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def _parser_of(cls: type, name: str) -> Callable[[str], Any] | None:
    """int, a finite float or str from the field's annotation (Optional unwrapped)."""
    hint = typing.get_type_hints(cls).get(name)
    if typing.get_origin(hint) is typing.Union or type(hint).__name__ == "UnionType":
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        hint = args[0] if len(args) == 1 else None
    return {int: int, float: _finite_float, str: str}.get(hint)


def _is_bool(cls: type, name: str) -> bool:
    return typing.get_type_hints(cls).get(name) is bool


def add_options(parser: argparse._ActionsContainer, cls: type, opts: Sequence[Opt | str], dest_prefix: str = ""
                ) -> None:
    """Add one option per entry of ``opts`` (a field name or an :class:`Opt`) with the field's default
    and docstring. A bool field defaulting to True becomes ``--no-<name>``; to False, ``--<name>``."""
    docs = field_docs(cls)
    for o in opts:
        o = Opt(o) if isinstance(o, str) else o
        default = default_of(cls, o.field)
        doc = docs.get(o.field, "").replace("``", "").rstrip(".")
        dest = dest_prefix + o.field
        text = (doc + (f"; {o.extra_help}" if o.extra_help else "")).replace("%", "%%")
        if _is_bool(cls, o.field):
            flag = o.flag or ("--no-" if default else "--") + o.field.replace("_", "-")
            parser.add_argument(flag, dest=dest, action="store_false" if default else "store_true",
                                help=f"{text} (on unless {flag} is given)" if default else text)
            continue
        flag = o.flag or "--" + o.field.replace("_", "-")
        choices = _choices(cls, o.field)
        shown = "off" if default is None else default
        kind = o.type or (None if choices else _parser_of(cls, o.field))
        parser.add_argument(flag, dest=dest, default=default, type=kind, choices=choices,
                            metavar=o.metavar or (None if choices else o.field.upper()),
                            help=f"{text} (default: {shown})")


def option_values(cls: type, args: argparse.Namespace, dest_prefix: str = "") -> dict[str, Any]:
    """``{field: value}`` for every field of ``cls`` that ``args`` carries (under ``dest_prefix``)."""
    return {f.name: getattr(args, dest_prefix + f.name) for f in dataclasses.fields(cls)
            if hasattr(args, dest_prefix + f.name)}


def from_args(cls: type, args: argparse.Namespace, dest_prefix: str = "", **overrides: Any) -> Any:
    """The config ``cls`` with every field that ``args`` carries (under ``dest_prefix``), plus
    ``overrides``; other fields keep their defaults."""
    return cls(**(option_values(cls, args, dest_prefix) | overrides))
