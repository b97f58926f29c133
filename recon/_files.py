"""Files and folders that appear whole or not at all.

Every writer of the project goes through these: a file is written under a temporary name in its
own folder and renamed into place (``os.replace`` is atomic on one file system), and an output
folder is built as a hidden ``.NAME.XXXX.partial`` sibling that replaces ``NAME`` only when
everything in it succeeded.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from .errors import InputError

__all__ = ["staged_output_dir", "atomic_path", "atomic_write_bytes", "atomic_write_text"]


@contextlib.contextmanager
def staged_output_dir(out, *, force: bool = False):
    """Yield a temporary folder beside ``out``; on success it replaces ``out``.

    Refuses a non-empty ``out`` unless ``force``. On any exception the temporary
    folder is removed and ``out`` is left as it was.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise InputError(f"--out {out}: directory is not empty (use --force to replace it)")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    except OSError as e:        # a parent that is a file, no permission, a read-only disk
        up = next((q for q in out.parents if q.exists()), None)
        why = f"{up} is a file, not a folder" if up is not None and not up.is_dir() else (e.strerror or str(e))
        raise InputError(f"--out {out}: cannot create it ({why})") from None
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        old = out.with_name(f".{out.name}.old{os.getpid()}")
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)


@contextlib.contextmanager
def atomic_path(path, *, suffix: str | None = None):
    """Yield a temporary path in ``path``'s folder (ending in ``suffix``, default ``path``'s own
    suffix, for writers that choose the format by it); it replaces ``path`` when the block ends
    without an exception, and is removed otherwise."""
    path = Path(path)
    suffix = path.suffix if suffix is None else suffix
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{suffix}")
    try:
        yield tmp
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    os.replace(tmp, path)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary name in the same folder."""
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(data)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` through a temporary name in the same folder."""
    atomic_write_bytes(path, text.encode("utf-8"))
