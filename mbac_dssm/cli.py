"""Command lines generated from config dataclasses (one flag per field, ``--help`` from docstrings).

Each field of a recipe's config dataclass becomes ``--kebab-case-name``; its type annotation gives
the parser type (``Literal[...]`` gives the choices), its default the default, and the string
literal written under the field (the CleanRL style) its help text.

Presets: a recipe may pass ``defaults_for(partial) -> dict``. The command line is then read twice:
once for the fields that choose a preset (``--env``, ``--preset``, ...), and once more with the
preset's values as the parser's defaults, so that ``--help`` and ``--print-config`` show the value
every field will really have for that env and preset::

    python recipes/train_mbac.py --env pendulum-state --preset cpu --help
    python recipes/train_mbac.py --env pendulum-state --print-config

We keep this small module rather than tyro or hydra: it reads the same field docstrings and
``Literal`` choices as tyro, adds preset-aware defaults (which neither gives without a config
tree), and keeps the recipes free of a second config language.
"""
from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import inspect
import json
import math
import sys
import textwrap
import typing
from typing import Any, Callable, Literal, Sequence, TypeVar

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
    if origin is Literal:
        return type(args[0]), {"choices": list(args)}
    if origin in (tuple, list):
        inner, extra = _parser_type(args[0])  # names may be none (`--freeze` alone: none)
        return inner, {**extra, "nargs": "*" if inner is str else "+"}
    if annotation is bool:
        return None, {"action": argparse.BooleanOptionalAction}
    return annotation, {}


def field_choices(cls: type, name: str) -> tuple | None:
    """The ``Literal`` choices of field ``name`` of dataclass ``cls`` (None if it has none)."""
    return _parser_type(typing.get_type_hints(cls)[name])[1].get("choices")


