"""Navigation through sharp turns (vascsim.navigation.Driver on scenes.build scenes, query mode).

Truth: a side branch leaving a straight vessel at 65 degrees, with the straight continuation as the
wrong way; the tip has to be turned into the side branch at the joint and must not take the
straight branch (its centreline is the x axis: the tip stays off it once past the joint).

Known limit (``test_basilar_tip_of_the_demo_network``, strict xfail): the 0.035" preset's 45-degree
bend is spread over its 30 mm soft tip (a radius of curvature of ~38 mm), so at a 62-degree
T-junction into 1.3 mm vessels (the demo network's basilar tip) the tip cannot point into either
branch; retracting and retrying with another roll, and sweeping every roll while creeping in (tried,
not kept), do not get it in. A more sharply shaped tip (a wire option of ``scenes``) would.

Step rejection (``test_thin_wire_stays_inside_at_a_65_degree_side_branch``): with the old 0.014"
preset (a solid 0.356 mm nitinol shaft along the whole wire) at the scene's 1 ms step, the tip's
last bending joints swung back and forth while the tip was held about 8 mm into the side branch,
and without step rejection a point near the joint was pushed about 0.4 mm through the side
branch's wall at step 1257 (native mode too). The preset's tapered distal core (a tenth of the
shaft's EI over its distal 140 mm) and the drive that rolls the tip's rest bend instead of the
whole wire take away the pressed swing: without step rejection
(``test_thin_wire_without_step_rejection_reaches_the_side_branch``) the wire now reaches the end
of the side branch at 1 ms, staying inside with at most 0.1 mm of penetration, and in native mode
(MuJoCo's own contacts) it stays inside as well. Step rejection stays on by default.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("warp")

from recon.graph import VascularGraph  # noqa: E402
from vascsim.harness import PenaltyParams  # noqa: E402
from vascsim.navigation import DriveParams  # noqa: E402
from vascsim.scenario import load_scene, run_scenario  # noqa: E402

FAST = DriveParams(push_speed_m_s=0.045)


def side_branch_graph(angle_deg: float, side_mm: float):
    """Parent 30 mm along +x into a joint at the origin, a straight 40 mm continuation (the wrong
    way) and a side branch of ``side_mm`` leaving at ``angle_deg`` in the xy plane (the target)."""
    g = VascularGraph()
    t = math.radians(angle_deg)
    end = np.array([side_mm * math.cos(t), side_mm * math.sin(t), 0.0])
    a, j, c, e = (g.add_node(p) for p in ([-30, 0, 0], [0, 0, 0], [40, 0, 0], end))
    g.add_branch(a, j, np.linspace([-30, 0, 0], [0, 0, 0], 16), 2.0)
    g.add_branch(j, c, np.linspace([0, 0, 0], [40, 0, 0], 20), 1.8)
    g.add_branch(j, e, np.linspace([0, 0, 0], end, 14), 1.5)
    return g.validate(), e


def _scene(tmp_path_factory, name, graph):
    from scenes.build import build_scene

    d = tmp_path_factory.mktemp("nav") / name
    d.mkdir()
    build_scene(graph, None, d, formats=("mjcf",), wire="0.035")
    return load_scene(d)


def test_tip_turned_into_a_65_degree_side_branch(tmp_path_factory):
    g, end = side_branch_graph(65.0, 25.0)
    scene = _scene(tmp_path_factory, "side65", g)
    res = run_scenario(scene, target=end, mode="query", steps=5000, seed=0, drive=FAST)
    s = res.summary
    assert s["reached_target"], f"stopped ({s['stop_reason']}) at {s['progress_mm']:.1f} of {s['path_length_mm']:.1f} mm"
    assert not s["escaped"] and s["max_excursion_mm"] <= s["wire"]["radius_mm"]
    # never down the straight branch: past the joint, the tip is off the x axis
    tip = res.arrays["step_tip_mm"]
    past = tip[:, 0] > 4.0
    assert past.any()
    assert np.all(np.hypot(tip[past, 1], tip[past, 2]) > 1.8)


@pytest.fixture(scope="module")
def side65_thin(tmp_path_factory):
    from scenes.build import build_scene

    g, end = side_branch_graph(65.0, 25.0)
    d = tmp_path_factory.mktemp("nav") / "side65_014"
    d.mkdir()
    build_scene(g, None, d, formats=("mjcf",), wire="0.014")
    return d, end


def test_thin_wire_stays_inside_at_a_65_degree_side_branch(side65_thin):
    """The 0.014" wire in query mode through the 65-degree side branch at the scene's step: no
    escape and no excursion beyond the wire radius (the issue-6 bar), with the steps where the tip
    swings taken again in sub-steps; their inner configurations stay shallow too."""
    d, end = side65_thin
    res = run_scenario(load_scene(d), target=end, mode="query", steps=1500, seed=0, drive=FAST)
    s = res.summary
    assert not s["escaped"], f"escaped at step {s['steps']} ({s['stop_reason']})"
    assert s["max_excursion_mm"] <= s["wire"]["radius_mm"]
    r = s["wire"]["radius_mm"]
    assert s["max_penetration_mm"] <= PenaltyParams().reject_penetration_frac * r
    ref = s["refine"]
    assert ref["rejected_steps"] > 0 and ref["refined_steps"] > 0
    assert ref["substep_max_penetration_mm"] < 0.5 * r
    assert s["timestep_s"] == 0.001 and s["simulated_seconds"] == pytest.approx(1.5)


def test_thin_wire_without_step_rejection_reaches_the_side_branch(side65_thin):
    """The 0.014" wire at the scene's 1 ms step with step rejection off: it reaches the end of the
    65-degree side branch (tip within max(2 mm, r) of it), never escapes, and no wire point sinks
    deeper than 0.1 mm (the issue's bar, about half the wire radius) into the wall."""
    d, end = side65_thin
    res = run_scenario(load_scene(d), target=end, mode="query", steps=3000, seed=0, drive=FAST,
                       penalty=PenaltyParams(max_halvings=0))
    s = res.summary
    assert s["reached_target"], f"stopped ({s['stop_reason']}) at {s['progress_mm']:.1f} of {s['path_length_mm']:.1f} mm"
    assert not s["escaped"] and s["max_excursion_mm"] <= 0.0
    assert s["max_penetration_mm"] <= 0.1
    assert s["refine"]["rejected_steps"] == 0


def test_thin_wire_in_native_mode_stays_inside_at_a_65_degree_side_branch(side65_thin):
    """The same wire and joint with MuJoCo's own contacts (native mode) at 1 ms for 3 s: no escape,
    no wire axis point beyond the wall (it escaped at step 1477 with the old preset)."""
    d, end = side65_thin
    res = run_scenario(load_scene(d), target=end, mode="native", steps=3000, seed=0, drive=FAST)
    s = res.summary
    assert s["stop_reason"] != "unstable"
    assert not s["escaped"], f"escaped at step {s['steps']}"
    assert s["max_excursion_mm"] < s["wire"]["radius_mm"]


def test_thin_wire_at_half_the_step_stays_inside(side65_thin):
    """The same run at a 0.5 ms step (up to 1.5 s simulated; it now reaches the end of the side
    branch just before): no escape, penetration below half the wire radius."""
    d, end = side65_thin
    scene = load_scene(d)
    scene.model.opt.timestep = 0.0005
    res = run_scenario(scene, target=end, mode="query", steps=3000, seed=0, drive=FAST)
    s = res.summary
    assert s["stop_reason"] in ("reached", "budget") and not s["escaped"], f"stopped ({s['stop_reason']}) at step {s['steps']}"
    assert s["max_excursion_mm"] <= s["wire"]["radius_mm"]
    assert s["max_penetration_mm"] < 0.5 * s["wire"]["radius_mm"]


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="the 45-degree preset tip (bend spread over 30 mm) cannot point into a "
                                       "62-degree T-junction of 1.3 mm vessels; see the module docstring")
def test_basilar_tip_of_the_demo_network(tmp_path_factory):
    from recon.examples import demo_graph

    scene = _scene(tmp_path_factory, "demo", demo_graph())
    res = run_scenario(scene, target="pca_l", mode="query", steps=8000, seed=0, drive=FAST)
    assert res.summary["reached_target"]
