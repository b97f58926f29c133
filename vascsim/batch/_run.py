"""The batch: every case on Dask (a LocalCluster or a scheduler), summaries rewritten as cases finish."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import sys
import time
import traceback
import uuid
from pathlib import Path

from recon.errors import InputError

from ._case import _record, _remove_stale, _version, run_case
from ._manifest import SUMMARY_COLUMNS, CaseSpec, parse_memory, read_manifest
from ._stages import _write_json

# =========================================================================== the batch
def _write_summary(out: Path, meta: dict, records: list[dict]) -> None:
    from recon._json import dumps

    from .._outdir import atomic_write_bytes

    counts: dict[str, int] = {}
    for r in records:
        key = r["status"] or "not run"
        counts[key] = counts.get(key, 0) + 1
    skipped = sum(1 for r in records if str(r.get("action", "")).startswith("skipped"))
    doc = {**meta, "counts": counts, "skipped_complete": skipped, "cases": records}
    atomic_write_bytes(out / "batch.json", dumps(doc).encode())
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in SUMMARY_COLUMNS})
    atomic_write_bytes(out / "batch.csv", buf.getvalue().encode())


@contextlib.contextmanager
def _lock_out(out: Path):
    import fcntl

    f = open(out / ".batch.lock", "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise InputError(f"--out {out}: another 'vascsim batch' is writing into this folder") from None
    try:
        f.write(str(os.getpid()))
        f.flush()
        yield
    finally:
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()


#: dask settings of the LocalCluster that :func:`run_batch` starts (see :func:`local_cluster`).
CLUSTER_CONFIG = {
    # memory is capped per case (RLIMIT_DATA); dask's terminate threshold stays as the backstop,
    # pausing or spilling would only stall a worker whose heap has not shrunk yet.
    "distributed.worker.memory.target": False,
    "distributed.worker.memory.spill": False,
    "distributed.worker.memory.pause": False,
    # a worker holds only the case it runs (the others wait at the scheduler), so a worker that dies
    # takes down one case; that case is retried once elsewhere (the death may not be its fault: the
    # OS out-of-memory killer, a node going away), a second death records it as failed
    "distributed.scheduler.worker-saturation": 1.0,
    "distributed.scheduler.allowed-failures": 1,
    # the statistical profiler costs about 6 % of a case's CPU time (tools/bench_batch.py) and is
    # only seen on a dashboard, which the batch does not start
    "distributed.worker.profile.enabled": False,
}


@contextlib.contextmanager
def local_cluster(workers: int, memory_limit=None):
    """A ``LocalCluster`` of ``workers`` single-threaded worker processes set up for batches
    (:data:`CLUSTER_CONFIG`), ``memory_limit`` per worker (bytes, a size string, or None for
    dask's "auto"); closed on exit."""
    import logging

    import dask
    from distributed import LocalCluster

    with dask.config.set(CLUSTER_CONFIG):
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                               memory_limit=memory_limit if memory_limit else "auto",
                               dashboard_address=None, silence_logs=logging.ERROR)
        try:
            yield cluster
        finally:
            cluster.close()


@contextlib.contextmanager
def _client(scheduler, workers, memory_limit):
    from distributed import Client

    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as e:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({type(e).__name__}: {e})") from None
        try:
            n = len(client.scheduler_info().get("workers", {}))
            yield client, {"scheduler": scheduler, "workers": n, "cluster": "external"}
        finally:
            client.close()
        return
    with local_cluster(workers, memory_limit) as cluster:
        client = Client(cluster)
        try:
            yield client, {"scheduler": cluster.scheduler_address, "workers": workers, "cluster": "local",
                           "memory_limit_per_worker_mb": round(memory_limit / 2**20, 1) if memory_limit else None}
        finally:
            client.close()


