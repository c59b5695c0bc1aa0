"""Threads for the compiled kernels that release the GIL (:mod:`pipeline.compiled_march`,
:mod:`pipeline.fields.vm_cpu`): one pool per thread count, kept for the process's life, so a
training step hands its parts to waiting threads instead of starting new ones."""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

__all__ = ["run_parts"]

_POOLS: dict[int, ThreadPoolExecutor] = {}
_MAKING = threading.Lock()


def run_parts(job: Callable, parts: Sequence[tuple], threads: int) -> list:
    """``[job(*args) for args in parts]``, the parts spread over ``threads`` threads (in the
    calling thread when ``threads`` is 1 or there is one part). A job must not wait on this
    pool itself."""
    if threads <= 1 or len(parts) <= 1:
        return [job(*args) for args in parts]
    with _MAKING:
        if threads not in _POOLS:
            _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="kernel")
        pool = _POOLS[threads]
    return [f.result() for f in [pool.submit(job, *args) for args in parts]]