def _default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends ``(default: ...)`` unless the field's docstring already says its default in words
    (``"(default: the saved one)"``, where the parser's value is a ``None`` placeholder)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        return text if "(default:" in text else super()._get_help_string(action)


Groups = tuple[tuple[str, str, tuple[str, ...]], ...]
"""a config's flags by what they shape: ``(title, one-line heading, field names)`` in order"""


def merge_groups(*parts: Groups) -> Groups:
    """Groups of several configs as one (a subclass's fields join its base's groups of the same
    title; a heading left empty keeps the first one)."""
    merged: dict[str, tuple[str, list[str]]] = {}
    for groups in parts:
        for title, heading, names in groups:
            old_heading, old_names = merged.get(title, ("", []))
            merged[title] = (old_heading or heading, [*old_names, *names])
    return tuple((title, heading, tuple(names)) for title, (heading, names) in merged.items())


def grouped_fields(cls: type) -> list[tuple[str, str, list[str]]]:
    """The fields of dataclass ``cls`` in its ``FLAG_GROUPS`` (names it lacks dropped), and
    those in no group under ``other``."""
    names = [f.name for f in dataclasses.fields(cls)]
    groups, seen = [], set()
    for title, heading, members in getattr(cls, "FLAG_GROUPS", ()):
        members = [n for n in members if n in names and n not in seen]
        seen.update(members)
        if members:
            groups.append((title, heading, members))
    rest = [n for n in names if n not in seen]
    if rest:
        groups.append(("other", "", rest))
    return groups


def build_parser(cls: type, *, description: str | None = None, defaults: dict | None = None,
                 add_help: bool = True) -> argparse.ArgumentParser:
    """An ``argparse`` parser with one ``--flag`` per field of dataclass ``cls``, in the
    sections of its ``FLAG_GROUPS``; ``defaults`` replace the dataclass' own defaults (a
    preset's values). Of ``description`` (a recipe's docstring) only the first paragraph is
    shown: the rest (examples, outputs) is the recipes page's."""
    summary = " ".join(description.strip().split("\n\n")[0].split()) if description else None
    parser = argparse.ArgumentParser(description=summary, add_help=add_help,
                                     usage="%(prog)s [--flag value ...] (--help: the flags by "
                                           "section)", formatter_class=_HelpFormatter)
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    defaults = defaults or {}
    for title, heading, names in grouped_fields(cls):
        group = parser.add_argument_group(title, heading or None)
        for name in names:
            ptype, extra = _parser_type(hints[name])
            default = defaults.get(name, _default(fields[name]))
            kwargs = {"default": default, "help": docs.get(name, ""), **extra}
            if ptype is not None:
                kwargs["type"] = ptype
            group.add_argument("--" + name.replace("_", "-"), dest=name, **kwargs)
    return parser


def _to_config(cls: type[T], args: argparse.Namespace) -> T:
    values = {}
    for f in dataclasses.fields(cls):
        v = getattr(args, f.name)
        values[f.name] = tuple(v) if isinstance(v, list) else v
    return cls(**values)


def parse_config(cls: type[T], argv: Sequence[str] | None = None, *,
                 defaults_for: Callable[[Any], dict] | None = None,
                 description: str | None = None) -> T:
    """Parse ``argv`` into an instance of dataclass ``cls``.

    ``defaults_for(partial_config)`` returns the preset's values for the env, preset, ... that
    the command line chose (see the module docstring). ``--print-config`` prints the resulting
    config as JSON and exits.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    defaults = {}
    if defaults_for is not None:
        first, _ = build_parser(cls, add_help=False).parse_known_args(argv)
        partial = _to_config(cls, first)
        if hasattr(partial, "device"):
            check_device(partial.device)
        try:
            defaults = defaults_for(partial)
        except ValueError as error:  # no preset for this env, ...
            raise ConfigError(str(error)) from None
    parser = build_parser(cls, description=description, defaults=defaults)
    parser.add_argument("--print-config", action="store_true",
                        help="print the effective config (after the preset) as JSON, in the "
                             "sections of --help, and exit")
    args = parser.parse_args(argv)
    printing = args.__dict__.pop("print_config")
    config = _to_config(cls, args)
    if printing:
        values = dataclasses.asdict(config)
        print(json.dumps({title: {n: values[n] for n in names}
                          for title, _, names in grouped_fields(cls)}, indent=2))
        raise SystemExit(0)
    return config


def given_flags(cls: type, argv: Sequence[str]) -> dict[str, Any]:
    """``{field: value}`` for only the flags of ``cls`` that ``argv`` names (e.g. a recipe's
    ``--stage-args`` passed on to another config)."""
    names = [f.name for f in dataclasses.fields(cls)]
    parser = build_parser(cls, defaults={n: argparse.SUPPRESS for n in names})
    parser.exit_on_error = False
    args = vars(parser.parse_args(list(argv)))
    return {k: tuple(v) if isinstance(v, list) else v for k, v in args.items()}


def config_from_dict(cls: type[T], values: dict) -> T:
    """Rebuild a config saved with ``dataclasses.asdict`` (lists back to tuples); a saved key the
    class no longer has, or a field the saved config lacks, raises ``ValueError`` naming it
    (except the fields in the class' ``ADDED_FIELDS``, added since: they take their defaults,
    and those in its ``REMOVED_FIELDS``, removed since: a saved value equal to the one the code
    now always uses is dropped, any other is refused, naming the flag)."""
    names = {f.name for f in dataclasses.fields(cls)}
    added = set(getattr(cls, "ADDED_FIELDS", ()))
    removed = dict(getattr(cls, "REMOVED_FIELDS", {}))
    values = dict(values)
    for name, kept in removed.items():
        if name in values and name not in names:
            saved = values.pop(name)
            if saved != kept:
                raise ValueError(f"this run used {flag(name)} {saved}, which was removed (the code "
                                 f"now always runs it as {kept}): continue it with the version "
                                 f"that wrote it")
    unknown, missing = sorted(set(values) - names), sorted(names - set(values) - added)
    if unknown or missing:
        raise ValueError(f"saved config does not match {cls.__name__}: unknown fields {unknown}, "
                         f"missing fields {missing}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


class ConfigError(ValueError):
    """A config that cannot run (a missing base checkpoint, sizes that do not fit, ...); the
    recipes print it as one ``error:`` line (:func:`error_boundary`)."""


def flag(name: str) -> str:
    """The command-line flag of config field ``name``."""
    return "--" + name.replace("_", "-")


def check_fields(cfg, *, non_negative: Sequence[str] = (), positive: Sequence[str] = (),
                 unit: Sequence[str] = (), open_unit: Sequence[str] = ()) -> None:
    """The checks every recipe's config shares, before anything is built: every integer field
    (and every entry of an integer tuple, e.g. widths) is at least 1, or at least 0 when in
    ``non_negative``; every float is finite, ``> 0`` in ``positive``, ``>= 0`` in
    ``non_negative``, in ``[0, 1]`` in ``unit``, in ``(0, 1]`` in ``open_unit``.

    Raises:
        ConfigError: naming the first flag whose value is out of range.
    """
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        value, name = getattr(cfg, f.name), flag(f.name)
        kind, _ = _parser_type(hints[f.name])
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if v is None or isinstance(v, (bool, str)):
                continue
            if kind is int:
                low = 0 if f.name in non_negative else 1
                if v < low:
                    raise ConfigError(f"{name} must be at least {low}, got {v}")
            elif kind is float:
                if not math.isfinite(v):
                    raise ConfigError(f"{name} must be a finite number, got {v}")
                if f.name in positive and not v > 0:
                    raise ConfigError(f"{name} must be positive, got {v}")
                if f.name in non_negative and v < 0:
                    raise ConfigError(f"{name} must be at least 0, got {v}")
                if f.name in unit and not 0 <= v <= 1:
                    raise ConfigError(f"{name} must lie in [0, 1], got {v}")
                if f.name in open_unit and not 0 < v <= 1:
                    raise ConfigError(f"{name} must lie in (0, 1], got {v}")
        if kind in (int, float) and isinstance(value, tuple) and not value:
            raise ConfigError(f"{name} needs at least one value")


def check_device(device: str) -> None:
    """Refuse a ``--device`` torch cannot parse or this machine does not have."""
    if device == "auto":
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise ConfigError(f"--device {device!r} is not a torch device (cpu, cuda, cuda:1, "
                          f"auto)") from None
    if dev.type == "cuda" and (not torch.cuda.is_available() or (
            dev.index is not None and dev.index >= torch.cuda.device_count())):
        raise ConfigError(f"--device {device}: no such CUDA device on this machine")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"--device {device}: only cpu and cuda are supported")


@contextlib.contextmanager
def error_boundary(*expected: type[BaseException], note: Callable[[BaseException], str] | None
                   = None):
    """Turn the package's own errors (``ConfigError`` and ``expected``) into argparse's one-line
    ``error: ...`` and exit code 2, with ``note(error)`` appended when given (e.g. the last good
    checkpoint); any other exception keeps its traceback."""
    try:
        yield
    except (ConfigError, *expected) as error:
        extra = note(error) if note is not None else ""
        message = " ".join(f"{error} {extra}".split())
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2) from None
