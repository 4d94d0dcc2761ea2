"""What the commands' flags share: a flag that lands in a settings field takes its help's default
and its ERRXFER_* variable from the settings model itself, so that the two cannot drift; every
other option's help shows its argparse default (`Help`). Each command is made by `command`, with
a description and examples.

Ordinary mistakes become one line (`UsageError`, or a pydantic ValidationError that `explain`
words by the flag, variable or file its value came from: `FIELDS`, filled by `setting` and
`name_field`)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

T = TypeVar("T")
_MODEL = object()  # "the model's own default"
FIELDS = "_fields"  # the parser default that maps "Model.field.path" to (flag, dest, variable)


class UsageError(Exception):
    """An ordinary mistake on the command line or in a file it names: one line, exit status 2."""


class Help(argparse.RawDescriptionHelpFormatter):
    """Examples as written; an option's help ends with its default, read from the parser (a
    settings flag's help names its model's default and variable already, `setting_help`)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "(default " in text or default in (None, False, [], argparse.SUPPRESS) or not text:
            return text
        if not action.option_strings and action.nargs not in ("?", "*"):
            return text
        return f"{text} (default {shown(default)})"


def command(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    name: str,
    help: str,
    examples: Sequence[str],
    description: str = "",
) -> argparse.ArgumentParser:
    """A command's parser: `help` in the command list, `description` (or `help`) atop its own
    help, and `examples` (command lines, each with what it does after `#`) below it."""
    width = max(len(e.split("  #")[0]) for e in examples)
    lines = []
    for e in examples:
        line, _, note = e.partition("  #")
        lines.append(f"  {line.ljust(width)}  # {note.strip()}" if note else f"  {line}")
    return sub.add_parser(
        name,
        help=help,
        description=description or help[:1].upper() + help[1:] + ".",
        epilog="examples:\n" + "\n".join(lines),
        formatter_class=Help,
    )


def bounded(
    kind: Callable[[str], T],
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
) -> Callable[[str], T]:
    """An argparse type: `kind` of the text, finite, at least `ge` (or above `gt`), at most `le`."""
    if ge is not None and le is not None:
        bound = f"in [{ge:g}, {le:g}]"
    else:
        said = [f"{op} {v:g}" for op, v in ((">=", ge), (">", gt), ("<=", le)) if v is not None]
        bound = " and ".join(said) or "finite"

    def parse(text: str) -> T:
        value = kind(text)
        number = float(value)  # type: ignore[arg-type]
        if not (
            math.isfinite(number)
            and (ge is None or number >= ge)
            and (gt is None or number > gt)
            and (le is None or number <= le)
        ):
            raise argparse.ArgumentTypeError(f"must be {bound}, got {text}")
        return value

    parse.__name__ = kind.__name__  # argparse's "invalid float value: 'x'"
    return parse


Source = tuple[str | None, str | None, str | None]  # flag, its dest, the variable


