"""What the commands' flags share: a flag that lands in a settings field takes its help's default
and its ERRXFER_* variable from the settings model itself, so that the two cannot drift."""

from __future__ import annotations

import argparse
from typing import Any

from pydantic import BaseModel

_MODEL = object()  # "the model's own default"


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
    p.add_argument(
        *flags,
        dest=variable(model, field),
        default=None,
        help=setting_help(model, field, help),
        **kwargs,
    )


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
        raise SystemExit(f"errxfer: {flag} takes {form}, got {bad[0]!r}")
    return dict(v.split("=", 1) for v in values)
