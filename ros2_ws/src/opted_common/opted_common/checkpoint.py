"""Self-contained model checkpoints: {'format', 'config', 'state_dict', ...extra}, written
atomically, read with `torch.load(weights_only=True)`. The teacher, camera-student and
vectorized-waypoint-student formats all go through these two functions."""
from __future__ import annotations

import ast
import dataclasses
import pickle
import zipfile

import numpy as np
import torch

from opted_common.atomic import write_atomic


def save_checkpoint(path, fmt: str, model: torch.nn.Module, extra: dict | None = None):
    """Write `model` (its dataclass `config` and tensors) and `extra` under format `fmt`."""
    payload = {'format': fmt, 'config': dataclasses.asdict(model.config),
               'state_dict': model.state_dict(), **(extra or {})}
    write_atomic(path, lambda stream: torch.save(payload, stream))


def load_payload(path, fmt: str, noun: str) -> dict:
    """The checkpoint dict at `path`, or ValueError naming the file: unreadable, or not of `fmt`
    (`noun` names the kind in the message, e.g. 'teacher')."""
    try:
        payload = torch.load(path, map_location='cpu', weights_only=True)
    except FileNotFoundError as exc:
        raise ValueError(f'{path}: no such {noun} checkpoint') from exc
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as exc:
        # torch's own message runs over many lines of advice on weights_only: say it in one
        if not zipfile.is_zipfile(path):
            why = 'not a torch.save file: not a zip archive'
        elif 'Weights only load failed' in str(exc):
            detail = [line.strip() for line in str(exc).splitlines() if line.strip()]
            why = ('holds Python objects that torch.load(weights_only=True) refuses: '
                   + next((d for d in detail if 'WeightsUnpickler' in d or 'GLOBAL' in d),
                          detail[-1]))
        else:
            why = next((line.strip() for line in str(exc).splitlines() if line.strip()),
                       type(exc).__name__)
        raise ValueError(f'{path}: not a readable {noun} checkpoint ({why})') from exc
    if not isinstance(payload, dict) or payload.get('format') != fmt:
        raise ValueError(f"{path}: not an OPTED {noun} checkpoint (field 'format')")
    return payload


def rng_to_payload(rng: np.random.Generator) -> dict:
    """A numpy Generator's state as a checkpoint entry that loads with `weights_only`."""
    # PCG64's state holds 128-bit integers: keep its repr (a plain string loads weights_only).
    return {'raw': repr(rng.bit_generator.state)}


def rng_from_payload(payload: dict) -> np.random.Generator:
    """The Generator `rng_to_payload` saved."""
    rng = np.random.default_rng()
    rng.bit_generator.state = ast.literal_eval(payload['raw'])
    return rng
