"""Command lines generated from config dataclasses (one flag per field, ``--help`` from docstrings).

Each field of a recipe's config dataclass becomes ``--kebab-case-name``; its type annotation gives
the parser type, its default the default, and the string literal written under the field (the
CleanRL style) its help text.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import typing
from typing import Any, Sequence, TypeVar

T = TypeVar("T")


def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` for the string literals that follow fields in the source of
    ``cls`` and of its dataclass bases (a subclass's docstring wins)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass):
            docs.update(_own_field_docs(klass))
    return docs


def _own_field_docs(cls: type) -> dict[str, str]:
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    body = ast.parse(source).body[0].body
    docs = {}
    for prev, node in zip(body, body[1:]):
        if (isinstance(prev, ast.AnnAssign) and isinstance(prev.target, ast.Name)
                and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
                and isinstance(node.value.value, str)):
            docs[prev.target.id] = " ".join(node.value.value.split())
    return docs


def _parser_type(annotation) -> tuple[Any, dict]:
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        inner = [a for a in args if a is not type(None)]
        return _parser_type(inner[0])
    if origin in (tuple, list):
        return args[0], {"nargs": "+"}
    if annotation is bool:
        return None, {"action": argparse.BooleanOptionalAction}
    return annotation, {}


def build_parser(cls: type, *, description: str | None = None,
                 choices: dict[str, Sequence] | None = None) -> argparse.ArgumentParser:
    """An ``argparse`` parser with one ``--flag`` per field of dataclass ``cls``."""
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        ptype, extra = _parser_type(hints[f.name])
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        kwargs = {"default": default, "help": docs.get(f.name, ""), **extra}
        if ptype is not None:
            kwargs["type"] = ptype
        if choices and f.name in choices:
            kwargs["choices"] = choices[f.name]
        parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, **kwargs)
    return parser


def parse_config(cls: type[T], argv: Sequence[str] | None = None, **parser_kwargs) -> T:
    """Parse ``argv`` into an instance of dataclass ``cls``."""
    args = build_parser(cls, **parser_kwargs).parse_args(argv)
    values = {}
    for f in dataclasses.fields(cls):
        v = getattr(args, f.name)
        values[f.name] = tuple(v) if isinstance(v, list) else v
    return cls(**values)


def fill_unset(config: T, defaults: dict, **updates) -> T:
    """A copy of dataclass ``config`` whose ``None`` fields take ``defaults``' values, then
    ``updates``; tuple-typed values given as lists become tuples."""
    values = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        v = defaults.get(f.name) if v is None else v
        values[f.name] = tuple(v) if isinstance(v, list) else v
    values.update(updates)
    return dataclasses.replace(config, **values)
