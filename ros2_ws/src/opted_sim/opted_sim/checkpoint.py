"""Self-contained model checkpoints: {'format', 'config', 'state_dict', ...extra}, written
atomically, read with `torch.load(weights_only=True)`. The teacher, camera-student and
vectorized-waypoint-student formats all go through these two functions."""
from __future__ import annotations

import dataclasses
import pickle

import torch

from opted_sim.atomic import write_atomic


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
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as exc:
        raise ValueError(f'{path}: not a readable {noun} checkpoint: {exc}') from exc
    if not isinstance(payload, dict) or payload.get('format') != fmt:
        raise ValueError(f"{path}: not an OPTED {noun} checkpoint (field 'format')")
    return payload
