"""One case: skipped when its outputs are complete (checked), else run into a staged folder."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import threading
import time
import traceback
from pathlib import Path


from ._manifest import PIPELINE_STAGES, STAGES, SUMMARY_COLUMNS, CaseSpec
from ._memory import _memory_cap, _peak_mb, _reset_peak, _trim_heap, _worker_memory_limit
from ._stages import _RUNNERS, _Case, _write_json

# =========================================================================== completeness
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _input_fingerprint(path: str) -> dict:
    p = Path(path)
    if p.is_file():
        return {"size": p.stat().st_size, "sha256": _sha256(p)}
    if p.is_dir():
        h = hashlib.sha256()
        size = 0
        for q in sorted(x for x in p.rglob("*") if x.is_file()):
            h.update(str(q.relative_to(p)).encode() + b"\0" + _sha256(q).encode())
            size += q.stat().st_size
        return {"size": size, "sha256": h.hexdigest(), "files": "directory"}
    return {"missing": True}


def _file_list(root: Path, *, hashes: bool = True) -> dict:
    files = {}
    for q in sorted(x for x in root.rglob("*") if x.is_file()):
        rel = q.relative_to(root).as_posix()
        if rel == "outputs.json":
            continue
        files[rel] = {"size": q.stat().st_size, **({"sha256": _sha256(q)} if hashes else {})}
    return files


def case_complete(case_dir, spec: CaseSpec, *, verify: str = "hash") -> tuple[bool, str]:
    """Whether ``case_dir`` holds the complete outputs of ``spec``; ``(ok, reason)``.

    Complete means: ``outputs.json`` is there and parses; it was written for the same case
    parameters (hash) and the same input content (size + SHA-256); every file it lists
    exists with its recorded size and (``verify="hash"``) SHA-256.
    """
    case_dir = Path(case_dir)
    man_path = case_dir / "outputs.json"
    if not case_dir.is_dir():
        return False, "no output folder"
    if not man_path.is_file():
        return False, "no outputs.json (half-written or failed)"
    try:
        man = json.loads(man_path.read_text(encoding="utf-8"))
        files = man["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return False, "outputs.json is unreadable"
    if man.get("spec_hash") != spec.spec_hash():
        return False, "case parameters changed"
    if man.get("input") != _input_fingerprint(spec.input):
        return False, "input changed"
    for rel, want in files.items():
        q = case_dir / rel
        if not q.is_file():
            return False, f"{rel} is missing"
        if q.stat().st_size != want.get("size"):
            return False, f"{rel} has {q.stat().st_size} bytes, expected {want.get('size')}"
        if verify == "hash" and _sha256(q) != want.get("sha256"):
            return False, f"{rel} content differs from its recorded SHA-256"
    return True, "complete"


def _remove_stale(out: Path, name: str) -> list[str]:
    gone = []
    for q in out.glob(f".{name}.*"):
        if q.name.endswith(".partial") or ".old" in q.name[len(name) + 1:]:
            shutil.rmtree(q, ignore_errors=True)
            gone.append(q.name)
    return gone


# =========================================================================== one case
_CASE_LOCK = threading.Lock()  # one case at a time per process: memory caps and peaks are per process


def _record(spec: CaseSpec, status: dict, action: str) -> dict:
    """Flat summary row of a case from its status dict."""
    r = {k: None for k in SUMMARY_COLUMNS}
    r.update(case=spec.name, input=spec.input, kind=spec.kind, variant=spec.variant,
             seed=spec.seed if spec.variant is not None else None, action=action)
    for k in ("status", "error_type", "error", "seconds", "cpu_seconds", "peak_mb", "memory_limit_mb", "worker"):
        r[k] = status.get(k)
    for st, v in status.get("stages", {}).items():
        r[f"stage_{st}"] = v.get("status") if isinstance(v, dict) else v
    for k, v in status.get("quality", {}).items():
        if k in r:
            r[k] = v
    return r


def run_case(spec: CaseSpec, out, *, force: bool = False, memory_limit: int | None = None,
             verify: str = "hash") -> dict:
    """Run (or skip, when complete) one case into ``out/<spec.name>``; returns its summary row.

    Never raises for a failure of the case itself: the error is in the row and in
    ``out/<case>/error.txt``. ``memory_limit`` (bytes) caps the case below the worker's
    own limit.
    """
    out = Path(out)
    case_dir = out / spec.name
    with _CASE_LOCK:
        if not force:
            ok, why = case_complete(case_dir, spec, verify=verify)
            if ok:
                try:
                    prev = json.loads((case_dir / "status.json").read_text(encoding="utf-8"))
                except (OSError, ValueError):
                    prev = {"status": "ok"}
                return _record(spec, prev, "skipped: complete")
        else:
            why = "forced"
        return _run_case_locked(spec, out, case_dir, why, memory_limit)


def _run_case_locked(spec, out, case_dir, why, memory_limit):
    from .._outdir import staged_output_dir

    out.mkdir(parents=True, exist_ok=True)
    stale = _remove_stale(out, spec.name)
    worker_limit, worker = _worker_memory_limit()
    limits = [v for v in (worker_limit, memory_limit, spec.memory_limit) if v]
    limit = min(limits) if limits else None
    t_case, cpu_case = time.perf_counter(), time.process_time()
    status: dict = {"case": spec.name, "status": None, "error_type": None, "error": None, "worker": worker,
                    "host": os.uname().nodename, "pid": os.getpid(), "redo_reason": why, "removed_stale": stale,
                    "stages": {}, "quality": {}, "spec": spec.to_dict()}
    error_text = None
    _trim_heap()
    with staged_output_dir(case_dir, force=True) as tmp:
        tmp = Path(tmp)
        c = _Case(spec, tmp)
        _reset_peak()
        peak = _peak_mb()
        failed = None
        with _memory_cap(limit) as cap:
            for name in STAGES:
                if name in PIPELINE_STAGES and name not in spec.stages:
                    status["stages"][name] = {"status": "skipped: not requested"}
                    continue
                if failed is not None:
                    status["stages"][name] = {"status": f"not run ({failed} failed)"}
                    continue
                blocked = _blocked_by(name, status["stages"], spec)
                if blocked:
                    status["stages"][name] = {"status": f"skipped: needs {blocked}"}
                    continue
                _reset_peak()
                t0 = time.perf_counter()
                try:
                    st = _RUNNERS[name](c)
                except BaseException as e:  # noqa: BLE001 (one case must never stop the batch)
                    if isinstance(e, KeyboardInterrupt):
                        raise
                    failed = name
                    st = "error"
                    status["error_type"] = type(e).__name__
                    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
                    if isinstance(e, MemoryError):
                        msg = (f"the case needs more memory than its cap of {cap['limit_mb'] or '?'} MB for the "
                               f"worker process ({cap.get('baseline_rss_mb', '?')} MB were in use when it started; "
                               f"stage {name}: {msg or 'allocation failed'})")
                    status["error"] = f"stage {name}: {type(e).__name__}: {msg}" if not isinstance(e, MemoryError) \
                        else msg
                    try:
                        error_text = "".join(traceback.format_exception(type(e), e, e.__traceback__))
                    except MemoryError:  # still under the cap: keep what can be kept
                        error_text = f"{type(e).__name__} (no traceback: out of memory formatting it)\n"
                    del e
                    c.volume = c.surface = c.scene = None
                    _trim_heap()
                stage_peak = _peak_mb()
                peaks = [p for p in (peak, stage_peak, c.details.pop("reconstruct_peak_mb", None)) if p is not None]
                peak = max(peaks) if peaks else None
                status["stages"][name] = {"status": st, "seconds": round(time.perf_counter() - t0, 3),
                                          "peak_mb": stage_peak}
            cap_info = dict(cap)
        if c.graph is not None and failed is None:
            from recon.graph_io import write_graph

            write_graph(c.graph, tmp / "graph.json")
        status["quality"] = c.quality
        status["details"] = c.details
        status["variant"] = c.drawn
        status["memory"] = cap_info
        status["memory_limit_mb"] = cap_info.get("limit_mb") or (round(limit / 2**20, 1) if limit else None)
        status["peak_mb"] = peak
        status["status"] = "error" if failed is not None else "ok"
        status["seconds"] = round(time.perf_counter() - t_case, 3)
        status["cpu_seconds"] = round(time.process_time() - cpu_case, 3)  # this process, all its threads
        if error_text is not None:
            (tmp / "error.txt").write_text(f"{status['error']}\n\n{error_text}", encoding="utf-8")
        _write_json(tmp / "status.json", status)
        if failed is None:
            _write_json(tmp / "outputs.json", {
                "case": spec.name, "spec_hash": spec.spec_hash(), "input": _input_fingerprint(spec.input),
                "vascsim": _version(),
                "files": _file_list(tmp, hashes=True)})
        c = None
    _trim_heap()
    return _record(spec, status, "ran")


def _blocked_by(name: str, stages: dict, spec: CaseSpec) -> str | None:
    """The earlier stage ``name`` needs that did not produce its output, or None."""
    needs = {"mesh": "reconstruct" if spec.kind == "volume" else None, "scene": "mesh", "harness": "scene"}
    n = needs.get(name)
    while n is not None:
        st = stages.get(n, {}).get("status", "")
        if st.startswith("skipped"):
            return n
        n = needs.get(n)
    return None


def _version() -> str:
    try:
        from .. import __version__

        return __version__
    except ImportError:  # pragma: no cover
        return "?"
