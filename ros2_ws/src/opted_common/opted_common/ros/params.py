"""One generic bridge from a component's frozen config dataclass to ROS 2 parameters.

Every node builds its core from a config dataclass; this declares one parameter per field (default
= the dataclass default, description = the field's `doc` metadata) and reads them back into the
dataclass, so a config never needs per-parameter boilerplate and missing values fail at start-up.
"""
from __future__ import annotations

import dataclasses
import typing
from typing import TypeVar

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node

C = TypeVar('C')

_SCALARS = (bool, int, float, str)


def declare_config(node: Node, config_type: type[C], prefix: str = '',
                   defaults: C | None = None) -> C:
    """Declare every field of `config_type` as a parameter of `node`; return the filled config.

    A field that is itself a config dataclass (SimConfig.vehicle) becomes the parameters
    `<field>.<subfield>`. `defaults`: an instance whose values replace the dataclass defaults.
    """
    if not dataclasses.is_dataclass(config_type):
        raise TypeError(f'{config_type!r} is not a dataclass')
    hints = typing.get_type_hints(config_type)
    values = {}
    for field in dataclasses.fields(config_type):
        name = prefix + field.name
        kind = hints[field.name]
        if defaults is not None:
            default = getattr(defaults, field.name)
        elif field.default is not dataclasses.MISSING:
            default = field.default
        elif field.default_factory is not dataclasses.MISSING:
            default = field.default_factory()
        else:
            raise ValueError(f'{config_type.__name__}.{field.name}: a ROS parameter needs a '
                             'default')
        if dataclasses.is_dataclass(kind):
            values[field.name] = declare_config(node, kind, name + '.', default)
            continue
        if isinstance(default, tuple):
            default = list(default)
        elif not isinstance(default, _SCALARS):
            raise TypeError(f'{config_type.__name__}.{field.name}: unsupported type {kind!r}')
        descriptor = ParameterDescriptor(description=field.metadata.get('doc', ''))
        value = node.declare_parameter(name, default, descriptor).value
        if isinstance(default, list):
            value = tuple(value)
        elif isinstance(default, float):
            value = float(value)
        values[field.name] = value
    return config_type(**values)
