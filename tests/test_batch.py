"""Cohort batches on Dask (vascsim.batch) and the graph variants they draw (recon.variants).

The batch test runs one small manifest twice with a 2-worker LocalCluster: first as a
subprocess killed (SIGKILL) mid-run, then resumed in-process. The manifest holds graphs
from recon.examples, seeded variants, a small synthetic CTA tube (reconstructed, with a
noise variant and its truth graph), a corrupt file, a missing file and a case that needs
more memory than its limit.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from recon.errors import GraphError, InputError
from recon.examples import demo_graph, torus, y_junction
from recon.graph_io import graph_to_dict, write_graph
from recon.variants import (VariantSpec, add_stenosis, branch_direction, jitter_angles, noisy_volume,
                            random_variant, rotate_subtree, scale_radii)

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))


# =========================================================================== variants
def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0))))


def test_variant_is_reproducible_from_its_seed():
    g = demo_graph()
    spec = VariantSpec(radius_scale=(0.8, 1.2), stenosis=(0.3, 0.6), angle_jitter_deg=6.0)
    a, da = random_variant(g, spec, [7, 0])
    b, db = random_variant(g, spec, [7, 0])
    c, dc = random_variant(g, spec, [7, 1])
    assert json.dumps(graph_to_dict(a)) == json.dumps(graph_to_dict(b))
    assert da == db
    assert json.dumps(graph_to_dict(a)) != json.dumps(graph_to_dict(c))
    # the input is untouched
    assert json.dumps(graph_to_dict(g)) == json.dumps(graph_to_dict(demo_graph()))
    # one stream per kind of change: switching the jitter off keeps the other draws
    _, dn = random_variant(g, VariantSpec(radius_scale=(0.8, 1.2), stenosis=(0.3, 0.6)), [7, 0])
    assert dn["radius_scale"] == da["radius_scale"] and dn["stenosis"] == da["stenosis"]
    assert 0.8 <= da["radius_scale"] <= 1.2 and 0.3 <= da["stenosis"]["severity"] <= 0.6


def test_stenosis_is_a_cosine_dip_of_the_stated_depth_and_length():
    g = y_junction()
    b0 = g.branches[1]
    r0 = float(b0.radii[0])  # constant-radius daughter
    out = add_stenosis(g, 1, severity=0.5, position=0.5, length_mm=10.0)
    b = out.branches[1]
    s = b.arclength()
    centre = 0.5 * b0.length
    assert b.length == pytest.approx(b0.length, rel=1e-12)  # resampled on the same polyline
    d = np.cross(b.points - b.points[0], b0.points[-1] - b0.points[0])
    assert np.abs(d).max() < 1e-9  # straight branch stays straight
    assert b.radii.min() == pytest.approx(0.5 * r0, rel=1e-12)
    assert s[np.argmin(b.radii)] == pytest.approx(centre, abs=1e-9)
    u = (s - centre) / 5.0
    expected = r0 * (1 - 0.5 * np.where(np.abs(u) < 1, 0.5 * (1 + np.cos(np.pi * u)), 0.0))
    assert np.abs(b.radii - expected).max() < 1e-12
    assert ((np.abs(u) < 1).sum()) >= 15  # the window is sampled whatever the input spacing
    for bid in (0, 2):
        assert np.array_equal(out.branches[bid].radii, g.branches[bid].radii)
    with pytest.raises(GraphError, match="branch=99"):
        add_stenosis(g, 99, severity=0.5)
    with pytest.raises(InputError, match="severity"):
        add_stenosis(g, 1, severity=1.0)


def test_rotating_a_subtree_changes_its_joint_angle_only():
    g = y_junction(60.0)
    d_before = branch_direction(g, 0, 1)
    r = rotate_subtree(g, 0, 1, angle_deg=12.0)
    assert _angle_deg(d_before, branch_direction(r, 0, 1)) == pytest.approx(12.0, abs=1e-9)
    # in the bifurcation plane: the angle to the other daughter grows or shrinks by 12 degrees
    a0 = _angle_deg(branch_direction(g, 0, 1), branch_direction(g, 0, 2))
    a1 = _angle_deg(branch_direction(r, 0, 1), branch_direction(r, 0, 2))
    assert abs(a1 - a0) == pytest.approx(12.0, abs=1e-9)
    assert np.array_equal(r.nodes[0], g.nodes[0])
    for bid in (0, 2):
        assert np.array_equal(r.branches[bid].points, g.branches[bid].points)
    assert r.branches[1].length == pytest.approx(g.branches[1].length, rel=1e-12)
    assert np.array_equal(r.branches[1].radii, g.branches[1].radii)
    # a branch on a cycle through its joint has no separate far side
    with pytest.raises(GraphError, match="cycle"):
        rotate_subtree(torus(), 0, 0, angle_deg=5.0)


def test_angle_jitter_stays_within_its_bound_and_keeps_the_anatomy():
    g = demo_graph()
    out, log = jitter_angles(g, 5.0, np.random.default_rng(3))
    done = [e for e in log if "angle_deg" in e]
    assert done and all(abs(e["angle_deg"]) <= 5.0 for e in done)
    assert any("skipped" in e for e in log)  # branches of the ring cannot be rotated alone
    assert out.summary() == {**g.summary(), "total_length_mm": out.summary()["total_length_mm"]}
    assert out.total_length() == pytest.approx(g.total_length(), rel=1e-9)
    for bid, b in g.branches.items():
        assert np.array_equal(out.branches[bid].radii, b.radii)


def test_radius_scale_and_noise():
    g = scale_radii(y_junction(), 1.25)
    assert np.allclose(g.branches[0].radii, 1.25 * y_junction().branches[0].radii)
    from _vessel_volumes import straight_tube

    vol, _ = straight_tube(radius=1.5, length_mm=8.0)
    a = noisy_volume(vol, noise_sd=10.0, seed=4)
    b = noisy_volume(vol, noise_sd=10.0, seed=4)
    assert np.array_equal(a.array, b.array) and not np.array_equal(a.array, vol.array)
    assert np.std(a.array - vol.array) == pytest.approx(10.0, rel=0.1)


# =========================================================================== manifest
def test_manifest_csv_and_toml_agree_and_errors_name_the_row(tmp_path):
    from vascsim.batch import read_manifest

    write_graph(y_junction(), tmp_path / "y.json")
    (tmp_path / "m.csv").write_text("case,input,levels,variants,seed,radius_scale,stenosis\n"
                                    "a,y.json,1,,,,\n"
                                    "b,y.json,1,2,5,0.9:1.1,0.2:0.4\n")
    (tmp_path / "m.toml").write_text('[defaults]\nlevels = 1\n\n[[case]]\ncase = "a"\ninput = "y.json"\n\n'
                                     '[[case]]\ncase = "b"\ninput = "y.json"\nvariants = 2\nseed = 5\n'
                                     'radius_scale = [0.9, 1.1]\nstenosis = [0.2, 0.4]\n')
    c1, c2 = read_manifest(tmp_path / "m.csv"), read_manifest(tmp_path / "m.toml")
    assert [c.name for c in c1] == ["a", "b_v000", "b_v001"]
    assert [c.spec_hash() for c in c1] == [c.spec_hash() for c in c2]
    assert c1[1].variant_seed == [5, 0] and c1[2].variant_seed == [5, 1]
    bad = {"unknown column": "case,input,colour\na,y.json,red\n",
           "already used": "case,input\na,y.json\na,y.json\n",
           "noise_sd applies to volume": "case,input,noise_sd\na,y.json,3\n",
           "levels='x'; expected an integer": "case,input,levels\na,y.json,x\n"}
    for msg, text in bad.items():
        (tmp_path / "bad.csv").write_text(text)
        with pytest.raises(InputError, match=msg) as e:
            read_manifest(tmp_path / "bad.csv")
        assert "bad.csv" in str(e.value)


def test_memory_cap_turns_an_oversized_allocation_into_memory_error():
    from vascsim.batch import _memory_cap

    with _memory_cap(200 << 20) as info:
        assert info["mechanism"] == "RLIMIT_DATA"
        with pytest.raises(MemoryError):
            np.ones(400 << 17)  # 400 MiB of float64
    a = np.ones(400 << 17)  # the limit is lifted again
    assert a.nbytes == 400 << 20


# =========================================================================== the batch
SLOW = "slow"


def _write_inputs(d: Path):
    from _vessel_volumes import straight_tube

    from recon.graph import VascularGraph
    from recon.volume import write_volume

    write_graph(y_junction(), d / "y.json")
    write_graph(torus(), d / "torus.json")
    write_graph(demo_graph(), d / "demo.json")
    (d / "broken.json").write_text('{"units": "mm", "branches": [{"id": 0, "source": 0')
    vol, truth = straight_tube(radius=2.0, spacing=(0.5, 0.5, 0.5), length_mm=16.0)
    write_volume(vol, d / "tube.npz")
    t = VascularGraph()
    p, _r = truth[0]
    a, b = t.add_node(p[0]), t.add_node(p[-1])
    t.add_branch(a, b, p, 2.0)
    write_graph(t.validate(), d / "tube_truth.json")
    rows = [
        # the slow case first, so that it is still running when the first run is killed
        f"{SLOW},demo.json,2,mjcf,800,mesh scene,,,,,,,,,",
        "y,y.json,1,mjcf,100,,30,,,,,,,,",
        "ring,torus.json,1,mjcf,100,,30,,,,,,,,",
        "yv,y.json,1,mjcf,100,mesh scene,,2,7,0.8:1.2,0.3:0.5,5,,,",
        "yrep,y.json,1,mjcf,100,mesh scene,,1,7,0.8:1.2,0.3:0.5,5,,,",
        "tube,tube.npz,1,mjcf,100,,30,1,3,,,,4:8,tube_truth.json,",
        "broken,broken.json,1,mjcf,100,,,,,,,,,,",
        "missing,nothere.json,1,mjcf,100,,,,,,,,,,",
        "hungry,demo.json,5,mjcf,100,mesh,,,,,,,,,500MB",
    ]
    header = ("case,input,levels,formats,push_steps,stages,harness_steps,variants,seed,radius_scale,stenosis,"
              "angle_jitter_deg,noise_sd,truth,memory_limit")
    (d / "cohort.csv").write_text(header + "\n" + "\n".join(rows) + "\n")
    return d / "cohort.csv"


def _complete(out: Path) -> set[str]:
    # pathlib's "*" also matches hidden names: a staging folder (".case.xxxx.partial") that got
    # its outputs.json just before the kill is not a finished case
    return {p.parent.name for p in out.glob("*/outputs.json") if not p.parent.name.startswith(".")}


def _partials(out: Path) -> set[str]:
    return {p.name.split(".")[1] for p in out.glob(".*.partial")}


@pytest.fixture(scope="module")
def resumed_batch(tmp_path_factory):
    """Run the cohort, SIGKILL it mid-run, damage one finished case, then resume it in-process."""
    import psutil

    from vascsim.cli import main

    d = tmp_path_factory.mktemp("cohort")
    manifest = _write_inputs(d)
    out = d / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    # own process group, so the batch and its workers can be frozen together while the folder is read
    proc = subprocess.Popen([sys.executable, "-m", "vascsim", "batch", str(manifest), "--out", str(out),
                             "--workers", "2", "--memory-limit", "2GB", "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, cwd=str(d),
                            start_new_session=True)
    group = os.getpgid(proc.pid)

    def mid_run():  # >= 2 cases finished and >= 1 being written
        return len(_complete(out)) >= 2 and bool(_partials(out))

    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                pytest.fail("the batch finished before it could be interrupted:\n" + proc.stdout.read().decode())
            if mid_run():
                os.killpg(group, signal.SIGSTOP)
                if mid_run():
                    break
                os.killpg(group, signal.SIGCONT)
            time.sleep(0.02)
        else:
            pytest.fail("the first batch made no progress")
        children = psutil.Process(proc.pid).children(recursive=True)
        proc.send_signal(signal.SIGKILL)  # the batch process itself; its workers must notice and go
        proc.wait(30)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(group, signal.SIGCONT)
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
        proc.stdout.close()
    # the worker processes exit with their parent (no orphans left holding the folder)
    gone, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, f"worker processes outlived the killed batch: {alive}"

    complete = _complete(out)
    half = _partials(out)
    assert len(complete) >= 2 and half and not (half & complete)
    stamp = {c: (out / c / "outputs.json").stat().st_mtime_ns for c in complete}
    damaged = sorted(complete - {"broken", "missing", "hungry"})[0]
    stl = out / damaged / "mesh" / "surface.stl"
    stl.write_bytes(stl.read_bytes()[: stl.stat().st_size // 2])

    before = set(psutil.Process().children(recursive=True))
    rc = main(["batch", str(manifest), "--out", str(out), "--workers", "2", "--memory-limit", "2GB",
               "--no-progress"])
    leftover = []
    for p in psutil.Process().children(recursive=True):
        with contextlib.suppress(psutil.Error):
            if p not in before and p.status() != psutil.STATUS_ZOMBIE \
                    and "resource_tracker" not in " ".join(p.cmdline()):  # multiprocessing's, lives with us
                leftover.append(p)
    doc = json.loads((out / "batch.json").read_text())
    return {"rc": rc, "doc": doc, "rows": {r["case"]: r for r in doc["cases"]}, "out": out, "complete": complete,
            "half": half, "stamp": stamp, "damaged": damaged, "leftover": leftover}


@pytest.mark.heavy
def test_resume_skips_complete_cases_and_redoes_half_written_ones(resumed_batch):
    b = resumed_batch
    rows, out = b["rows"], b["out"]
    assert not b["leftover"], f"cluster processes left running: {b['leftover']}"
    kept = b["complete"] - {b["damaged"]}
    assert kept, "no finished case to skip"
    for c in kept:
        if rows[c]["status"] == "error":
            continue  # failed cases have no outputs.json; never counted complete
        assert rows[c]["action"] == "skipped: complete", c
        assert (out / c / "outputs.json").stat().st_mtime_ns == b["stamp"][c]
    # the damaged one failed its hash check and was rebuilt
    assert rows[b["damaged"]]["action"] == "ran"
    from vascsim.batch import case_complete, read_manifest

    specs = {c.name: c for c in read_manifest(out.parent / "cohort.csv")}
    assert case_complete(out / b["damaged"], specs[b["damaged"]]) == (True, "complete")
    # the half-written ones were redone and their temporary folders are gone
    for c in b["half"]:
        assert rows[c]["action"] == "ran", c
        assert rows[c]["status"] == ("error" if c in ("broken", "missing", "hungry") else "ok"), c
        assert json.loads((out / c / "status.json").read_text())["removed_stale"], c
    assert not list(out.glob(".*.partial"))
    assert b["doc"]["skipped_complete"] == len([c for c in kept if rows[c]["status"] != "error"])
    # a case whose file is truncated later is not complete any more
    x = out / "y" / "graph.json"
    data = x.read_bytes()
    x.write_bytes(data[:-1] + b" ")
    ok, why = case_complete(out / "y", specs["y"])
    assert not ok and "SHA-256" in why
    x.write_bytes(data)
    assert case_complete(out / "y", specs["y"])[0]


@pytest.mark.heavy
def test_failures_are_recorded_and_the_others_finish(resumed_batch):
    rows, out = resumed_batch["rows"], resumed_batch["out"]
    assert resumed_batch["rc"] == 1  # some cases failed
    assert rows["broken"]["status"] == "error" and rows["broken"]["error_type"] == "GraphError"
    assert "not valid JSON" in (out / "broken" / "error.txt").read_text()
    assert rows["missing"]["status"] == "error" and "no such file" in rows["missing"]["error"]
    hungry = rows["hungry"]
    assert hungry["status"] == "error" and hungry["error_type"] == "MemoryError"
    assert "needs more memory than its cap" in hungry["error"] and hungry["memory_limit_mb"] <= 500 / 1.048576
    assert (out / "hungry" / "error.txt").is_file() and not (out / "hungry" / "outputs.json").exists()
    good = [c for c in rows if c not in ("broken", "missing", "hungry")]
    assert len(good) == 7
    for c in good:
        r = rows[c]
        assert r["status"] == "ok", (c, r["error"], (out / c / "error.txt").read_text()[-3000:]
                                                  if (out / c / "error.txt").is_file() else None)
        assert r["watertight"] is True and r["manifold"] is True and r["genus_match"] is True, c
        assert r["stage_mesh"] == "ok" and r["stage_scene"].startswith("ok"), c
        assert r["lumen_proxies"] > 0 and r["wall_proxies"] > 0, c
        assert r["seconds"] > 0 and r["peak_mb"] > 0 and r["cpu_seconds"] > 0, c
    assert rows["ring"]["genus"] == 1 and rows["y"]["genus"] == 0
    # the harness check ran where there is a wire and was left out where the vessel has no open end
    for c in ("y", "tube_v000"):
        assert rows[c]["stage_harness"] == "ok" and 1 <= rows[c]["harness_steps"] <= 30, c
        assert rows[c]["harness_escaped"] is False and isinstance(rows[c]["harness_reached"], bool), c
        assert (out / c / "harness" / "summary.json").is_file()
    assert rows["ring"]["stage_harness"].startswith("skipped: the scene has no guidewire")
    assert rows["yv_v000"]["stage_harness"] == "skipped: not requested"
    assert rows["tube_v000"]["stage_reconstruct"] == "ok" and rows["tube_v000"]["topology_match"] is True
    status = json.loads((out / "tube_v000" / "status.json").read_text())
    assert 4.0 <= status["variant"]["noise_sd"] <= 8.0
    # the summaries agree
    with open(out / "batch.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [t["case"] for t in table] == [r["case"] for r in resumed_batch["doc"]["cases"]]
    assert {t["case"]: t["status"] for t in table} == {c: r["status"] for c, r in rows.items()}
    assert resumed_batch["doc"]["engine"]["workers"] == 2


@pytest.mark.heavy
def test_batch_variants_are_reproducible(resumed_batch):
    out = resumed_batch["out"]
    a = (out / "yv_v000" / "graph.json").read_bytes()
    assert a == (out / "yrep_v000" / "graph.json").read_bytes()  # same seed and index, another row
    assert a != (out / "yv_v001" / "graph.json").read_bytes()
    sa = json.loads((out / "yv_v000" / "status.json").read_text())["variant"]
    assert sa["seed"] == [7, 0] and "stenosis" in sa and "angle_jitter" in sa
    g, drawn = random_variant(y_junction(), VariantSpec(radius_scale="0.8:1.2", stenosis="0.3:0.5",
                                                        angle_jitter_deg=5), [7, 0])
    assert drawn["radius_scale"] == sa["radius_scale"]


def test_existing_scheduler_runs_and_reruns_skip(tmp_path):
    """--scheduler: the cases go to a cluster that someone else started; a rerun skips them all."""
    import logging

    from distributed import LocalCluster

    from recon.examples import straight_tube
    from vascsim.batch import run_batch

    write_graph(straight_tube(), tmp_path / "tube.json")
    write_graph(y_junction(), tmp_path / "y.json")
    (tmp_path / "m.toml").write_text('[defaults]\nlevels = 1\nstages = "mesh"\n\n'
                                     '[[case]]\ninput = "tube.json"\n\n'
                                     '[[case]]\ninput = "y.json"\nvariants = 2\nradius_scale = [0.9, 1.1]\n')
    out = tmp_path / "out"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, memory_limit="1GB",
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster:
        doc = run_batch(tmp_path / "m.toml", out, scheduler=cluster.scheduler_address, memory_limit="800MB",
                        progress=False)
        again = run_batch(tmp_path / "m.toml", out, scheduler=cluster.scheduler_address, memory_limit="800MB",
                          progress=False)
    assert doc["engine"]["cluster"] == "external" and doc["engine"]["workers"] == 1
    rows = doc["cases"]
    assert [r["case"] for r in rows] == ["tube", "y_v000", "y_v001"]
    assert len({r["worker"] for r in rows}) == 1 and rows[0]["worker"].startswith("tcp://")
    for r in rows:
        assert r["status"] == "ok" and r["action"] == "ran"
        assert r["stage_scene"] == "skipped: not requested" and r["watertight"] is True
        assert r["memory_limit_mb"] == pytest.approx(800e6 / 2**20, abs=0.1)  # below the worker's own cap
    assert all(r["action"] == "skipped: complete" for r in again["cases"]) and again["skipped_complete"] == 3
