"""Command-line options generated from documented dataclasses (one small adapter for typer).

Each field of a dataclass becomes one ``--flag`` (the field name with dashes, or its
``metadata["flag"]``) with the field's default, and its help taken from the ``Attributes:``
section of the class docstring, so the CLI cannot drift from the config. ``metadata["cli"]`` False
leaves a field out; ``metadata["envvar"]`` names a documented ``FORGETFUL_*`` variable the user
may set instead of the flag. Tuples are given comma-separated (``--features g,l``).

:func:`command` builds a typer command whose signature is generated; the wrapped function gets
the parsed dataclass instances by keyword.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import re
import typing
from typing import Any, Callable, Optional

import typer

from ..errors import ForgetfulError


def field_docs(cls) -> dict[str, str]:
    """``{field: help}`` from the ``Attributes:`` section of ``cls``'s docstring (one sentence
    or more; continuation lines joined)."""
    doc = inspect.getdoc(cls) or ""
    out: dict[str, str] = {}
    inside, name = False, None
    for line in doc.splitlines():
        if line.strip() == "Attributes:":
            inside = True
            continue
        if not inside:
            continue
        m = re.match(r"^    (\w+): (.*)$", line)
        if m:
            name = m.group(1)
            out[name] = m.group(2).strip()
        elif line.startswith("        ") and name:
            out[name] += " " + line.strip()
        elif line.strip() and not line.startswith(" "):
            break
    # reST literals read as plain words in a terminal; a help line starts with a capital
    return {k: (lambda t: t[:1].upper() + t[1:])(re.sub(r"``([^`]*)``", r"\1", v)) for k, v in out.items()}


def cli_fields(cls) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.metadata.get("cli", True)]


def flag(f: dataclasses.Field) -> str:
    return "--" + f.metadata.get("flag", f.name.replace("_", "-"))


def _kind(tp) -> str:
    """``str``, ``int``, ``float``, ``bool``, ``optional-int``, ``strs`` or ``floats``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        inner = [a for a in args if a is not type(None)]
        if inner == [int]:
            return "optional-int"
        if len(inner) == 1 and typing.get_origin(inner[0]) is tuple:
            return _kind(inner[0])
    if origin is tuple:
        return "floats" if args and args[0] is float else "strs"
    if tp in (str, int, float, bool):
        return tp.__name__
    raise TypeError(f"no command-line form for a field of type {tp!r}")


def shown_default(value) -> str:
    """The default as ``--help`` shows it."""
    if value is None or value == "" or value == ():
        return "none"
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    return str(value)


def parameters(cls) -> list[inspect.Parameter]:
    """One keyword parameter (typer option) per CLI field of ``cls``."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    params = []
    for f in cli_fields(cls):
        kind = _kind(hints[f.name])
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        annotation = {"optional-int": Optional[int], "strs": str, "floats": str}.get(kind, hints[f.name])
        cli_default = shown_default(default) if kind in ("strs", "floats") and default not in (None, ()) else \
            ("" if kind in ("strs", "floats") else default)
        opt = typer.Option(cli_default, flag(f), help=docs.get(f.name, ""), show_default=shown_default(default),
                           envvar=f.metadata.get("envvar"), show_envvar=bool(f.metadata.get("envvar")))
        params.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=opt, annotation=annotation))
    return params


def build(cls, values: dict[str, Any]):
    """An instance of ``cls`` from the parsed options (its fields only; tuples split at commas)."""
    hints = typing.get_type_hints(cls)
    kw = {}
    for f in cli_fields(cls):
        if f.name not in values:
            continue
        v, kind = values[f.name], _kind(hints[f.name])
        if kind == "strs":
            v = tuple(p.strip() for p in str(v).split(",") if p.strip())
        elif kind == "floats":
            v = _floats(str(v), flag(f))
        kw[f.name] = v
    return cls(**kw)


def _floats(text: str, name: str) -> tuple[float, ...] | None:
    if not text.strip():
        return None
    out = []
    for part in text.split(","):
        try:
            out.append(float(part))
        except ValueError:
            raise ForgetfulError(f"{name} {text!r}: {part.strip()!r} is not a number") from None
    return tuple(out)


def command(*classes, extra: list[inspect.Parameter] = ()) -> Callable:
    """Decorate ``fn(**kw)``: typer sees one option per field of ``classes`` plus ``extra``; ``fn``
    gets ``{ClassName: instance}`` as ``configs`` and the ``extra`` values by their names."""

    def wrap(fn):
        @functools.wraps(fn)
        def cmd(**kw):
            configs = {c.__name__: build(c, kw) for c in classes}
            rest = {p.name: kw[p.name] for p in extra}
            return fn(configs=configs, **rest)

        params = [p for c in classes for p in parameters(c)] + list(extra)
        names = [p.name for p in params]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise TypeError(f"fields in more than one config: {', '.join(sorted(dup))}")
        cmd.__signature__ = inspect.Signature(params)
        cmd.__annotations__ = {}
        del cmd.__wrapped__  # typer must read the generated signature, not fn's
        return cmd

    return wrap


__all__ = ["build", "cli_fields", "command", "field_docs", "flag", "parameters", "shown_default"]
