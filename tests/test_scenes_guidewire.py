"""Guidewire presets and their MuJoCo chain: stiffness from E and I, shaped soft tip, mass, actuators."""

import math

import numpy as np
import pytest

from recon.errors import InputError
from scenes.guidewire import INCH_MM, WIRE_PRESETS, WireParams, guidewire_spec, wire_preset


@pytest.mark.parametrize("name,inch", [("0.014", 0.014), ("0.018", 0.018), ("0.035", 0.035)])
def test_presets_follow_the_clinical_diameters_and_beam_theory(name, inch):
    w = wire_preset(name)
    assert w.outer_diameter_mm == pytest.approx(inch * INCH_MM)
    d = w.outer_diameter_mm * 1e-3
    assert w.second_moment_m4 == pytest.approx(math.pi * d ** 4 / 64)
    assert w.bending_stiffness_nm2 == pytest.approx(w.youngs_modulus_gpa * 1e9 * math.pi * d ** 4 / 64)
    k = w.joint_stiffness()
    l = w.length_mm / w.segments * 1e-3
    assert k[0] == pytest.approx(w.bending_stiffness_nm2 / l)
    nt = w.tip_segments
    assert nt >= 1
    np.testing.assert_allclose(k[-nt:], w.tip_stiffness_ratio * k[0])
    assert w.rest_angles().sum() == pytest.approx(math.radians(w.tip_angle_deg))
    assert np.all(w.rest_angles()[:-nt] == 0)


def test_preset_names_and_overrides():
    assert wire_preset('0.035"') is WIRE_PRESETS["0.035"]
    assert wire_preset(".018in").name == "0.018"
    assert wire_preset("0.014", segments=40).segments == 40
    with pytest.raises(InputError, match="wire preset"):
        wire_preset("0.020")
    with pytest.raises(InputError, match="segment length"):
        WireParams("x", outer_diameter_mm=1.0, length_mm=40.0, segments=80, tip_length_mm=5.0)
    with pytest.raises(InputError, match="joint"):
        WireParams("x", outer_diameter_mm=0.5, length_mm=100.0, joint="slider")


def test_tip_friction_of_the_hydrophilic_tip():
    """The presets' tips are frictionless (one-row contacts), the shafts keep their friction;
    ``tip_contact`` makes the tip geoms outrank the walls with the given stiffness; a custom
    wire's tip has the shaft's friction unless told."""
    w = wire_preset("0.035")
    assert w.tip_friction == 0.0 and w.tip_friction_value == 0.0 and w.friction == 0.1
    n, nt = w.segments, w.tip_segments
    contact = {"priority": 2, "solref": [0.002, 1.0], "solimp": [0.99, 0.9999, 1e-4, 0.5, 2.0]}
    for tc in (None, contact):
        m = guidewire_spec(w, tip_contact=tc).compile()
        ids = [m.geom(f"wire_geom{i}").id for i in range(n)]
        shaft, tip = ids[:n - nt], ids[n - nt:]
        assert np.all(m.geom_condim[shaft] == 3) and np.all(m.geom_friction[shaft, 0] == pytest.approx(0.1))
        assert np.all(m.geom_condim[tip] == 1) and np.all(m.geom_friction[tip, 0] == 0)
        assert np.all(m.geom_priority[shaft] == 0)
        if tc is None:
            assert np.all(m.geom_priority[tip] == 0)
        else:
            assert np.all(m.geom_priority[tip] == 2)
            np.testing.assert_allclose(m.geom_solref[tip], np.tile(contact["solref"], (nt, 1)))
            np.testing.assert_allclose(m.geom_solimp[tip], np.tile(contact["solimp"], (nt, 1)))
    # a tip with the shaft's friction: nothing to outrank
    custom = WireParams("x", outer_diameter_mm=0.5, length_mm=100.0, segments=40)
    assert custom.tip_friction is None and custom.tip_friction_value == custom.friction
    m = guidewire_spec(custom, tip_contact=contact).compile()
    assert np.all(m.geom_priority == 0) and np.all(m.geom_condim == 3)
    for bad in (-0.1, float("nan"), float("inf"), True, "0"):
        with pytest.raises(InputError, match="tip_friction"):
            wire_preset("0.014", tip_friction=bad)
    # numpy numbers are numbers
    assert wire_preset("0.014", friction=np.float32(0.1), tip_friction=np.int64(0)).tip_friction == 0
    # a frictionless preset stays frictionless at its tip: the tip still outranks the walls
    from scenes.mjcf import SceneOptions, tip_contact

    w0 = wire_preset("0.018", friction=0.0)
    tc = tip_contact(SceneOptions(), w0)
    assert tc is not None and tc["priority"] == 2
    m = guidewire_spec(w0, tip_contact=tc).compile()
    tip = [m.geom(f"wire_geom{i}").id for i in range(w0.segments - w0.tip_segments, w0.segments)]
    assert np.all(m.geom_priority[tip] == 2) and np.all(m.geom_condim[tip] == 1)


@pytest.mark.parametrize("joint", ["hinge", "ball"])
def test_compiled_chain_matches_the_parameters(joint):
    import mujoco

    w = wire_preset("0.018", joint=joint)
    m = guidewire_spec(w).compile()
    assert m.nbody - 1 == w.segments
    bend = [j for j in range(m.njnt) if "bend" in m.joint(j).name]
    k = w.joint_stiffness()
    if joint == "hinge":
        assert len(bend) == 2 * (w.segments - 1)
        np.testing.assert_allclose(m.jnt_stiffness[bend], np.repeat(k, 2))
        # shaped tip = the x hinges' spring reference
        xs = [j for j in bend if m.joint(j).name.endswith("x")]
        assert m.qpos_spring[m.jnt_qposadr[xs]].sum() == pytest.approx(math.radians(w.tip_angle_deg))
    else:
        assert len(bend) == w.segments - 1
        np.testing.assert_allclose(m.jnt_stiffness[bend], k)
    dof = m.jnt_dofadr[bend]
    np.testing.assert_allclose(m.dof_damping[dof], m.jnt_stiffness[bend] * w.damping_time_s)
    # mass from the density: capsules of radius d/2 and length l (cylinder + one sphere per segment)
    assert m.body_mass[1:].sum() == pytest.approx(w.mass_kg(), rel=1e-9)
    # actuators: push (slide, m/s) and spin (hinge about the tangent, rad/s)
    push, spin = m.actuator("wire_push"), m.actuator("wire_spin")
    assert m.jnt_type[m.actuator_trnid[push.id, 0]] == mujoco.mjtJoint.mjJNT_SLIDE
    assert m.jnt_type[m.actuator_trnid[spin.id, 0]] == mujoco.mjtJoint.mjJNT_HINGE
    np.testing.assert_allclose(m.actuator_ctrlrange[push.id], [-w.push_speed_max_m_s, w.push_speed_max_m_s])
    # the wire runs along +z: straight rest shape except for the tip
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    if joint == "hinge":
        np.testing.assert_allclose(d.xpos[1:, :2], 0.0, atol=1e-12)
        assert d.site_xpos[0, 2] == pytest.approx(w.length_mm * 1e-3)
