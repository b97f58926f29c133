"""A case's memory: its cap under the worker's limit, its peak, the heap given back."""

from __future__ import annotations

import contextlib
import gc

from recon._memory import peak_rss_mb as _peak_mb  # noqa: F401 (the case runner)
from recon._memory import proc_status_kb as _proc_status_kb
from recon._memory import reset_peak as _reset_peak  # noqa: F401


# =========================================================================== memory
def _trim_heap() -> None:
    gc.collect()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


@contextlib.contextmanager
def _memory_cap(limit_bytes: int | None):
    """Cap this process's data segment so its resident size stays under ``limit_bytes``.

    The soft ``RLIMIT_DATA`` becomes the current data size plus the room left below
    the limit (``limit - current RSS``); allocations past it raise ``MemoryError`` in
    the allocating thread. Yields a dict with what was set (``None`` values when no
    cap could be set). The previous limit is restored on exit.
    """
    info = {"limit_mb": None, "mechanism": None}
    if not limit_bytes:
        yield info
        return
    try:
        import resource
    except ImportError:  # pragma: no cover (not POSIX)
        yield info
        return
    data_kb, rss_kb = _proc_status_kb("VmData"), _proc_status_kb("VmRSS")
    old = resource.getrlimit(resource.RLIMIT_DATA)
    if data_kb is None or rss_kb is None:
        yield info
        return
    room = max(int(limit_bytes) - rss_kb * 1024, 16 << 20)
    soft = data_kb * 1024 + room
    if old[1] != resource.RLIM_INFINITY:
        soft = min(soft, old[1])
    try:
        resource.setrlimit(resource.RLIMIT_DATA, (soft, old[1]))
    except (ValueError, OSError):
        yield info
        return
    info.update(limit_mb=round(limit_bytes / 2**20, 1), mechanism="RLIMIT_DATA",
                room_mb=round(room / 2**20, 1), baseline_rss_mb=round(rss_kb / 1024, 1))
    try:
        yield info
    finally:
        resource.setrlimit(resource.RLIMIT_DATA, old)


def _worker_memory_limit() -> tuple[int | None, str]:
    """(bytes a case may bring this worker process to, worker address) under dask, else (None, "local").

    That is the worker's memory limit times dask's terminate fraction (the nanny restarts a worker
    above it), less 5 % for memory the cap cannot see (shared libraries mapped during the case).
    """
    try:
        from distributed import get_worker

        w = get_worker()
    except (ImportError, ValueError):
        return None, "local"
    lim = getattr(getattr(w, "memory_manager", None), "memory_limit", None) or getattr(w, "memory_limit", None)
    if not lim:
        return None, str(w.address)
    import dask

    frac = dask.config.get("distributed.worker.memory.terminate", None)
    frac = float(frac) if frac else 1.0
    return int(lim * min(frac, 1.0) * 0.95), str(w.address)
