"""MuJoCo scenes: units, provenance, sites, save/reload round trip and the push test."""

import numpy as np
import pytest

from recon.mesh import mesh_graph
from scenes.build import SceneParams, build_scene
from scenes.mjcf import GEOM_USER, KIND_LUMEN, KIND_SHEATH, KIND_WALL, compare_models

from _scene_graphs import loop, straight_tube, y_bifurcation


@pytest.fixture(scope="module")
def y_scene(tmp_path_factory):
    g = y_bifurcation()
    surface = mesh_graph(g, levels=2)
    out = tmp_path_factory.mktemp("y_scene")
    rep = build_scene(g, surface, out, formats=("mjcf",), wire="0.018", params=SceneParams(push_steps=600))
    return g, surface, out, rep


def test_proxy_geoms_are_the_proxies_in_metres(y_scene):
    import mujoco

    g, surface, out, rep = y_scene
    m = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    npz = np.load(out / "vessel.npz")
    user = m.geom_user
    kind = user[:, GEOM_USER.index("kind")]
    lum = np.nonzero(kind == KIND_LUMEN)[0]
    assert len(lum) == len(npz["lumen_p0"]) == rep["lumen"]["count"]
    assert np.sum(kind == KIND_WALL) == rep["walls"]["count"]
    for gi in lum:
        b, s = int(user[gi, 1]), int(user[gi, 2])
        j = np.nonzero((npz["lumen_branch"] == b) & (npz["lumen_segment"] == s))[0][0]
        assert m.geom(gi).name == f"lumen_b{b}_s{s}"
        mid_mm = 0.5 * (npz["lumen_p0"][j] + npz["lumen_p1"][j])
        # mm -> m; MuJoCo's XML writer keeps 6 significant digits (a few 1e-9 m here)
        np.testing.assert_allclose(d.geom_xpos[gi], mid_mm * 1e-3, rtol=1e-5, atol=1e-9)
        half = 0.5 * np.linalg.norm(npz["lumen_p1"][j] - npz["lumen_p0"][j])
        np.testing.assert_allclose(m.geom_size[gi, :2], np.array([0.5 * (npz["lumen_r0"][j] + npz["lumen_r1"][j]),
                                                                  half]) * 1e-3, rtol=1e-5)
    # the graph's end nodes are sites, positions in metres; the inlet is the root end
    for n in g.ends():
        np.testing.assert_allclose(d.site_xpos[m.site(f"end_{n}").id], g.nodes[n] * 1e-3, rtol=1e-5, atol=1e-9)
    assert rep["inlet"]["node"] == g.roots()[0]
    np.testing.assert_allclose(d.site_xpos[m.site("inlet").id], g.nodes[g.roots()[0]] * 1e-3, rtol=1e-5, atol=1e-9)
    # collisions: walls and sheath collide with the wire only; lumen and surface never
    wall = np.nonzero(np.isin(kind, (KIND_WALL, KIND_SHEATH)))[0]
    wire = [i for i in range(m.ngeom) if m.geom(i).name.startswith("wire/")]
    assert np.all(m.geom_contype[lum] == 0) and np.all(m.geom_conaffinity[lum] == 0)
    assert m.geom_contype[m.geom("vessel_surface").id] == 0
    for a, b in ((wall[0], wire[0]), (wall[0], wall[1]), (wire[0], wire[5])):
        collide = (m.geom_contype[a] & m.geom_conaffinity[b]) or (m.geom_contype[b] & m.geom_conaffinity[a])
        assert bool(collide) == ((a in wall) != (b in wall))


def test_save_reload_gives_the_same_compiled_model(y_scene):
    import mujoco

    g, surface, out, rep = y_scene
    m1 = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    spec = mujoco.MjSpec.from_file(str(out / "scene.xml"))
    m2 = spec.compile()
    (out / "resaved.xml").write_text(spec.to_xml())
    m3 = mujoco.MjModel.from_xml_path(str(out / "resaved.xml"))
    assert compare_models(m1, m2) == []
    assert compare_models(m1, m3) == []
    # the check is not vacuous
    m3.geom_size[5, 0] *= 1.01
    assert any(d.startswith("geom_size") for d in compare_models(m1, m3))


