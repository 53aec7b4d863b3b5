"""Command-line flags generated from config dataclasses: one definition per option (the field,
its default and its `doc` metadata), the flag `--<prefix><field-name>` with the doc as its help.
The command-line twin of `opted_common.ros.params.declare_config`."""
from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import Iterable, Mapping

_SCALARS = (bool, int, float, str)


def _fields(config_type: type, names: Iterable[str] | None) -> list[dataclasses.Field]:
    if not dataclasses.is_dataclass(config_type):
        raise TypeError(f'{config_type!r} is not a dataclass')
    fields = {f.name: f for f in dataclasses.fields(config_type)}
    if names is None:
        return list(fields.values())
    unknown = [n for n in names if n not in fields]
    if unknown:
        raise ValueError(f'{config_type.__name__} has no field {unknown[0]!r}')
    return [fields[n] for n in names]


def flag_name(prefix: str, name: str) -> str:
    return '--' + (prefix + name).replace('_', '-')


def add_config_flags(parser, config_type: type, names: Iterable[str] | None = None, *,
                     prefix: str = '', defaults: Mapping | None = None,
                     choices: Mapping[str, Iterable] | None = None,
                     unset_default: bool = False):
    """Add one flag per field of `config_type` (all of them, or `names`) to `parser` (or an
    argument group). Booleans become `--x / --no-x`. `defaults` replaces a field's default,
    `choices` lists a field's allowed values. `unset_default`: every flag defaults to None
    (not given), for options whose default depends on another flag (`given_values`)."""
    hints = typing.get_type_hints(config_type)
    defaults, choices = dict(defaults or {}), dict(choices or {})
    for field in _fields(config_type, names):
        if field.name in defaults:
            default = defaults[field.name]
        elif field.default is not dataclasses.MISSING:
            default = field.default
        else:
            raise ValueError(f'{config_type.__name__}.{field.name}: a flag needs a default')
        kind = hints[field.name]
        kind = kind if kind in _SCALARS else type(default)
        if kind not in _SCALARS:
            raise TypeError(f'{config_type.__name__}.{field.name}: no flag for type {kind!r}')
        doc = field.metadata.get('doc', '')
        shown = None if unset_default else default
        extra = {'choices': tuple(choices[field.name])} if field.name in choices else {}
        if kind is bool:
            parser.add_argument(flag_name(prefix, field.name), dest=prefix + field.name,
                                action=argparse.BooleanOptionalAction, default=shown, help=doc)
        else:
            parser.add_argument(flag_name(prefix, field.name), dest=prefix + field.name,
                                type=kind, default=shown, help=doc, **extra)


def config_values(args: argparse.Namespace, config_type: type,
                  names: Iterable[str] | None = None, prefix: str = '') -> dict:
    """{field: value} of the flags `add_config_flags` added, as parsed."""
    return {f.name: getattr(args, prefix + f.name) for f in _fields(config_type, names)}


def given_values(args: argparse.Namespace, config_type: type,
                 names: Iterable[str] | None = None, prefix: str = '') -> dict:
    """The flags of `add_config_flags(..., unset_default=True)` that were given."""
    return {k: v for k, v in config_values(args, config_type, names, prefix).items()
            if v is not None}
