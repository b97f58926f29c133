"""The guidewire harness (vascsim.harness, vascsim.navigation, vascsim.scenario, `vascsim harness`).

Truth used here:

* the lumen proxy union of a straight tube of radius R is a cylinder: a wire axis point at
  lateral offset delta from the axis is at signed distance ``delta - R`` from the wall (exactly,
  up to float32 on tens of mm, ``ATOL_MM``), so a wire of radius r displaced by delta penetrates
  by ``max(0, delta + r - R)``;
* a wire posed along a centreline, chord by chord, keeps its axis within the sagitta
  ``l^2 / (8 R_curve)`` of it, far less than ``R - r``: no contact;
* a wire posed on a line that leaves the tube through its side wall is outside by more than its
  radius there: an escape;
* MuJoCo's own ``mj_contactForce`` for the native forces; repeated runs for determinism.

Scenes are built with ``scenes.build.build_scene`` (MuJoCo only) into a session folder.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("warp")

from recon.errors import InputError  # noqa: E402
from recon.examples import bezier, straight_tube, y_junction  # noqa: E402
from recon.graph import VascularGraph  # noqa: E402
from vascsim.harness import (  # noqa: E402
    REGION_BEYOND_END,
    REGION_SHEATH,
    REGION_VESSEL,
    CollisionMonitor,
    MonitorBatch,
    PenaltyParams,
)
from vascsim.navigation import (  # noqa: E402
    DriveParams,
    plan_path,
    pose_wire_along,
    reachable_ends,
    resolve_target,
)
from vascsim.scenario import load_scene, run_scenario, write_run  # noqa: E402

ATOL_MM = 1e-4           # float32 query on coordinates of tens of mm (see tests/test_query.py)
FAST = DriveParams(push_speed_m_s=0.045)   # shorter runs; the servos' range is 0.05 m/s


def loop_graph():
    """Inlet -> joint -> two arcs (a cycle, 22 degrees off the axis at the joints) -> joint -> outlet."""
    g = VascularGraph()
    a, j1, j2, b = (g.add_node(p) for p in ([-20, 0, 0], [0, 0, 0], [80, 0, 0], [100, 0, 0]))
    g.add_branch(a, j1, np.linspace([-20, 0, 0], [0, 0, 0], 12), 2.2)
    g.add_branch(j1, j2, bezier([0, 0, 0], [40, 16, 0], [80, 0, 0], 40), 2.0)
    g.add_branch(j1, j2, bezier([0, 0, 0], [40, -16, 0], [80, 0, 0], 40), 2.0)
    g.add_branch(j2, b, np.linspace([80, 0, 0], [100, 0, 0], 12), 2.2)
    return g.validate()


def _build(root, name, graph):
    from scenes.build import build_scene

    d = root / name
    d.mkdir()
    build_scene(graph, None, d, formats=("mjcf",), wire="0.035")
    return d


@pytest.fixture(scope="session")
def scenes_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("harness_scenes")


@pytest.fixture(scope="session")
def tube(scenes_dir):
    return load_scene(_build(scenes_dir, "tube", straight_tube(length=40.0, radius=2.0, n=20)))


@pytest.fixture(scope="session")
def yscene(scenes_dir):
    return load_scene(_build(scenes_dir, "y", y_junction()))


@pytest.fixture(scope="session")
def loop(scenes_dir):
    return load_scene(_build(scenes_dir, "loop", loop_graph()))


@pytest.fixture(scope="session")
def aorta(scenes_dir, shared_data):
    from recon.graph_io import read_graph

    return load_scene(_build(scenes_dir, "aorta", read_graph(shared_data / "vmtk-aorta" / "aorta-centerline.vtp")))


def _monitor(scene, mode="query", **kw):
    model = mujoco.MjModel.from_xml_path(str(scene.path / "scene.xml"))
    data = mujoco.MjData(model)
    return model, data, CollisionMonitor(model, data, scene.query, mode=mode, **kw)


# ----------------------------------------------------------------------------- static poses
def test_wire_on_the_centerline_has_no_contact(tube, yscene):
    for scene, target in ((tube, 1), (yscene, 2)):
        model, data, mon = _monitor(scene)
        path = plan_path(scene.graph, scene.lumen, inlet_node=scene.inlet_node, target=target)
        pose_wire_along(model, data, mon.chain, path.points[path.s <= path.length_mm - 5.0])
        wc = mon.update()
        assert wc.stable and not wc.escaped
        assert not wc.touching.any(), f"{scene.path.name}: {np.count_nonzero(wc.touching)} points touch"
        walled = wc.walled
        assert np.all(wc.clearance_mm[walled] > 0.0)
        inside = wc.region == REGION_VESSEL
        assert np.count_nonzero(inside) > 10
        if scene is tube:   # on the axis: exactly one radius from the wall
            np.testing.assert_allclose(wc.distance_mm[inside], -2.0, atol=ATOL_MM)
            np.testing.assert_allclose(wc.distance_mm[wc.region == REGION_SHEATH], -2.0, atol=1e-9)
        else:
            # capsule ends lie on the centreline; midpoints of chords across the joint's 30 degree
            # kink leave it by at most (l / 2) sin 15 deg
            seg = 2 * mon.chain.half_length_m.max() * 1e3
            R = float(path.radius.min())
            assert wc.clearance_mm[walled].min() > R - mon.chain.radius_mm - 0.5 * seg * math.sin(math.radians(15)) - 1e-6
        mon.detach()


@pytest.mark.parametrize("offset_mm", [0.0, 0.5, 1.2, 1.6, 1.8, 2.1])
def test_displaced_wire_reports_that_penetration(tube, offset_mm):
    """Translate the whole straight wire sideways by a known offset in the straight tube."""
    model, data, mon = _monitor(tube)
    path = plan_path(tube.graph, tube.lumen, inlet_node=tube.inlet_node, target=1)
    pose_wire_along(model, data, mon.chain, path.points[path.s <= 30.0])
    e = np.array([0.0, math.cos(0.7), math.sin(0.7)])   # any direction across the tube's axis (x)
    base = int(mon.chain.bodies[0])
    model.body_pos[base] += offset_mm * 1e-3 * e
    wc = mon.update()
    r = mon.chain.radius_mm
    v = wc.region == REGION_VESSEL
    assert np.count_nonzero(v) > 10
    np.testing.assert_allclose(wc.distance_mm[v], offset_mm - 2.0, atol=ATOL_MM)
    np.testing.assert_allclose(wc.clearance_mm[v], 2.0 - offset_mm - r, atol=ATOL_MM)
    np.testing.assert_allclose(wc.penetration_mm[v], max(0.0, offset_mm + r - 2.0), atol=ATOL_MM)
    # the normal points from the axis toward the displaced wire, across the tube (any direction
    # across it on the axis itself)
    if offset_mm > 0:
        np.testing.assert_allclose(wc.normal[v], np.broadcast_to(e, (np.count_nonzero(v), 3)), atol=1e-3)
    else:
        assert np.all(np.abs(wc.normal[v][:, 0]) < 1e-3)
    # the sheath behind the inlet is a cylinder of the inlet radius: same answer, analytically
    s = wc.region == REGION_SHEATH
    np.testing.assert_allclose(wc.distance_mm[s], offset_mm - 2.0, atol=1e-9)
    assert np.array_equal(wc.touching[wc.walled], (wc.clearance_mm[wc.walled] < 0))
    assert wc.escaped == (offset_mm - 2.0 > r)
    mon.detach()


def test_wire_forced_through_the_wall_is_an_escape(tube):
    model, data, mon = _monitor(tube, mode="native")
    # a line from the inlet that leaves the tube through its side at x = 15 mm
    line = np.array([[0.0, 0.0, 0.0], [30.0, 8.0, 0.0]])
    pose_wire_along(model, data, mon.chain, line, push_mm=None)
    wc = mon.update()
    out = wc.walled & (wc.distance_mm > mon.chain.radius_mm)
    assert wc.escaped and out.any()
    # the first escaping point is where the line is one wire radius outside the 2 mm wall
    p = wc.position_mm[out]
    lateral = np.linalg.norm(p[:, 1:], axis=1)
    assert lateral.min() > 2.0 + mon.chain.radius_mm
    # the drive stops on it
    from vascsim.navigation import Driver

    path = plan_path(tube.graph, tube.lumen, inlet_node=tube.inlet_node, target=1)
    drv = Driver(mon, path, replace(FAST, settle_steps=0))
    drv.observe(wc)
    assert drv.done and drv.reason == "escaped"
    mon.detach()


def test_soft_penalty_lets_the_wire_escape_and_the_run_says_so(yscene):
    """A near-zero wall stiffness in query mode: the pushed wire leaves the lumen, the run stops."""
    soft = PenaltyParams(stiffness_n_per_m=1e-3, damping_ratio=0.0, friction=0.0)
    res = run_scenario(yscene, target=2, mode="query", steps=3000, penalty=soft, drive=FAST)
    s = res.summary
    assert s["escaped"] and s["stop_reason"] == "escaped" and not s["reached_target"]
    assert s["max_excursion_mm"] > s["wire"]["radius_mm"]


# ----------------------------------------------------------------------------- the monitor
def test_native_forces_match_mj_contact_force(yscene):
    model, data, mon = _monitor(yscene, mode="native")
    data.ctrl[mon.chain.push_actuator] = 0.03
    checked = 0
    for k in range(900):
        wc = mon.step()
        if k % 60 or data.ncon == 0:
            continue
        ref = np.zeros(3)
        f = np.zeros(6)
        for i in range(data.ncon):
            g1, g2 = data.contact.geom[i]
            w1, w2 = g1 in mon.chain.geoms, g2 in mon.chain.geoms
            if not (w1 or w2):
                continue
            mujoco.mj_contactForce(model, data, i, f)
            world = data.contact.frame[i].reshape(3, 3).T @ f[:3]
            ref += world if w2 else -world
        np.testing.assert_allclose(wc.native_force_n.sum(axis=0), ref, atol=1e-12)
        t = wc.native_count > 0
        # the wall pushes the wire inward (against the outward normal) where it touches the wall
        walled = t & wc.walled & (wc.clearance_mm < 0.05)
        if walled.any():
            assert np.all(np.einsum("ij,ij->i", wc.native_force_n[walled], wc.normal[walled]) < 1e-9)
        checked += 1
    assert checked >= 5 and wc.native_count.sum() > 0


def test_user_loop_update_after_mj_step(tube):
    """The monitor in a plain mj_step loop (query mode): the pushed wire stays in the lumen."""
    model, data, mon = _monitor(tube, mode="query")
    worst = -np.inf
    for k in range(900):
        data.ctrl[mon.chain.push_actuator] = 0.02 if k > 100 else 0.0
        mujoco.mj_step(model, data)
        wc = mon.update()
        worst = max(worst, wc.max_excursion_mm)
        assert wc.stable
    assert worst < 0.0, f"the axis went {worst:.3f} mm past the wall"
    assert wc.position_mm[-1, 0] > 10.0  # the tip advanced into the tube
    assert mon.queries == 900
    mon.detach()


def test_mode_switch_and_detach_restore_the_model(yscene):
    model, data, mon = _monitor(yscene, mode="native")
    ct0, ca0, fl0 = model.geom_contype.copy(), model.geom_conaffinity.copy(), int(model.opt.disableflags)
    mon.set_mode("query")
    wall = model.geom_user[:, 0] == 1
    assert np.all(model.geom_contype[wall] == 0) and np.all(model.geom_conaffinity[wall] == 0)
    assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    data.ctrl[mon.chain.push_actuator] = 0.02
    mon.step(300)
    assert np.any(data.qfrc_applied != 0)   # the wire rests on the sheath: the monitor holds it
    mon.set_mode("native")
    assert np.array_equal(model.geom_contype, ct0) and int(model.opt.disableflags) == fl0
    assert not np.any(data.qfrc_applied)
    mon.set_mode("query")
    mon.step(20)
    mon.detach()
    assert np.array_equal(model.geom_contype, ct0) and np.array_equal(model.geom_conaffinity, ca0)
    assert int(model.opt.disableflags) == fl0 and not np.any(data.qfrc_applied)
    with pytest.raises(InputError, match="mode"):
        mon.set_mode("magic")


def test_batch_of_wires_answers_as_single_monitors(yscene):
    """MonitorBatch (one query launch for several wires; the GPU path) gives every wire the same
    output as its own monitor."""
    pairs, singles = [], []
    for k in range(3):
        for lst in (pairs, singles):
            m = mujoco.MjModel.from_xml_path(str(yscene.path / "scene.xml"))
            lst.append((m, mujoco.MjData(m)))
    batch = MonitorBatch(pairs, yscene.query, mode="query")
    mons = [CollisionMonitor(m, d, yscene.query, mode="query") for m, d in singles]
    for (m, d), (m2, d2), k in zip(pairs, singles, range(3)):
        d.ctrl[batch.monitors[k].chain.push_actuator] = d2.ctrl[mons[k].chain.push_actuator] = 0.01 * (k + 1)
    for step in range(300):
        outs = batch.step()
        refs = [mon.step() for mon in mons]
        for a, b in zip(outs, refs):
            np.testing.assert_array_equal(a.distance_mm, b.distance_mm)
            np.testing.assert_array_equal(a.applied_force_n, b.applied_force_n)
    assert batch.n_points == 3 * mons[0].n_points


# ----------------------------------------------------------------------------- routes
def test_routes_targets_and_reachability(yscene, loop):
    g, L, inlet = yscene.graph, yscene.lumen, yscene.inlet_node
    p2 = plan_path(g, L, inlet_node=inlet, target=2)
    assert p2.branches == [0, 1] and p2.length_mm == pytest.approx(60.0, abs=1e-6)
    assert [(round(s, 6), n, steer) for s, n, steer in p2.joints] == [(30.0, 0, True)]
    assert resolve_target(g, "end_3", inlet_node=inlet) == ("node", 3, "end_3")
    kind, p, _ = resolve_target(g, "20,8,0", inlet_node=inlet)
    assert kind == "point" and np.allclose(p, [20, 8, 0])
    pp = plan_path(g, L, inlet_node=inlet, target=(20.0, 8.0, 0.0))
    assert pp.branches == [0, 1] and pp.length_mm < 60.0
    with pytest.raises(InputError, match="target"):
        resolve_target(g, "end_99", inlet_node=inlet)
    with pytest.raises(InputError, match="inlet"):
        resolve_target(g, inlet, inlet_node=inlet)
    ends = reachable_ends(g, L, inlet_node=inlet, wire_radius_mm=0.44, wire_length_mm=300.0)
    assert sorted(n for n, _ in ends) == [2, 3]
    assert reachable_ends(g, L, inlet_node=inlet, wire_radius_mm=1.3, wire_length_mm=300.0) == []
    # the loop: the arms lead to the target equally, so no joint needs the tip turned
    pl = plan_path(loop.graph, loop.lumen, inlet_node=loop.inlet_node, target=3)
    assert [steer for _, _, steer in pl.joints] == [False, False]
    other = plan_path(loop.graph, loop.lumen, inlet_node=loop.inlet_node, target=3,
                      via_branch=({1, 2} - set(pl.branches)).pop())
    assert other.length_mm == pytest.approx(pl.length_mm, rel=1e-6)


# ----------------------------------------------------------------------------- navigation
def _check_run(res, label):
    s = res.summary
    r = s["wire"]["radius_mm"]
    assert s["reached_target"], f"{label}: stopped ({s['stop_reason']}) at {s['progress_mm']:.1f} of " \
                                f"{s['path_length_mm']:.1f} mm"
    assert not s["escaped"]
    assert s["max_excursion_mm"] <= r, f"{label}: the axis left the lumen by {s['max_excursion_mm']:.3f} mm"
    return s


@pytest.mark.parametrize("mode", ["query", "native"])
@pytest.mark.parametrize("target", [2, 3])
def test_y_reaches_each_end(yscene, mode, target):
    _check_run(run_scenario(yscene, target=target, mode=mode, steps=4000, drive=FAST), f"Y end {target} {mode}")


# Native mode used to fail here: MuJoCo's soft contacts let the light tip (~1e-4 kg effective) sink
# 0.5-0.9 mm into the wall capsules under a few 0.01 N, because the wire's default contact
# parameters were averaged with the wall's. Since the scene gives the walls priority (scenes
# f20a512: the contacts take the wall's solref/solimp), both modes stay within the wire's radius.


@pytest.mark.parametrize("mode", ["query", "native"])
def test_loop_reaches_the_outlet(loop, mode):
    _check_run(run_scenario(loop, target=3, mode=mode, steps=6000, drive=FAST), f"loop {mode}")


@pytest.mark.parametrize("mode", ["query", "native"])
@pytest.mark.parametrize("target", [1, 3])
def test_aorta_reaches_each_iliac(aorta, mode, target):
    ends = reachable_ends(aorta.graph, aorta.lumen, inlet_node=aorta.inlet_node, wire_radius_mm=0.4445,
                          wire_length_mm=300.0)
    assert sorted(n for n, _ in ends) == [1, 3]
    # the default push speed: at 0.045 m/s the tip turns too late for iliac end 1
    _check_run(run_scenario(aorta, target=target, mode=mode, steps=5000), f"aorta end {target} {mode}")


@pytest.fixture(scope="session")
def aorta_sideways_gravity(scenes_dir, shared_data):
    """The aorta with gravity across the inlet (+y: a supine patient in LPS coordinates)."""
    from recon.graph_io import read_graph
    from scenes.build import SceneParams, build_scene
    from scenes.mjcf import SceneOptions

    d = scenes_dir / "aorta_gravity_y"
    d.mkdir()
    build_scene(read_graph(shared_data / "vmtk-aorta" / "aorta-centerline.vtp"), None, d, formats=("mjcf",),
                wire="0.035", params=SceneParams(options=SceneOptions(gravity_m_s2=(0.0, 9.81, 0.0))))
    return load_scene(d)


def test_tip_swinging_back_behind_the_inlet_stays_in_the_vessel(aorta_sideways_gravity):
    """With gravity across the inlet, the shaped tip turned toward iliac end 3 leaves the sheath and
    swings back behind the inlet plane beside it, where the aorta is wider than the sheath: the
    monitor used to take only the sheath's cylinder there and flagged an escape of 0.63 mm at step
    302 (query mode). Behind the plane the lumen is the union of the sheath and the vessel."""
    for mode in ("query", "native"):
        _check_run(run_scenario(aorta_sideways_gravity, target=3, mode=mode, steps=5000),
                   f"aorta end 3 {mode}, gravity +y")


def test_wire_behind_the_sheath_is_outside_the_patient(tube):
    """MuJoCo's sheath is finite: behind its back end the wire (toward the driver) touches nothing
    and may bow freely; the monitor reports it outside (no penetration, no escape) instead of
    measuring it against an endless sheath cylinder (the BraVa bench's native run was stopped as
    'escaped' there). The same bow inside the sheath's length is an escape."""
    from vascsim.harness import REGION_OUTSIDE

    for where, expect_escape in (("behind", False), ("inside", True)):
        model, data, mon = _monitor(tube, mode="native")
        back = mon.inlet["back"]
        assert -200.0 < back < 0.0
        # a smooth 3 mm bow of the wire (sheath radius 2 mm) over 40 mm behind the sheath, or within it
        a0, a1 = (back - 50.0, back - 10.0) if where == "behind" else (back + 1.0, -1.0)
        x = np.concatenate([np.linspace(a0 - 60.0, a0, 61)[:-1], np.linspace(a0, a1, 161), np.linspace(a1, 30.0, 200)[1:]])
        bump = np.where((x > a0) & (x < a1), np.sin(np.pi * (x - a0) / (a1 - a0)) ** 2, 0.0)
        poly = np.stack([x, 3.0 * bump, 0.0 * x], axis=1)
        pose_wire_along(model, data, mon.chain, poly)
        wc = mon.update()
        a = (wc.position_mm - mon.inlet["point"]) @ mon.inlet["tangent"]
        rho = np.linalg.norm(wc.position_mm[:, 1:], axis=1)
        bowed = (rho > 2.0 + 2 * wc.radius_mm) & (a < 0)
        assert bowed.any()
        assert wc.escaped == expect_escape, where
        if where == "behind":
            assert np.all(wc.region[bowed] == REGION_OUTSIDE)
            assert np.all(a[wc.region == REGION_OUTSIDE] < back)
            assert not wc.walled[bowed].any() and wc.max_penetration_mm < 1e-9
        else:
            assert np.all(wc.region[bowed] == REGION_SHEATH)
        mon.detach()