def test_report_states_the_checks(y_scene):
    _, _, out, rep = y_scene
    # the model compiled from the MjSpec and the one reloaded from scene.xml agree to the XML
    # writer's 6 significant digits
    assert rep["mjcf"]["roundtrip_differences"] == []
    import mujoco

    m_xml = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    assert compare_models(m_xml, mujoco.MjModel.from_binary_path(str(out / "scene.mjb")), rtol=0, atol=0) == []
    assert rep["walls"]["gap_below_instrument"] and rep["walls"]["gap_max_mm"] < 0.018 * 25.4
    assert rep["mjcf"]["compile_seconds"] > 0 and rep["push"]["steps_per_second"] > 0
    assert rep["mjcf"]["timestep_s"] == pytest.approx(1e-3)
    assert (out / "assets" / "vessel_surface.obj").is_file()


# A plain push (the build's check, no navigation) with the solid-core 0.014" (its shaft's EI to the
# tip): the tapered navigation preset bows under a plain push around the loop (path per push 0.63),
# which says nothing about the scene; docs/navigation.md has that preset's side effects.
SOLID_014 = {"distal_length_mm": 0.0, "push_force_max_n": 0.2}


@pytest.mark.parametrize("make,wire", [(straight_tube, "0.035"), (y_bifurcation, "0.018"), (loop, "0.014-solid")],
                         ids=["tube", "Y", "loop"])
def test_pushed_wire_stays_in_the_lumen(make, wire, tmp_path):
    from scenes.guidewire import wire_preset

    wire = wire_preset("0.014", **SOLID_014) if wire == "0.014-solid" else wire
    g = make()
    rep = build_scene(g, mesh_graph(g, levels=2), tmp_path, formats=("mjcf",), wire=wire,
                      params=SceneParams(push_steps=1500, push_speed_m_s=0.02))
    p = rep["push"]
    assert p["stable"]
    # the tip went in: at least 60 % of the commanded 30 mm along the inlet tangent (the rest is
    # the tip bending away from the tangent and wall friction)
    assert p["tip_travel_mm"] > 18.0
    # every axis point past the inlet stayed within one wire radius of the lumen proxy union
    assert p["max_excursion_mm"] <= p["tolerance_mm"]
    assert p["inside"]
    # the tip followed its push along the centrelines (tube, Y and loop have no stalling bend);
    # the push joint ran at up to the commanded 20 mm/s (less where the walls hold the wire back)
    assert 15.0 < p["pushed_mm"] <= 30.0 + 1e-6
    assert p["tip_path_per_push"] > 0.85


def test_path_distances_run_along_the_graph_both_ways():
    """Centreline distance from the inlet: along a branch from either of its nodes, whichever is
    nearer (a loop's far side is reached against the flow); not connected: infinite."""
    from recon.graph import VascularGraph
    from scenes.build import path_distances, tip_progress
    from scenes.proxies import centerline_sections, lumen_proxies

    g = VascularGraph()
    for n, p in enumerate([(0, 0, 0), (10, 0, 0), (20, 5, 0), (20, -5, 0), (50, 50, 0), (60, 50, 0)]):
        g.add_node(p, n)
    line = lambda a, b, k=11: np.linspace(a, b, k)           # noqa: E731
    g.add_branch(0, 1, line((0, 0, 0), (10, 0, 0)), np.full(11, 1.0))
    g.add_branch(1, 2, line((10, 0, 0), (20, 5, 0)), np.full(11, 0.8))
    g.add_branch(3, 1, line((20, -5, 0), (10, 0, 0)), np.full(11, 0.8))       # flows into node 1
    g.add_branch(4, 5, line((50, 50, 0), (60, 50, 0)), np.full(11, 1.0))      # another tree
    lumen = lumen_proxies(centerline_sections(g.validate()))
    d = path_distances(g, lumen, 0)
    side = float(np.hypot(10, 5))
    for j in range(len(lumen)):
        if lumen.branch[j] == 2:        # from node 3 (source) to node 1: measured from node 1
            np.testing.assert_allclose(d[j], 10.0 + side - np.array([lumen.s0[j], lumen.s1[j]]), atol=1e-9)
        elif lumen.branch[j] == 3:
            assert np.all(np.isinf(d[j]))
        else:
            a = {0: 0.0, 1: 10.0}[int(lumen.branch[j])]
            np.testing.assert_allclose(d[j], a + np.array([lumen.s0[j], lumen.s1[j]]), atol=1e-9)
    # a point beside the middle of branch 1 is 10 + side / 2 from the inlet
    mid = 0.5 * (np.array([10.0, 0, 0]) + np.array([20.0, 5, 0])) + np.array([0.1, -0.2, 0.3])
    assert tip_progress(mid, lumen, d) == pytest.approx(10.0 + 0.5 * side, abs=0.3)


