"""Query mode: a wire point that reaches the wall within one step is stopped at it in that step.

Truth: a 0.014" wire (radius 0.1778 mm) posed on the axis of a straight 2 mm tube, its last six
bodies pulled sideways by a constant force from rest. Without a wall the tip moves 1.2-13 mm in the
first 1 ms step (measured with the monitor of 7a93e8a, which then let it through: penetrations of
1.2, 5.6 and 12.9 mm, escapes), i.e. far more than its 1.55 mm clearance, and the monitor has no
earlier step to estimate a speed from. The tip must end on the wall: never more than a wire radius
outside it (no escape), and its penetration a small fraction of the radius (the steady penetration
is force / stiffness: 0.1 N / 1e5 N/m = 1 um per point).

Two parts of the query-mode response are tested: the candidates come from each point's free
velocity of this step (MuJoCo's own forces, the user's applied ones included), and a point that
can move more than a wire radius within the step is constrained by the wall where its free
motion takes it (on the axis, the nearest-wall normal is arbitrary).
"""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("warp")

from recon.examples import straight_tube  # noqa: E402
from vascsim.harness import REGION_VESSEL, CollisionMonitor  # noqa: E402
from vascsim.navigation import plan_path, pose_wire_along  # noqa: E402
from vascsim.scenario import load_scene  # noqa: E402

PEN_FRAC = 0.05      # of the wire radius: measured at most 0.0011 / 0.1778 = 0.6 %


@pytest.fixture(scope="module")
def thin_tube(tmp_path_factory):
    from scenes.build import build_scene

    d = tmp_path_factory.mktemp("snap") / "tube_014"
    d.mkdir()
    build_scene(straight_tube(length=40.0, radius=2.0, n=20), None, d, formats=("mjcf",), wire="0.014")
    return load_scene(d)


def _run(scene, force_n, steps=6):
    model = mujoco.MjModel.from_xml_path(str(scene.path / "scene.xml"))
    data = mujoco.MjData(model)
    mon = CollisionMonitor(model, data, scene.query, mode="query")
    path = plan_path(scene.graph, scene.lumen, inlet_node=scene.inlet_node, target=1)
    pose_wire_along(model, data, mon.chain, path.points[path.s <= 30.0])
    e = np.array([0.0, 1.0, 0.0])
    data.xfrc_applied[mon.chain.bodies[-6:], :3] += force_n * e
    out = [mon.step() for _ in range(steps)]
    mon.detach()
    return mon, out


@pytest.mark.parametrize("force_n", [0.02, 0.05, 0.1])
def test_snapping_tip_is_stopped_at_the_wall(thin_tube, force_n):
    mon, out = _run(thin_tube, force_n)
    r = mon.chain.radius_mm
    first = out[0]
    v0 = first.region == REGION_VESSEL
    np.testing.assert_allclose(first.distance_mm[v0], -2.0, atol=1e-4)      # starts on the axis
    for wc in out:
        assert wc.stable and not wc.escaped, f"step {wc.step}: escaped"
        assert wc.max_penetration_mm < PEN_FRAC * r, f"step {wc.step}: {wc.max_penetration_mm:.4g} mm"
    # it did get there: the pulled tip lies on the wall (clearance ~0) on the +y side
    last = out[-1]
    tip = last.position_mm[-1]
    assert abs(last.clearance_mm[-1]) < PEN_FRAC * r
    assert tip[1] > 2.0 - r - PEN_FRAC * r
    assert np.abs(last.applied_force_n).sum() > 0


def test_snap_is_deterministic(thin_tube):
    _, a = _run(thin_tube, 0.05, steps=4)
    _, b = _run(thin_tube, 0.05, steps=4)
    for x, y in zip(a, b):
        assert np.array_equal(x.position_mm, y.position_mm)
        assert np.array_equal(x.applied_force_n, y.applied_force_n)