def test_deterministic_for_a_seed(yscene):
    a = run_scenario(yscene, target=2, mode="query", steps=700, seed=7, drive=FAST)
    b = run_scenario(yscene, target=2, mode="query", steps=700, seed=7, drive=FAST)
    c = run_scenario(yscene, target=2, mode="query", steps=700, seed=8, drive=FAST)
    for k in ("step_tip_mm", "position_mm", "penetration_mm", "applied_force_n", "step_ctrl_spin"):
        np.testing.assert_array_equal(a.arrays[k], b.arrays[k])
    skip = {"wall_seconds", "cpu_seconds", "steps_per_second", "real_time_factor", "point_queries_per_second",
            "time_per_step_us", "cpu_steps_per_second", "cpu_time_per_step_us"}
    assert {k: v for k, v in a.summary.items() if k not in skip} == {k: v for k, v in b.summary.items() if k not in skip}
    assert not np.array_equal(a.arrays["frame_points_mm"], c.arrays["frame_points_mm"])


def test_chain_factor_is_mujocos_mass_matrix(yscene):
    """The wire alone is a chain, and its factor is semiseparable: ``L[k, j] = alpha_k . S_j`` from the
    articulated-body recursion over MuJoCo's ``crb`` and ``cdof`` (``chain_factor_kernel``). At random
    bends of the wire, ``U U^T`` is the calibration's ``M_hat`` (``mj_fullM``: mass, armature, damping
    and stiffness terms) and the chain's solves are MuJoCo's ``mj_solveM``."""
    model, data, mon = _monitor(yscene)
    assert mon._dof_prefix
    rng = np.random.default_rng(5)
    for _ in range(8):
        data.qpos[mon._bend_qadr] = rng.normal(0.0, 0.3, len(mon._bend_qadr))
        mon.calibrate()
        assert mon._chain_on[0] == 1 and mon._chain_ok
        full = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, mon._scratch, full)
        U = mon._chain_U()
        assert np.all(np.tril(U, -1) == 0)
        np.testing.assert_allclose(U @ U.T, full, rtol=0, atol=1e-12 * np.abs(full).max())
        for y in rng.standard_normal((3, model.nv)):
            ref = mon._solve_mj(y)
            np.testing.assert_allclose(mon._solve(y), ref, rtol=0, atol=1e-9 * np.abs(ref).max())


