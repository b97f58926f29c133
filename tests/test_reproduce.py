"""tools/reproduce_paper.py: the evaluation plumbing, with an oracle reconstruction and for real.

The oracle stands in for the reconstruction with the phantom's own truth (its graph,
and implicit-sweep surfaces of it at three grid steps as S0, L0, L1, L2): every
measure then has a known answer (lengths and radii exact and identical in every
pose, surfaces within a grid step of each other), so the test checks the tool's
bookkeeping, tables and figures, not the reconstruction. The real quick run
(``--quick``, 2 poses) is slow and runs with VASCSIM_SLOW=1.
"""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tool():
    spec = importlib.util.spec_from_file_location("reproduce_paper", ROOT / "tools" / "reproduce_paper.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["reproduce_paper"] = mod   # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(mod)
    return mod


def _oracle(tool):
    from recon import phantom as P
    from recon.baselines import implicit_sweep

    def reconstruct(volume, *, levels=2, levelset_overrides=None, progress=None):
        # which pose: the truth whose lumen best fills the ROI's bright voxels
        best = None
        idx = np.argwhere(volume.array > 1500)[::25, ::-1]
        pts = volume.index_to_physical(idx.astype(float))
        for k in range(12):
            inside = np.mean(P.truth_sdf(pts, k) < 0.6)
            if best is None or inside > best[0]:
                best = (inside, k)
        g = P.truth_graph(best[1])
        return tool.Reconstruction(graph=g, s0=implicit_sweep(g, spacing_mm=0.4),
                                   levels=[implicit_sweep(g, spacing_mm=h) for h in (0.7, 0.55, 0.45)],
                                   seconds={"oracle": 0.0}, via="oracle (truth)")

    return reconstruct


def _run_oracle(tool, tmp_path, monkeypatch, poses):
    monkeypatch.setattr(tool, "reconstruct", _oracle(tool))
    monkeypatch.setattr(tool, "DIST_KW", {"step_mm": 0.5, "min_samples": 4000})
    out = tmp_path / "repro"
    assert tool.main(["--out", str(out), "--orientations", poses, "--no-aorta"]) == 0
    return out, json.loads((out / "results.json").read_text())


@pytest.mark.heavy
def test_oracle_run_writes_every_output(tool, tmp_path, monkeypatch, capsys):
    out, res = _run_oracle(tool, tmp_path, monkeypatch, "0,3")
    md = (out / "results.md").read_text()
    # targets: one row per line of the table, with the required keys
    assert len(res["targets"]) == 7
    for t in res["targets"]:
        assert set(t) == {"name", "paper", "ours", "target", "met"} and isinstance(t["met"], bool)
    by = {t["name"].split(" (")[0].split(",")[0]: t for t in res["targets"]}
    # perfect skeleton: lengths and radii identical over poses, all 17 x 2 measured
    rob = res["robustness"]
    assert rob["measured"] == rob["expected"] == 34
    assert rob["length_repeat"]["max_abs_diff"] < 1e-6
    assert rob["radius_repeat"]["sd"] < 1e-9
    assert rob["flow_agrees_with_truth"] == 34 and rob["flow_differs_from_first_pose"] == 0
    assert by["length variation over orientations"]["met"]
    assert by["radius 2 sigma over orientations"]["met"]
    assert by["manual corrections"]["met"]
    # surfaces of the same truth at different grid steps: far under a voxel apart
    for p in res["poses"]:
        assert p["surfaces"]["L2"]["to_S0"]["forward"]["rms"] < 0.05
        assert p["surfaces"]["S0"]["to_truth"]["forward"]["rms"] < 0.02
        assert p["surfaces"]["S0"]["to_truth"]["symmetric"]["max"] < 0.4   # crotches at a 0.4 mm grid
        # our mesher on the exact skeleton (its own error: 0.39 mm RMS when written, from sparse
        # cross-sections on curved tubes) stays under a voxel
        assert p["surfaces"]["L2_exact_skeleton"]["to_truth"]["forward"]["rms"] < 0.6
        assert 0 < p["surfaces"]["L1"]["kappa1_rms_walls"] < p["surfaces"]["L1"]["kappa1_rms"] + 1e-12
    assert by["RMS distance L2 to S0"]["met"] and by["max distance L2 to S0"]["met"]
    # neither M7 nor the clinical case ran: their rows say so and are not met
    assert not by["kappa1 RMS at L1 vs decimated S0"]["met"]
    assert not by["triangles of L1 vs S0 at RMS < 0.4 mm"]["met"]
    for name in ("fig6_bland_altman.png", "fig7_distance_levels.png"):
        assert (out / name).stat().st_size > 10_000
    assert "| measure | paper | ours | target | met |" in md and "M4" in md
    assert "done in" in capsys.readouterr().err


@pytest.mark.slow
def test_oracle_m7_studies(tool, tmp_path, monkeypatch):
    out, res = _run_oracle(tool, tmp_path, monkeypatch, "6,7")
    st = res["m7"]["studies"]
    dec = st["decimation"]
    assert len(dec) == 10 and all(a["triangles"] >= b["triangles"] for a, b in zip(dec, dec[1:]))
    assert dec[0]["triangles"] > dec[-1]["triangles"]
    lap = st["laplacian"]
    # Laplacian smoothing shrinks: the distance to the truth grows with the iterations
    assert lap[-1]["to_truth"]["forward"]["rms"] > lap[0]["to_truth"]["forward"]["rms"]
    for name in ("fig8_rms_vs_triangles.png", "fig9_kappa1_vs_triangles.png", "fig10_smoothing.png"):
        assert (out / name).stat().st_size > 10_000


def test_bad_orientations(tool, tmp_path):
    assert tool.main(["--out", str(tmp_path / "x"), "--orientations", "0,12"]) == 2
    assert tool.main(["--out", str(tmp_path / "x"), "--orientations", "a"]) == 2
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_quick_run_for_real(tool, tmp_path):
    out = tmp_path / "quick"
    assert tool.main(["--out", str(out), "--quick"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert [p["name"] for p in res["poses"]] == ["M1", "M7"]
    assert len(res["targets"]) == 7 and res["figures"]
