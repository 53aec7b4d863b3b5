"""How a training process runs: which torch device its networks use (`resolve_device`) and how
the C library's allocator keeps freed memory (`keep_freed_memory`)."""
from __future__ import annotations

import torch


def keep_freed_memory():
    """Process-wide: glibc's malloc keeps freed memory (up to 1 GiB at the top of the heap) for
    reuse and serves blocks below 32 MiB from the heap. PPO's update frees and allocates
    activations of a few MiB on every pass (`PPOTrainer.pass_rows`); with glibc's default, adaptive
    thresholds many come back as fresh pages (~100k page faults, ~20 % of an update on one core).
    Call it from a training process's entry point; a no-op where the C library is not glibc."""
    import ctypes
    try:
        libc = ctypes.CDLL('libc.so.6')
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    m_trim_threshold, m_mmap_threshold = -1, -3          # <malloc.h>
    mallopt(m_mmap_threshold, 32 << 20)
    mallopt(m_trim_threshold, 1 << 30)


def resolve_device(name: str) -> torch.device:
    """'auto': CUDA where torch sees a GPU, else the CPU; otherwise the named torch device
    (ValueError naming it where it is malformed or torch sees no GPU for it)."""
    if name == 'auto':
        return torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ValueError(f"device '{name}': not a torch device ({exc})") from exc
    if device.type == 'cuda' and not torch.cuda.is_available():
        raise ValueError(f"device '{name}': torch sees no CUDA GPU here")
    if device.type not in ('cpu', 'cuda'):
        raise ValueError(f"device '{name}': only 'cpu' and 'cuda' are supported")
    return device
