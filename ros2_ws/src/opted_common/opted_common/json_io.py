"""JSON files of results: atomic writes of dicts, lists, numbers, numpy values and dataclasses,
with infinities kept (as the strings "inf" / "-inf", which JSON lacks) and NaN as null."""
from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Mapping

import numpy as np

from opted_common.atomic import write_text_atomic


def _jsonable(value):
    """Plain JSON types; inf as the string "inf" (JSON has no infinity), NaN as null."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        if math.isnan(value):
            return None
        if math.isinf(value):
            return 'inf' if value > 0 else '-inf'
    return value


def _from_json(value):
    if value in ('inf', '-inf'):
        return float(value)
    if isinstance(value, dict):
        return {k: _from_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_from_json(v) for v in value]
    return value


def write_json(path: str | os.PathLike, payload) -> None:
    """Atomically write dicts, lists, numbers, numpy values and dataclasses (e.g. SceneResults)."""
    write_text_atomic(path, json.dumps(_jsonable(payload), indent=2, allow_nan=False) + '\n')


def read_json(path: str | os.PathLike):
    """Read a `write_json` file back, turning "inf" strings into float infinities again."""
    return _from_json(json.loads(Path(path).read_text(encoding='utf-8')))
