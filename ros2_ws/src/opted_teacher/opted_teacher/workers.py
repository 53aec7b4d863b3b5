"""The process's worker threads for batch-parallel work, each with one torch thread.

torch and the numba kernels release the GIL, so parts of a batch given to these threads run on
separate cores. Lambda drives parts of a label batch in them; PPO runs row shards of its rollout
forward and of its update's forward and backward in them (`ppo.PPOTrainer`). One torch thread per
worker: on this 2-core machine two single-threaded parts run faster than one part over torch's
two intra-op threads (measured in `ppo.PPOTrainer.update`), and the teacher's fused token kernels
(`fused.TokenPool`) run where the calling thread has one torch thread.
"""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import torch

_POOL: tuple[ThreadPoolExecutor, int] | None = None
_POOL_LOCK = threading.Lock()
_WORKER = threading.local()


def worker_pool(workers: int) -> ThreadPoolExecutor:
    """The process's worker threads (at least `workers`), each with one torch thread. The
    threads are started here and the calling thread's torch thread count is put back afterwards:
    torch.set_num_threads sets the count of the thread calling it and the default new threads
    take, so setting 1 in each worker leaves the caller's count alone but not the default. A
    larger pool replaces a smaller one (whose idle threads stay, calls in flight keep it)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None or _POOL[1] < workers:
            threads = torch.get_num_threads()
            pool = ThreadPoolExecutor(workers, thread_name_prefix='opted-worker')
            started = threading.Barrier(workers)
            for f in [pool.submit(_single_threaded, started) for _ in range(workers)]:
                f.result()
            torch.set_num_threads(threads)
            _POOL = (pool, workers)
        return _POOL[0]


def in_worker() -> bool:
    """True in one of the pool's threads (work submitted from there must run inline: the pool
    may have no idle thread to take it)."""
    return getattr(_WORKER, 'active', False)


def run_parts(fn, parts: list) -> list:
    """[fn(part) for part in parts], the parts in worker threads (inline for one part or when
    called from a worker); results in the parts' order."""
    if len(parts) == 1 or in_worker():
        return [fn(part) for part in parts]
    pool = worker_pool(len(parts))
    return [f.result() for f in [pool.submit(fn, part) for part in parts]]


def _single_threaded(started: threading.Barrier):
    torch.get_num_threads()     # a thread takes the default count at its first call; then 1
    torch.set_num_threads(1)
    _WORKER.active = True
    started.wait(timeout=60)    # each of the pool's threads runs this once: all are started
