"""The navigator's parts: tip roll, tip shapes, the tapered wire, rerouting, targets, another wire.

Truth:
* the drive rolls the shaped tip by turning its springs' rest angles: the wire posed at those rest
  angles bends its tip toward the direction the drive computes for that roll (the roll rotates
  the bend about the tip's axis);
* a tip shape or another stiffness applied to a built scene (``reshape_wire``) gives the model
  exactly the joint stiffness, damping and rest bend that ``guidewire_spec`` builds for that wire;
* the 0.014" preset's distal core has ``distal_stiffness_ratio`` of the shaft's EI, the base
  joint the shaft's, the tip ``tip_stiffness_ratio``;
* on the demo network (one loop), a route that avoids a branch of the shortest route exists and
  does not use it; avoiding the target's own branch leaves none;
* the benchmark's targets have every route radius at least the wire radius + 0.3 mm;
* a wire of another diameter run on a scene (query mode) starts with its tip where the scene's
  wire has its tip.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("warp")

from recon.errors import InputError  # noqa: E402
from recon.examples import demo_graph  # noqa: E402
from scenes.guidewire import TIP_SHAPES, WireParams, guidewire_spec, tip_shape, wire_preset  # noqa: E402
from vascsim.navigation import (DriveParams, Driver, branch_polylines, choose_tip, plan_path,  # noqa: E402
                                route_turns)
from vascsim.scenario import lean_model, load_scene, reshape_wire, run_scenario  # noqa: E402

from test_harness_navigation import side_branch_graph  # noqa: E402


@pytest.fixture(scope="module")
def side65(tmp_path_factory):
    from scenes.build import build_scene

    g, end = side_branch_graph(65.0, 25.0)
    d = tmp_path_factory.mktemp("navparts") / "side65"
    d.mkdir()
    build_scene(g, None, d, formats=("mjcf",), wire="0.014")
    return d, end


@pytest.fixture(scope="module")
def demo_scene(tmp_path_factory):
    from scenes.build import build_scene

    d = tmp_path_factory.mktemp("navparts") / "demo"
    d.mkdir()
    build_scene(demo_graph(), None, d, formats=("mjcf",), wire="0.014")
    return load_scene(d)


def test_tapered_preset_stiffness_and_validation():
    w = wire_preset("0.014")
    k = w.joint_stiffness()
    nt, nd = w.tip_segments, w.distal_segments
    assert nd == round(w.distal_length_mm / w.segment_length_mm)
    assert k[0] == pytest.approx(w.bending_stiffness_nm2 / (w.segment_length_mm * 1e-3))
    np.testing.assert_allclose(k[len(k) - nt - nd:len(k) - nt], w.distal_stiffness_ratio * k[0])
    np.testing.assert_allclose(k[-nt:], w.tip_stiffness_ratio * k[0])
    assert np.all(k[:len(k) - nt - nd] == k[0])
    for bad in ({"distal_length_mm": 200.0}, {"distal_stiffness_ratio": 0.0}, {"distal_stiffness_ratio": 1.5}):
        with pytest.raises(InputError, match="distal"):
            wire_preset("0.014", **bad)


def test_tip_shapes():
    w = wire_preset("0.014")
    for name, (ang, _) in TIP_SHAPES.items():
        assert tip_shape(w, name).rest_angles().sum() == pytest.approx(math.radians(ang))
    assert tip_shape(w, "angled75").tip_angle_deg == 75.0
    assert tip_shape(w, "j").tip_angle_deg == 180.0
    for bad in ("hook", "angled200", "angledx"):
        with pytest.raises(InputError, match="tip shape"):
            tip_shape(w, bad)


def test_reshape_wire_matches_the_spec_of_that_wire(side65):
    d, _ = side65
    scene = load_scene(d)
    m = scene.model
    target = tip_shape(wire_preset("0.014", push_force_max_n=0.3), "angled90")
    reshape_wire(m, target)
    ref = guidewire_spec(target).compile()
    for j in range(ref.njnt):
        name = mujoco.mj_id2name(ref, mujoco.mjtObj.mjOBJ_JOINT, j)
        if "bend" not in name:
            continue
        jm = m.joint("wire/" + name).id
        assert m.jnt_stiffness[jm] == pytest.approx(ref.jnt_stiffness[j], rel=1e-9)
        assert m.dof_damping[m.jnt_dofadr[jm]] == pytest.approx(ref.dof_damping[ref.jnt_dofadr[j]], rel=1e-9)
        assert m.qpos_spring[m.jnt_qposadr[jm]] == pytest.approx(ref.qpos_spring[ref.jnt_qposadr[j]], abs=1e-12)
    a = m.actuator("wire/wire_push").id
    assert m.actuator_forcerange[a, 1] == pytest.approx(0.3)
    with pytest.raises(InputError, match="segments"):
        reshape_wire(m, wire_preset("0.014", segments=40))
    with pytest.raises(InputError, match="diameter or length"):
        reshape_wire(m, wire_preset("0.018", segments=80))


def test_rolling_the_tip_turns_its_rest_bend(side65):
    """Pose the wire at its springs' rest angles for several rolls: the tip segment's direction,
    seen across the tip's base axis, is where the drive says the tip bends (within 2 degrees), and
    it turns with the roll."""
    from vascsim.harness import CollisionMonitor

    d, _ = side65
    scene = load_scene(d)
    model = lean_model(scene)
    data = mujoco.MjData(model)
    mon = CollisionMonitor(model, data, scene.query, mode="query")
    path = plan_path(scene.graph, scene.lumen, inlet_node=scene.inlet_node, target=side_branch_graph(65.0, 25.0)[1])
    drv = Driver(mon, path, DriveParams(settle_steps=0), seed=0)
    ch = drv.chain
    k0 = ch.n - drv.n_tip
    seen = []
    for roll in np.linspace(-math.pi, math.pi, 7)[:-1]:
        drv.roll = float(roll)
        drv._apply_roll(1.0)
        data.qpos[:] = model.qpos0
        data.qpos[drv._bend_qpos] = model.qpos_spring[drv._bend_qpos]
        mujoco.mj_kinematics(model, data)
        ax = data.xmat[ch.bodies[k0 - 1]].reshape(3, 3)[:, 2].copy()
        want = np.array(drv._tip_geometry(data, tuple(ax)))
        tip_dir = data.xpos[ch.bodies[-1]] + data.xmat[ch.bodies[-1]].reshape(3, 3)[:, 2] * 2 * ch.half_length_m[-1] \
            - data.xpos[ch.bodies[k0]]
        got = tip_dir - (tip_dir @ ax) * ax
        got /= np.linalg.norm(got)
        assert math.degrees(math.acos(np.clip(got @ want, -1, 1))) < 2.0
        seen.append(got)
    # six rolls, six directions about a sixth of a turn apart
    for a, b in zip(seen, seen[1:]):
        assert math.degrees(math.acos(np.clip(a @ b, -1, 1))) == pytest.approx(60.0, abs=4.0)   # x-then-y hinges: not exact
    mon.detach()


def test_choose_tip_by_the_sharpest_steered_turn(side65):
    d, end = side65
    scene = load_scene(d)
    p = plan_path(scene.graph, scene.lumen, inlet_node=scene.inlet_node, target=end)
    turns = route_turns(p)
    assert len(turns) == 1 and turns[0][3]
    assert turns[0][2] == pytest.approx(65.0, abs=8.0)
    assert choose_tip(p) == "angled90"


def test_reroute_avoids_a_branch_through_the_loop(demo_scene):
    sc = demo_scene
    g = sc.graph
    polys = branch_polylines(sc.lumen)
    names = {str(v).lower(): int(k) for k, v in dict(g.attrs.get("end_names", {})).items()}
    target = names.get("pca_l", None) or [n for n in g.ends() if n != sc.inlet_node][0]
    p = plan_path(g, sc.lumen, inlet_node=sc.inlet_node, target=target, polylines=polys)
    on_loop = None
    for b in p.branches[1:-1]:
        try:
            alt = plan_path(g, sc.lumen, inlet_node=sc.inlet_node, target=target, polylines=polys, avoid={b})
        except InputError:
            continue
        on_loop = (b, alt)
        break
    assert on_loop is not None, "the demo network's loop gives another route around some branch of the route"
    b, alt = on_loop
    assert b not in alt.branches and alt.length_mm > p.length_mm
    with pytest.raises(InputError):
        plan_path(g, sc.lumen, inlet_node=sc.inlet_node, target=target, polylines=polys, avoid={p.branches[-1]})


def test_benchmark_targets_have_room_for_the_wire(demo_scene):
    from vascsim.navbench import navigation_targets

    sc = demo_scene
    r_w = 0.5 * wire_preset("0.014").outer_diameter_mm
    rows = navigation_targets(sc, wire_radius_mm=r_w, wire_length_mm=160.0)
    assert rows
    polys = branch_polylines(sc.lumen)
    for r in rows:
        p = plan_path(sc.graph, sc.lumen, inlet_node=sc.inlet_node, target=r["node"], polylines=polys)
        assert p.radius.min() >= r_w + 0.3 and p.length_mm <= 150.0
        assert r["min_radius_mm"] == pytest.approx(p.radius.min(), abs=1e-3)
    assert navigation_targets(sc, wire_radius_mm=r_w, wire_length_mm=160.0, sample=2, seed=1)[0] in rows


def test_another_wire_starts_where_the_scenes_tip_is(side65):
    d, _ = side65
    scene = load_scene(d)
    own = lean_model(scene)
    other = lean_model(scene, wire=wire_preset("0.018"))
    tips = []
    for m in (own, other):
        dd = mujoco.MjData(m)
        mujoco.mj_kinematics(m, dd)
        tips.append(dd.site_xpos[m.site("wire/wire_tip").id].copy())
    assert np.linalg.norm(tips[0] - tips[1]) < 1e-6
    with pytest.raises(InputError, match="query mode"):
        run_scenario(scene, target=None, mode="native", steps=5, wire="0.018")
