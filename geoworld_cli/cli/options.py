"""Typer options generated from a stage config dataclass: each setting is declared once.

A config field declared with :func:`geoworld_cli.config.setting` becomes an option of its
command: ``--<field-name>`` (or the field's own ``flags``), its type, its real default and its
help text; a ``Literal`` shows its choices (``<paper|anticollapse>``), a ``bool`` is a
``--x/--no-x`` flag, a ``list`` a repeatable option, a ``tuple`` an option of several values.
Adding a setting to a stage is one edit: a field in its config.

    @handle_errors
    @config_options(SFTConfig)
    def sft(run: RunOpt = DEFAULT_RUN, config: ConfigOpt = None, *, given: Given) -> None:
        cfg = stage_config(SFTConfig, config, "sft", given)

The command receives ``given``: the config values typed on the command line (Typer's
parameter source tells them from defaults), so the precedence stays dataclass default <
TOML recipe (``--config``) < command line while ``--help`` shows the defaults. Choices are
checked by :func:`geoworld_cli.config.coerce` (one-line ``ConfigError``, exit 2) as for the
recipe. Only typer is imported here (``geoworld --help`` stays fast).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import inspect
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import typer

#: The keyword a generated command receives its command-line config values as.
GIVEN = "given"
CTX = "ctx"  # a command parameter of this name receives the Click context
Given = dict[str, Any]
_CTX = "_typer_ctx"


def _option_type(tp: Any) -> tuple[Any, str | None]:
    """(the type Typer parses, a metavar naming the choices or None) of a field type."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        if len(rest) != 1:
            raise TypeError(f"unsupported option type {tp!r}")
        return _option_type(rest[0])
    if origin is Literal:
        kinds = {type(a) for a in args}
        base = kinds.pop() if len(kinds) == 1 else str
        return base, "<" + "|".join(str(a) for a in args) + ">"
    if origin in (list, tuple):
        inner = [_option_type(a)[0] for a in args if a is not Ellipsis]
        return (list[inner[0]] if origin is list else tuple[tuple(inner)]), None
    if tp in (int, float, str, bool, Path) or (isinstance(tp, type) and issubclass(tp, enum.Enum)):
        return tp, None
    raise TypeError(f"unsupported option type {tp!r}")


def field_options(cls: type) -> list[tuple[str, inspect.Parameter]]:
    """(field name, the command parameter of its option) for every CLI field of ``cls``."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if "help" not in meta:
            raise TypeError(
                f"{cls.__name__}.{f.name} has no help: declare it with setting(default, help) "
                "(or setting(..., cli=False) for a recipe-only key)"
            )
        if not meta.get("cli", True):
            continue
        tp, metavar = _option_type(hints[f.name])
        flags = list(meta.get("flags") or ())
        if not flags:
            flag = "--" + f.name.replace("_", "-")
            flags = [f"{flag}/--no-{flag[2:]}" if tp is bool else flag]
        kw: dict[str, Any] = {"help": meta["help"]}
        if metavar:
            kw["metavar"] = metavar
        default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        option = typer.Option(*flags, **kw)
        param = inspect.Parameter(
            f.name,
            inspect.Parameter.KEYWORD_ONLY,
            default=default,
            annotation=Annotated[tp | None, option],  # None: a field's None default
        )
        out.append((f.name, param))
    return out


def config_options(cls: type, exclude: tuple[str, ...] = ()) -> Callable[[Callable], Callable]:
    """Decorate a command: add the options of ``cls``'s fields (less ``exclude``, which the
    command declares itself) after its own ``config`` parameter (or its first one), and call it
    with ``given`` = the fields typed on the command line (and ``ctx`` = the Click context,
    where the command declares a ``ctx`` parameter)."""

    def decorate(fn: Callable) -> Callable:
        own = [p for p in inspect.signature(fn, eval_str=True).parameters.values()]
        wants_ctx = any(p.name == CTX for p in own)
        own = [p for p in own if p.name not in (GIVEN, CTX)]
        generated = [(n, p) for n, p in field_options(cls) if n not in exclude]
        names = [n for n, _ in generated]
        clash = set(names) & {p.name for p in own}
        if clash:
            raise TypeError(f"{fn.__name__}: parameters {sorted(clash)} are also fields")
        ctx = inspect.Parameter(_CTX, inspect.Parameter.KEYWORD_ONLY, annotation=typer.Context)
        at = next((i + 1 for i, p in enumerate(own) if p.name == "config"), 1)
        params = [
            *(p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own[:at]),
            *(p for _, p in generated),
            *(p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own[at:]),
            ctx,
        ]

        @functools.wraps(fn)
        def command(**kwargs: Any) -> Any:
            context = kwargs.pop(_CTX)
            given = {}
            for name in names:
                value = kwargs.pop(name)
                if _from_command_line(context, name):
                    given[name] = value
            if wants_ctx:
                kwargs[CTX] = context
            return fn(**kwargs, given=given)

        command.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
        command.config_fields = tuple(names)  # type: ignore[attr-defined]
        command.__annotations__ = {p.name: p.annotation for p in params}
        del command.__wrapped__  # typer reads __signature__, not fn's own parameters
        return command

    return decorate


def _from_command_line(context: Any, name: str) -> bool:
    source = context.get_parameter_source(name)
    return source is not None and source.name in ("COMMANDLINE", "ENVIRONMENT")


def field_help(cls: type, name: str) -> str:
    """The help text of field ``name`` of ``cls`` (for an option a command declares itself)."""
    return {f.name: f for f in dataclasses.fields(cls)}[name].metadata["help"]


def stage_config(cls: type, config: Path | None, section: str, given: Given) -> Any:
    """``cls`` from the recipe's ``[section]`` (``--config``) updated by the command line."""
    from geoworld_cli.config import build_config, load_recipe, recipe_section

    source = str(config) if config else "config"
    values = recipe_section(load_recipe(config), section, source)
    return build_config(cls, values, given, source=source, section=section)
