"""The README's first command: `vascsim demo` runs the whole chain on built-in data."""

import json

import pytest

from vascsim.cli import main


@pytest.mark.heavy
def test_demo_runs_the_whole_chain(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--steps", "300"]) == 0
    s = json.loads((out / "demo_summary.json").read_text())
    # 1. the built-in network: watertight, manifold, genus = its one cycle
    net = s["network"]
    assert net["watertight"] and net["manifold"] and net["genus"] == [net["graph_cycles"]] == [1]
    # 3-4. the phantom reconstruction is close to the exact phantom surface on average
    assert s["evaluation"]["distance"]["forward"]["mean"] < 1.0
    # 5. scenes load and keep a pushed wire inside
    assert s["scene"]["push"]["inside"] and s["scene"]["usd"]["validation_error_count"] == 0
    # 6. the guidewire never escapes
    assert s["harness"]["steps"] > 0 and not s["harness"]["escaped"]
    for png in ("network/surface.png", "reconstruct/surface.png", "scene/scene.png"):
        assert (out / png).stat().st_size > 10_000, png
    # the paths the stages recorded hold in the finished folder (relative to it, not to the
    # staging folder it was built in)
    ev = json.loads((out / "evaluation.json").read_text())
    assert (out / ev["surface"]).is_file() and (out / ev["reference"]).is_file()
    assert ".partial" not in json.dumps(s)
    # refuses to run over its own output without --force
    assert main(["demo", "--out", str(out)]) == 2