def test_a_wire_leaving_through_the_outlet_is_not_an_escape(shared_data, tmp_path):
    """BraVa's toy tube (20 mm, radius 1.25 mm): a 1 s push at 20 mm/s takes the 0.014" wire's
    tip out of the tube's far end. Past the outlet's end plane it is outside the lumen union by
    more than its radius, and the push check once called that an escape; it left through the
    opening. (Points before the end plane, or farther than two radii from its axis, are still
    tested against the lumen.)"""
    from recon.graph_io import read_graph

    g = read_graph(shared_data / "brava" / "straight_tube.swc")
    rep = build_scene(g, mesh_graph(g, levels=2), tmp_path, formats=("mjcf",), wire="0.014",
                      params=SceneParams(push_steps=1000, push_speed_m_s=0.02))
    p = rep["push"]
    end = max(float(np.asarray(b.points)[:, 0].max()) for b in g.branches.values())
    assert p["tip_advance_mm"] > end - 2.0 + 0.5          # the tip is past the far end (inserted 2 mm)
    assert p["outside_through_outlet"] and p["inside"] and p["max_excursion_mm"] <= p["tolerance_mm"]


def test_wall_contacts_take_the_scene_contact_parameters(y_scene):
    """The walls outrank the wire's shaft (geom priority): a wall contact has the solref/solimp
    the options set, not their average with the wire geoms' MuJoCo defaults (a softer contact),
    and the larger friction. The presets' hydrophilic tips outrank the walls with the same
    solref/solimp: a tip contact is frictionless, one constraint row."""
    import mujoco

    from scenes.guidewire import wire_preset
    from scenes.mjcf import TIP_PRIORITY, WALL_PRIORITY, SceneOptions

    g, surface, out, rep = y_scene
    m = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    d = mujoco.MjData(m)
    kind = m.geom_user[:, GEOM_USER.index("kind")]
    wall = np.isin(kind, (KIND_WALL, KIND_SHEATH))
    w = wire_preset("0.018")
    wire_geoms = [m.geom(f"wire/wire_geom{i}").id for i in range(w.segments)]
    tip = np.zeros(m.ngeom, bool)
    tip[wire_geoms[w.segments - w.tip_segments:]] = True
    assert w.tip_friction == 0.0 and 0 < w.tip_segments < w.segments
    assert np.all(m.geom_priority[wall] == WALL_PRIORITY) and np.all(m.geom_priority[tip] == TIP_PRIORITY)
    assert np.all(m.geom_priority[~wall & ~tip] < WALL_PRIORITY)
    assert np.all(m.geom_condim[tip] == 1) and np.all(m.geom_friction[tip, 0] == 0)
    opt = SceneOptions()
    r_wire = 0.5 * 0.018 * 25.4e-3
    d.ctrl[m.actuator("wire/wire_push").id] = 0.03
    seen = {True: 0, False: 0}
    for _ in range(1500):
        mujoco.mj_step(m, d)
        for c in d.contact[:d.ncon]:
            assert wall[c.geom[0]] != wall[c.geom[1]]
            np.testing.assert_allclose(c.solref, [opt.contact_timeconst_s, opt.contact_dampratio])
            np.testing.assert_allclose(c.solimp, opt.wall_solimp(r_wire), rtol=1e-6)
            at_tip = bool(tip[c.geom[0]] or tip[c.geom[1]])
            if at_tip:
                assert c.dim == 1
            else:
                assert c.dim == 3
                np.testing.assert_allclose(c.friction[0], max(opt.wall_friction, 0.1))
            seen[at_tip] += 1
    assert seen[True] > 0 and seen[False] > 0, seen