def run_batch(manifest, out, *, scheduler: str | None = None, workers: int | None = None,
              memory_limit="4GB", force: bool = False, progress: bool = True, verify: str = "hash") -> dict:
    """Run every case of ``manifest`` (a path, or a list of :class:`CaseSpec`) into ``out``.

    Parameters
    ----------
    manifest : path or list of CaseSpec
    out : path of the batch folder (created; reused for resuming)
    scheduler : address of a running dask scheduler, or None for a LocalCluster here
    workers : LocalCluster worker processes (default: min(CPUs, cases))
    memory_limit : per worker (``"4GB"``, bytes, or None for dask's "auto"); with
        ``scheduler`` it caps each case below the workers' own limits
    force : redo complete cases too
    progress : tqdm bar for the whole batch on stderr (hidden when stderr is no terminal)
    verify : ``"hash"`` (sizes and SHA-256 of outputs) or ``"size"`` when checking completeness

    Returns
    -------
    dict : the content of ``out/batch.json`` (``cases`` holds the per-case rows).

    Raises
    ------
    InputError
        Bad manifest, unusable ``out`` or scheduler. KeyboardInterrupt propagates after
        the summary of what finished has been written.
    """
    from distributed import as_completed

    cases = list(manifest) if not isinstance(manifest, (str, os.PathLike)) else read_manifest(manifest)
    if verify not in ("hash", "size"):
        raise InputError(f"verify={verify!r}; expected 'hash' or 'size'")
    mem = parse_memory(memory_limit, "--memory-limit")
    if workers is not None and int(workers) < 1:
        raise InputError(f"--workers {workers}: expected at least 1")
    if workers is not None and scheduler:
        raise InputError(f"--workers {workers} with --scheduler {scheduler}: the workers are the scheduler's; "
                         "--workers sizes the LocalCluster started without --scheduler")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    n_workers = int(workers) if workers else max(1, min(len(cases), len(os.sched_getaffinity(0))
                                                        if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))
    meta = {"vascsim": _version(), "manifest": str(manifest) if isinstance(manifest, (str, os.PathLike)) else None,
            "out": str(out.resolve()), "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "finished": None,
            "interrupted": False, "force": bool(force), "verify": verify, "engine": None}
    records: dict[str, dict] = {}
    order = [c.name for c in cases]
    by_name = {c.name: c for c in cases}

    def rows():
        return [records.get(n) or {**{k: None for k in SUMMARY_COLUMNS}, "case": n, "status": None,
                                   "action": "not run (interrupted)" if meta["interrupted"] else "pending"}
                for n in order]

    t0 = time.perf_counter()
    with _lock_out(out), _client(scheduler, n_workers, None if scheduler else mem) as (client, engine):
        meta["engine"] = engine
        _write_summary(out, meta, rows())
        futs = {}
        token = uuid.uuid4().hex
        for i, c in enumerate(cases):
            # one task group ("vascsim-case") for all cases, so the scheduler queues them (root tasks)
            f = client.submit(run_case, c, str(out.resolve()), force=force, memory_limit=mem if scheduler else None,
                              verify=verify, key=f"vascsim-case-{token}-{i}", pure=False, priority=len(cases) - i)
            futs[f] = c.name
        bar = _bar(len(cases), progress)
        last_write = 0.0
        try:
            for fut in as_completed(list(futs)):
                name = futs[fut]
                try:
                    rec = fut.result()
                except Exception as e:  # noqa: BLE001 (worker died, cancelled, ...)
                    rec = _client_side_error(by_name[name], out, e)
                records[name] = rec
                bar.update(1)
                bar.set_postfix_str(_counts_text(records.values()), refresh=False)
                if time.perf_counter() - last_write > 1.0:
                    _write_summary(out, meta, rows())
                    last_write = time.perf_counter()
        except KeyboardInterrupt:
            meta["interrupted"] = True
            client.cancel(list(futs))
            raise
        finally:
            bar.close()
            meta["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
            meta["seconds"] = round(time.perf_counter() - t0, 3)
            ran = [r for r in records.values() if r.get("action") == "ran"]
            meta["cases_ran"] = len(ran)
            meta["cases_per_minute"] = round(60.0 * len(ran) / meta["seconds"], 3) if meta["seconds"] > 0 else None
            _write_summary(out, meta, rows())
    return json.loads((out / "batch.json").read_text(encoding="utf-8"))


def _counts_text(records) -> str:
    ok = err = skip = 0
    for r in records:
        if str(r.get("action", "")).startswith("skipped"):
            skip += 1
        elif r.get("status") == "error":
            err += 1
        else:
            ok += 1
    return f"ok={ok} error={err} skipped={skip}"


def _bar(total, progress):
    from tqdm import tqdm

    return tqdm(total=total, desc="vascsim batch", unit="case", file=sys.stderr, dynamic_ncols=True,
                disable=None if progress else True)  # None: shown only on a terminal


def _client_side_error(spec: CaseSpec, out: Path, e: Exception) -> dict:
    """Row (and ``error.txt``) for a case whose task itself failed (its worker died, ...)."""
    from .._outdir import staged_output_dir

    kind = type(e).__name__
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    if kind == "KilledWorker":
        msg = f"the worker process died each time it ran this case ({msg})"
    status = {"case": spec.name, "status": "error", "error_type": kind, "error": f"{kind}: {msg}",
              "stages": {}, "quality": {}, "spec": spec.to_dict()}
    try:
        _remove_stale(out, spec.name)
        with staged_output_dir(out / spec.name, force=True) as tmp:
            Path(tmp, "error.txt").write_text(
                status["error"] + "\n\n" + "".join(traceback.format_exception(type(e), e, e.__traceback__)),
                encoding="utf-8")
            _write_json(Path(tmp) / "status.json", status)
    except OSError:
        pass
    return _record(spec, status, "ran")
