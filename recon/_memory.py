"""The process's peak resident memory, as the stages and the batch report it (Linux ``/proc``;
``getrusage`` elsewhere)."""

from __future__ import annotations

__all__ = ["proc_status_kb", "reset_peak", "peak_rss_mb"]


def proc_status_kb(key: str) -> int | None:
    """A ``/proc/self/status`` field in kB (``VmRSS``, ``VmHWM``, ...), or None."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def reset_peak() -> None:
    """Start a new peak (``VmHWM``) from the current resident size, where the kernel allows it."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def peak_rss_mb() -> float | None:
    """The peak resident size since the last :func:`reset_peak` (MB), or None."""
    kb = proc_status_kb("VmHWM")
    if kb is None:
        try:
            import resource

            kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        except Exception:  # pragma: no cover
            return None
    return round(kb / 1024.0, 1)