def test_frictionless_scene_has_one_row_contacts(tmp_path):
    """Walls without friction and a frictionless wire: the walls' condim is 1 (they outrank the
    wire, so it is the contacts'), every contact is one constraint row, and the push still stays
    inside; with friction (a wire whose tip has the shaft's) the same scene has condim-3 contacts
    of a pyramid's four rows."""
    import mujoco

    from scenes.guidewire import wire_preset
    from scenes.mjcf import SceneOptions, wall_condim

    assert wall_condim(0.0) == 1 and wall_condim(0.05) == 3
    g = y_bifurcation()
    surface = mesh_graph(g, levels=2)
    rows = {}
    for name, wire, opt in (("frictionless", wire_preset("0.018", friction=0.0), SceneOptions(wall_friction=0.0)),
                            ("friction", wire_preset("0.018", tip_friction=None), SceneOptions())):
        out = tmp_path / name
        out.mkdir()
        rep = build_scene(g, surface, out, formats=("mjcf",), wire=wire,
                          params=SceneParams(push_steps=600, options=opt))
        assert rep["push"]["inside"]
        m = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
        kind = m.geom_user[:, GEOM_USER.index("kind")]
        wall = np.isin(kind, (KIND_WALL, KIND_SHEATH))
        want = 1 if name == "frictionless" else 3
        assert np.all(m.geom_condim[wall] == want)
        d = mujoco.MjData(m)
        d.ctrl[m.actuator("wire/wire_push").id] = 0.03
        ncon = nefc = 0
        for _ in range(1500):
            mujoco.mj_step(m, d)
            assert all(c.dim == want for c in d.contact[:d.ncon])
            ncon += d.ncon
            nefc += int(np.sum(d.efc_type == mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL)) + \
                int(np.sum(d.efc_type == mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS))
        assert ncon > 0
        rows[name] = nefc / ncon
    assert rows["frictionless"] == 1.0 and rows["friction"] == 4.0


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf")])
def test_bad_wall_friction_is_refused(bad):
    from recon.errors import InputError
    from scenes.mjcf import SceneOptions

    with pytest.raises(InputError, match="wall_friction"):
        SceneOptions(wall_friction=bad)


def test_a_vessel_in_parts_is_the_same_vessel(y_scene, tmp_path):
    """A scene built in attached parts (``parts/*.xml``) loads from XML to the model its MjSpec
    compiles, with the same vessel geoms (kind, provenance, pose, size) as the one-piece scene."""
    import mujoco

    g, surface, out, rep = y_scene
    rep2 = build_scene(g, surface, tmp_path, formats=("mjcf",), wire="0.018",
                       params=SceneParams(push_steps=200, mjcf_part_elements=60))
    parts = sorted((tmp_path / "parts").glob("vessel_part*.xml"))
    assert rep2["mjcf"]["parts"] == len(parts) >= 3
    assert rep2["mjcf"]["roundtrip_differences"] == []
    assert rep["mjcf"]["parts"] == 0 and not (out / "parts").exists()
    models = []
    for path in (out / "scene.xml", tmp_path / "scene.xml"):
        m = mujoco.MjModel.from_xml_path(str(path))
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        models.append((m, d))
    (m1, d1), (m2, d2) = models
    assert m1.ngeom == m2.ngeom and m2.nbody == m1.nbody + len(parts)

    def vessel_rows(m, d):
        user = m.geom_user
        sel = np.isin(user[:, 0], (KIND_WALL, KIND_LUMEN))
        rows = np.column_stack([user[sel], d.geom_xpos[sel] * 1e3, m.geom_size[sel] * 1e3,
                                m.geom_contype[sel], m.geom_conaffinity[sel], m.geom_priority[sel]])
        return rows[np.lexsort(rows.T[::-1])]

    # both XMLs keep 6 significant digits (positions ~50 mm: ~1e-4 mm)
    np.testing.assert_allclose(vessel_rows(m1, d1), vessel_rows(m2, d2), rtol=0, atol=1e-3)
    # lumen geoms of a split scene are unnamed (user data carry the ids)
    lum = np.nonzero(m2.geom_user[:, 0] == KIND_LUMEN)[0]
    assert all(m2.geom(int(i)).name == "" for i in lum)
    # the wire behaves the same in both
    assert rep2["push"]["inside"] and rep2["push"]["stable"]