def test_a_wire_with_another_jointed_body_keeps_the_dense_factor(yscene):
    """A free body after the wire makes every wire point's dofs still a prefix, but the dofs are no
    longer one chain: the monitor keeps MuJoCo's factor (the semiseparable form would be wrong)."""
    from scenes.guidewire import guidewire_spec, wire_preset

    spec = guidewire_spec(wire_preset("0.014"))
    extra = spec.worldbody.add_body(name="extra", pos=[0.0, 0.01, 0.0])
    extra.add_freejoint()
    extra.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.002, 0, 0], mass=1e-3)
    model = spec.compile()
    data = mujoco.MjData(model)
    mon = CollisionMonitor(model, data, yscene.query, mode="query", inlet_site=None, prefix="wire_")
    mon.calibrate()
    assert not mon._chain_ok and mon._chain_on[0] == 0
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, mon._scratch, full)
    np.testing.assert_allclose(mon._U @ mon._Ut, full, rtol=0, atol=1e-12 * np.abs(full).max())


def test_compiled_penalty_solve_matches_the_numpy_one(yscene, monkeypatch):
    """The query mode's wall response comes from one Warp kernel (``penalty_kernel``); the NumPy
    solve (``_penalty_numpy``, MuJoCo's sparse solves and the per-point Jacobians) is the reference:
    same forces and generalised forces to round-off on every step of a run with contacts and friction,
    and the fallback (the kernel's active set not settled) gives the reference's answer."""
    import vascsim.harness as H

    seen = {"calls": 0, "multi": 0, "friction": 0, "fallback": 0}
    kernel_penalty = H.CollisionMonitor._penalty

    def checked(self, idx, n, p_m, free):
        F = kernel_penalty(self, idx, n, p_m, free)
        q = self._qmine.copy()
        F_ref = self._penalty_numpy(idx, n, p_m, free)
        scale = max(float(np.abs(F_ref).max()), 1e-9)
        np.testing.assert_allclose(F, F_ref, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(q, self._qmine, rtol=0, atol=1e-9 * max(float(np.abs(self._qmine).max()), 1e-12))
        # the factor the kernel solves with is M_hat's: the chain's generators (the wire alone) or
        # the dense U (the general path)
        if seen["calls"] % 50 == 0:
            full = np.zeros((self.model.nv, self.model.nv))
            mujoco.mj_fullM(self.model, self._scratch, full)
            U = self._chain_U() if self._chain_on[0] else self._U
            assert bool(self._chain_on[0]) == self._dof_prefix
            np.testing.assert_allclose(U @ U.T, full, rtol=0, atol=1e-12 * np.abs(full).max())
        seen["calls"] += 1
        seen["multi"] += len(idx) >= 3
        fn = (F_ref * n).sum(axis=1)
        seen["friction"] += bool(np.any(np.linalg.norm(F_ref - fn[:, None] * n, axis=1) > 0))
        return F

    monkeypatch.setattr(H.CollisionMonitor, "_penalty", checked)
    run_scenario(yscene, target=2, mode="query", steps=900, seed=3, drive=FAST)
    assert seen["calls"] > 100 and seen["multi"] > 10 and seen["friction"] > 10, seen
    # the kernel's general path (dof by dof, for a model whose points are not moved by a prefix of
    # the dofs, e.g. two wires): the wire alone is a chain, so force it
    model, data, mon = _monitor(yscene)
    assert mon._dof_prefix
    mon._dof_prefix = False
    data.ctrl[mon.chain.push_actuator] = 0.03
    calls = seen["calls"]
    mon.step(500)
    assert seen["calls"] - calls > 50 and mon._kern is not None

    # the fallback: a kernel whose active set did not settle hands over to the NumPy solve
    monkeypatch.setattr(H.CollisionMonitor, "_penalty", kernel_penalty)
    model, data, mon = _monitor(yscene)
    data.ctrl[mon.chain.push_actuator] = 0.03
    mon.step(400)
    kern = mon._kern
    replay = kern.cmd_penalty

    def unsettled():
        replay()
        kern.pen_status[0] = 1
        seen["fallback"] += 1

    kern.cmd_penalty = unsettled
    out = mon.step(200)
    assert seen["fallback"] > 0 and out.stable and not out.escaped


def test_native_and_query_side_by_side(yscene, capsys):
    """Same scenario in both modes: both reach, paths agree within the vessel, the query mode's
    penalty keeps the wire closer to the lumen than MuJoCo's soft contacts."""
    runs = {m: run_scenario(yscene, target=2, mode=m, steps=4000, drive=FAST) for m in ("native", "query")}
    rows = []
    for m, res in runs.items():
        s = _check_run(res, f"Y {m}")
        rows.append((m, s["steps"], s["max_penetration_mm"], s["p95_penetration_mm"], s["max_excursion_mm"],
                     s["vessel_contacts"], s["steps_per_second"]))
    # tip paths as functions of the progress along the route
    grid = np.linspace(5.0, 55.0, 101)

    def tip_at(res):
        s = np.asarray(res.arrays["step_s_tip_mm"])
        tip = res.arrays["step_tip_mm"][: len(s)]
        keep = np.concatenate([[True], np.diff(np.maximum.accumulate(s)) > 0])
        s_m, tip_m = np.maximum.accumulate(s)[keep], tip[keep]
        return np.stack([np.interp(grid, s_m, tip_m[:, i]) for i in range(3)], axis=1)

    dev = np.linalg.norm(tip_at(runs["native"]) - tip_at(runs["query"]), axis=1)
    with capsys.disabled():
        print("\nmode    steps  max_pen_mm  p95_pen_mm  max_excursion_mm  contacts  steps/s")
        for r in rows:
            print(f"{r[0]:7s} {r[1]:5d}  {r[2]:10.4f}  {r[3]:10.4f}  {r[4]:16.4f}  {r[5]:8d}  {r[6]:7.1f}")
        print(f"tip path native vs query: mean {dev.mean():.3f} mm, max {dev.max():.3f} mm (vessel radius 1.5-2 mm)")
    assert dev.max() < 2.0
    assert runs["query"].summary["p95_penetration_mm"] < runs["native"].summary["p95_penetration_mm"]


# ----------------------------------------------------------------------------- outputs and CLI
def test_cli_writes_the_run_folder(yscene, tmp_path):
    from pxr import Usd, UsdGeom

    from vascsim.cli import main

    out = tmp_path / "run"
    rc = main(["harness", str(yscene.path), "--out", str(out), "--target", "end_3", "--steps", "4000",
               "--push-speed-m-s", "0.045"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    for k in ("steps", "simulated_seconds", "wall_seconds", "reached_target", "path_length_mm",
              "max_penetration_mm", "p95_penetration_mm", "contacts", "escaped"):
        assert k in s, k
    assert s["reached_target"] is True and s["escaped"] is False and s["target"] == "end_3"
    assert s["simulated_seconds"] == pytest.approx(s["steps"] * s["timestep_s"])
    with np.load(out / "contacts.npz") as z:
        n = int(z["step_record_offset"][-1])
        assert n == s["contacts"] == len(z["point"]) == len(z["step"])
        assert z["position_mm"].shape == (n, 3) and z["native_force_n"].shape == (n, 3)
        assert len(z["step_time_s"]) == s["steps"]
        assert np.all(np.diff(z["step"]) >= 0)
    stage = Usd.Stage.Open(str(out / "run.usda"))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    wire = UsdGeom.BasisCurves(stage.GetPrimAtPath("/Run/Wire"))
    times = wire.GetPointsAttr().GetTimeSamples()
    assert len(times) >= 10
    p_last = np.asarray(wire.GetPointsAttr().Get(times[-1]))
    with np.load(out / "contacts.npz") as z:
        np.testing.assert_allclose(p_last, z["frame_points_mm"][-1] * 1e-3, atol=1e-7)
    assert stage.GetPrimAtPath("/Run/Vessel").IsValid()
    from PIL import Image

    im = Image.open(out / "frames.png")
    assert im.size[0] > 2 * im.size[1]
    # refuses a non-empty folder; errors are one line, exit 2
    assert main(["harness", str(yscene.path), "--out", str(out), "--steps", "5"]) == 2
    assert main(["harness", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r2")]) == 2
    assert main(["harness", str(yscene.path), "--out", str(tmp_path / "r3"), "--target", "end_42"]) == 2
    assert not (tmp_path / "r3").exists()


# ----------------------------------------------------------------------------- step rejection
def _pressed_wire(scene, timestep=None, **kw):
    """A monitor whose wire, posed along the straight tube, is shifted 0.2 mm into the wall."""
    model = mujoco.MjModel.from_xml_path(str(scene.path / "scene.xml"))
    if timestep is not None:
        model.opt.timestep = timestep
    data = mujoco.MjData(model)
    mon = CollisionMonitor(model, data, scene.query, mode="query", **kw)
    path = plan_path(scene.graph, scene.lumen, inlet_node=scene.inlet_node, target=1)
    pose_wire_along(model, data, mon.chain, path.points[path.s <= 30.0])
    base = int(mon.chain.bodies[0])
    model.body_pos[base] += (2.0 - mon.chain.radius_mm + 0.2) * 1e-3 * np.array([0.0, 1.0, 0.0])
    return model, data, mon


def test_a_refined_step_is_that_many_steps_of_the_finer_model(tube):
    """A step taken at level 1 (2 sub-steps) is two steps of the same model and monitor at half
    the timestep, to round-off (the two factorisations of ``M_hat`` differ in the last bits, which
    the pressed wire's push servo and wall force amplify to ~1e-6 relative), and far from one plain
    step; the caller sees one step of the model's own timestep."""
    ma, da, a = _pressed_wire(tube)
    h = float(ma.opt.timestep)
    mb, db, b = _pressed_wire(tube, timestep=h / 2)
    mc, dc, c = _pressed_wire(tube, penalty=PenaltyParams(max_halvings=0))
    a._set_level(1)
    a._hold = 10 ** 6
    out = a.step()
    b.step(2)
    c.step()
    assert out.step == 1 and a.steps == 1 and out.time_s == 0.0
    assert da.time == pytest.approx(h, abs=1e-15) and ma.opt.timestep == h
    for f, tol in (("qpos", 1e-9), ("qvel", 1e-5), ("qfrc_applied", 1e-5)):
        x, y, z = getattr(da, f), getattr(db, f), getattr(dc, f)
        scale = np.abs(y).max()
        np.testing.assert_allclose(x, y, rtol=0, atol=tol * scale, err_msg=f)
        assert np.abs(z - y).max() > 100 * tol * scale, f      # (one step of h is another answer)
    assert np.abs(da.qfrc_applied).max() > 0      # the wall pushed
    for mon in (a, b, c):
        mon.detach()


def test_a_rejected_step_is_taken_again_from_its_start(tube):
    """With a rejection threshold every contact exceeds, the pressed wire's steps are rejected and
    taken again down to ``max_halvings``: the outputs stay one per step of the model's timestep, the
    controls the caller set for each step stay in force, and a snapshot taken again from the same
    start reproduces the same step."""
    pp = PenaltyParams(reject_penetration_frac=1e-9, max_halvings=2, refine_hold_steps=3)
    model, data, mon = _pressed_wire(tube, penalty=pp)
    h = float(model.opt.timestep)
    push = model.actuator("wire/wire_push").id
    times = []
    for k in range(12):
        data.ctrl[push] = 0.001 * k
        wc = mon.step()
        times.append(wc.time_s)
        assert wc.step == k + 1 and data.ctrl[push] == 0.001 * k
    np.testing.assert_allclose(times, h * np.arange(12), atol=1e-12)
    assert data.time == pytest.approx(12 * h, abs=1e-12) and model.opt.timestep == h
    ref = mon.refine
    assert ref["rejected_steps"] >= 1 and ref["max_level"] == 2 and ref["refined_steps"] >= 1
    # from a snapshot, the same step twice
    snap = dict(state=np.zeros_like(mon._snaps[0]["state"]), ok=None)
    mon._snapshot(snap)
    mon._finish_half(mon._query_half())
    q1 = data.qpos.copy()
    mon._restore(snap)
    mon._finish_half(mon._query_half())
    np.testing.assert_array_equal(data.qpos, q1)
    mon.detach()


def test_a_step_is_never_taken_back_past_a_mode_switch_or_a_new_pose(tube):
    """The last query step's start is a valid place to go back to only while the data are where
    that step left them: after native steps, a reset or a new pose, a bad configuration is kept
    (and reported) rather than the run rewound."""
    pp = PenaltyParams(reject_penetration_frac=1e-9)
    model, data, mon = _pressed_wire(tube, penalty=pp)
    base = int(mon.chain.bodies[0])
    model.body_pos[base] -= (2.0 - mon.chain.radius_mm + 0.2) * 1e-3 * np.array([0.0, 1.0, 0.0])  # centred
    for _ in range(3):
        mon.step()
    mon.set_mode("native")
    for _ in range(50):
        mon.step()
    mon.set_mode("query")
    model.body_pos[base] += (2.0 - mon.chain.radius_mm + 0.2) * 1e-3 * np.array([0.0, 1.0, 0.0])  # into the wall
    rejected = mon.refine["rejected_steps"]
    wc = mon.step()
    assert mon.refine["rejected_steps"] == rejected
    h = float(model.opt.timestep)
    assert wc.step == 54 and mon.steps == 54 and wc.time_s == pytest.approx(53 * h, abs=1e-12)
    assert data.time == pytest.approx(54 * h, abs=1e-12) and wc.max_penetration_mm > 0.1
    # the same in a user loop: a new pose between two query steps
    model2, data2, mon2 = _pressed_wire(tube, penalty=pp)
    model2.body_pos[base] -= (2.0 - mon2.chain.radius_mm + 0.2) * 1e-3 * np.array([0.0, 1.0, 0.0])
    for _ in range(5):
        mon2.step()
    data2.qpos[:] = 0.0
    model2.body_pos[base] += (2.0 - mon2.chain.radius_mm + 0.2) * 1e-3 * np.array([0.0, 1.0, 0.0])
    data2.qvel[:] = 0.0
    data2.qpos[0] = data2.qpos[0] + 1e-6        # a state the last step did not leave
    rejected = mon2.refine["rejected_steps"]
    wc2 = mon2.step()
    assert mon2.refine["rejected_steps"] == rejected and wc2.max_penetration_mm > 0.1
    assert wc2.step == 6 and data2.time == pytest.approx(6 * h, abs=1e-12)
    mon.detach()
    mon2.detach()


def test_step_rejection_off_is_the_plain_step(yscene):
    """``max_halvings=0`` takes no sub-steps; a run that never exceeds the threshold is the same
    with rejection on."""
    off = run_scenario(yscene, target=2, mode="query", steps=600, seed=3, drive=FAST,
                       penalty=PenaltyParams(max_halvings=0))
    on = run_scenario(yscene, target=2, mode="query", steps=600, seed=3, drive=FAST)
    assert on.summary["refine"]["rejected_steps"] == 0 and off.summary["refine"]["substeps"] == 0
    for k in ("position_mm", "penetration_mm", "applied_force_n", "step_tip_mm"):
        np.testing.assert_array_equal(on.arrays[k], off.arrays[k])


def test_step_rejection_parameters_are_checked():
    for bad in ({"max_halvings": -1}, {"max_halvings": 7}, {"max_halvings": 1.5}, {"refine_hold_steps": 0},
                {"reject_penetration_frac": 0.0}, {"reject_penetration_frac": float("nan")}):
        with pytest.raises(InputError, match=next(iter(bad))):
            PenaltyParams(**bad)