def _fields(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> dict[str, Source]:
    """The parser's FIELDS default (a group shares its parser's defaults), made if need be."""
    fields: dict[str, Source] | None = p.get_default(FIELDS)
    if fields is None:
        fields = {}
        p.set_defaults(**{FIELDS: fields})
    return fields


def name_field(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    model: type[BaseModel],
    path: str,
    flag: str | None,
    dest: str | None,
    env: str | None = None,
) -> None:
    """Say that `model`'s field `path` (dotted) comes from `flag` (given when `dest` is set), or
    else from the variable `env`: what `explain` names when that field is refused."""
    _fields(p)[f"{model.__name__}.{path}"] = (flag, dest, env)


def _loc(loc: tuple[int | str, ...]) -> list[str]:
    """A pydantic error's location without the union members' tags (constrained-float, ...)."""
    return [str(x) for x in loc if isinstance(x, int) or str(x).isidentifier()]


def _words(error: Any) -> str:
    """One pydantic error as a line's end: what was wrong, and the value."""
    kind, ctx = error["type"], error.get("ctx", {})
    bounds = {"greater_than_equal": ">=", "greater_than": ">", "less_than_equal": "<="}
    if kind in bounds or kind == "less_than":
        what = f"must be {bounds.get(kind, '<')} {shown(next(iter(ctx.values())))}"
    elif kind == "extra_forbidden":
        return "unknown field"
    elif kind == "missing":
        return "missing"
    else:
        what = error["msg"].replace("Input should be", "must be").replace("Value error, ", "")
    value = error.get("input")
    if isinstance(value, int | float) and not isinstance(value, bool):
        return f"{what}, got {shown(value)}"
    return f"{what}, got {value!r}" if isinstance(value, str) else what


def validation_text(exc: ValidationError, args: argparse.Namespace | None = None) -> str:
    """`exc` in one line: for each refused field, where its value came from (the flag that gave
    it, else its variable, else its dotted path) and what was wrong; one error per field."""
    fields: dict[str, Source] = getattr(args, FIELDS, None) or {}
    said: dict[str, str] = {}
    for error in exc.errors():
        loc = _loc(error["loc"])
        where = ".".join(loc)
        for n in range(len(loc), 0, -1):
            if (entry := fields.get(f"{exc.title}.{'.'.join(loc[:n])}")) is not None:
                flag, dest, env = entry
                rest = "".join(f".{x}" for x in loc[n:])
                if flag is not None and dest is not None and getattr(args, dest) is not None:
                    where = flag
                elif env is not None:  # the variable of the top field: the path within it
                    where = ".".join([env, *loc[1:]])
                else:
                    where = (flag or ".".join(loc[:n])) + rest
                break
        said.setdefault(where, f"{where}: {_words(error)}" if where else _words(error))
    return "; ".join(said.values())


def explain(exc: Exception, args: argparse.Namespace | None) -> tuple[str, int]:
    """The line that reports `exc`, and the exit status: 2 for an ordinary mistake, 1 else (a
    model the command does not read from its flags, variables or files refused a value: a bug)."""
    from errxfer.services.bus.metrics import MetricsUnavailable
    from errxfer.services.bus.settings import BusError, InsecureBus

    if isinstance(exc, InsecureBus):
        return f"errxfer: refusing to start: {exc}", 2
    if isinstance(exc, UsageError | BusError):
        return f"errxfer: error: {exc}", 2
    if isinstance(exc, MetricsUnavailable):
        return f"errxfer: {exc}", 2
    named = {key.split(".", 1)[0] for key in getattr(args, FIELDS, None) or {}}
    if isinstance(exc, ValidationError) and exc.title in named:  # the command's own settings
        return f"errxfer: error: {validation_text(exc, args)}", 2
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"errxfer: error: {exc.filename}: {exc.strerror or exc}", 2
    first = next(iter(str(exc).splitlines()), "")  # one line, whatever the exception says
    return (
        f"errxfer: internal error: {type(exc).__name__}: {first}"
        " (re-run with --debug for the traceback, and report it)",
        1,
    )


def from_file(path: Path, load: Callable[[Path], T]) -> T:
    """`load(path)`; a file that cannot be read, parsed or validated is a UsageError naming it
    (and, for a refused field, the field's path in the file)."""
    try:
        return load(path)
    except OSError as exc:
        raise UsageError(f"{path}: {exc.strerror or exc}") from exc
    except ValidationError as exc:
        raise UsageError(f"{path}: {validation_text(exc)}") from exc
    except ValueError as exc:  # TOMLDecodeError, JSONDecodeError, json5's
        raise UsageError(f"{path}: {exc}") from exc


def variable(model: type[BaseModel], field: str) -> str:
    """The environment variable of `model.field`: the model's env prefix and the field's name."""
    if field not in model.model_fields:
        raise KeyError(f"{model.__name__} has no field {field!r}")
    return f"{model.model_config.get('env_prefix', '')}{field}".upper()


def shown(value: object) -> str:
    """A default as it is typed on the command line: 0.999, 300 0.00523599, none, on/off."""
    if value is None or value == [] or value == {} or value == ():
        return "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list | tuple):
        return " ".join(shown(v) for v in value)
    return str(value)


def setting_help(model: type[BaseModel], field: str, text: str, default: object = _MODEL) -> str:
    """`text`, then `(default D; ERRXFER_VARIABLE)` read from `model.field` (`default`: a
    command's own default, given to its settings function, e.g. the router's mode)."""
    if default is _MODEL:
        default = model.model_fields[field].get_default(call_default_factory=True)
    return f"{text} (default {shown(default)}; {variable(model, field)})"


def setting(
    p: argparse.ArgumentParser | argparse._ArgumentGroup,
    model: type[BaseModel],
    field: str,
    *flags: str,
    help: str,
    **kwargs: Any,
) -> None:
    """A flag whose value lands in `model.field`: its dest is the field's variable (read back by
    `given`), unset it is None (the environment's value stands), its help names default and
    variable."""
    dest = variable(model, field)
    for name in model.model_fields:  # a field without a flag is set by its variable only
        _fields(p).setdefault(f"{model.__name__}.{name}", (None, None, variable(model, name)))
    p.add_argument(*flags, dest=dest, default=None, help=setting_help(model, field, help), **kwargs)
    name_field(p, model, field, flags[0], dest, dest)


def given(args: argparse.Namespace, model: type[BaseModel]) -> dict[str, Any]:
    """The fields of `model` that the command line set through `setting` flags."""
    values = {name: getattr(args, variable(model, name), None) for name in model.model_fields}
    return unset_dropped(**values)


def unset_dropped(**values: object) -> dict[str, Any]:
    """The settings a command line gave: flags left unset fall through to the environment."""
    return {k: v for k, v in values.items() if v is not None}


def pairs(values: list[str] | None, flag: str, form: str) -> dict[str, str] | None:
    """NAME=VALUE flags as {NAME: VALUE}."""
    if not values:
        return None
    bad = [v for v in values if "=" not in v]
    if bad:
        raise UsageError(f"{flag} takes {form}, got {bad[0]!r}")
    return dict(v.split("=", 1) for v in values)
