"""Guidewire model: a chain of capsule bodies with bending springs, pushed and turned at the inlet.

The wire is a discretised elastic rod. With ``n`` segments of length ``l = L / n`` and the
bending stiffness ``EI`` of a solid round rod (``I = pi d^4 / 64``), the rotational spring that
reproduces the rod's moment-curvature law ``M = EI kappa`` at the joint between two segments
(``kappa ~ theta / l``) is ``k = EI / l`` [N m / rad]. The distal ``tip_length_mm`` is softer
(``tip_stiffness_ratio``) and shaped: its rest shape bends by ``tip_angle_deg`` in total, spread
over the tip joints, as the shaped tips of angled wires are. Joint damping is ``c = k * tau``
(``damping_time_s``): the bending modes of a segment-scale rod are far faster than any
navigation motion, so they are kept overdamped and relax with time constant ``tau``.

Geometry (in the wire's own frame, metres): the base body sits at the origin and the chain runs
along +z; body ``i`` carries a capsule from its origin to ``(0, 0, l)`` of radius ``d / 2`` and the
next body starts at ``(0, 0, l)``. The base body has a slide joint (push/pull along +z) and a
hinge about +z (rotation), each driven by a velocity servo. Masses come from ``density``.

Presets (``WIRE_PRESETS``) follow the three common outer diameters (0.014", 0.018", 0.035"), with
push force limits of 0.5, 0.6 and 1 N (the order of the forces used to advance such wires; MuJoCo's
contacts are soft in acceleration, so a light wire pushed much harder sinks into the wall). Their
``E`` is that of superelastic nitinol (austenite, ~60 GPa) applied to the full outer diameter,
as the issue asks; the navigation wires (0.014", 0.018") have a tapered core: their distal
140 mm (170 mm) has a tenth of that EI (``distal_stiffness_ratio``, a ~0.2 mm core under a coil),
as neurovascular and peripheral wires do. A solid 0.356 mm nitinol rod along the whole wire
(EI 4.7e-5 N m^2) needs ``EI kappa^2 / 2`` = 0.9 N of push for every millimetre that enters a bend
of 5 mm radius: the wire stopped at the first bend of a carotid siphon under its 0.2 N push.
Calibrate ``youngs_modulus_gpa`` and the ratios against a bench measurement when it matters.
Their shafts have a sliding friction of 0.1 (PTFE-like); their soft tips are hydrophilic-coated
and frictionless (``tip_friction`` 0; wet hydrophilic coatings measure ~0.01-0.05), which makes
a tip contact one constraint row.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from recon.errors import InputError

__all__ = ["WireParams", "WIRE_PRESETS", "wire_preset", "guidewire_spec", "INCH_MM", "TIP_SHAPES", "tip_shape"]

INCH_MM = 25.4


@dataclass(frozen=True)
class WireParams:
    """A guidewire (SI units in the field names; lengths in mm as clinicians state them).

    Attributes
    ----------
    name : str
    outer_diameter_mm : float
    length_mm : float
        Simulated length (the part that can enter the vessel plus what lies before the inlet).
    segments : int
        Number of capsule bodies.
    youngs_modulus_gpa : float
        E of the shaft.
    tip_length_mm : float
        Length of the soft, shaped distal tip.
    tip_stiffness_ratio : float
        Tip EI as a fraction of the shaft EI.
    tip_angle_deg : float
        Total rest bend of the tip (0 = straight tip).
    distal_length_mm : float
        Length of the flexible distal shaft before the soft tip (0: none): the tapered core of
        a navigation wire, whose thin core (under a coil or polymer jacket that adds little
        bending stiffness) is far softer than the proximal shaft.
    distal_stiffness_ratio : float
        EI of that distal shaft as a fraction of the shaft EI (a solid core of diameter
        ``d_core`` inside the outer diameter ``d``: ``(d_core / d) ** 4``).
    density_kg_m3 : float
    friction : float
        Sliding friction coefficient against the wall (hydrophilic coatings: ~0.05-0.1).
    tip_friction : float or None
        The soft tip's coefficient (None: ``friction``). The presets' tips are hydrophilic-coated,
        as most angled and neurovascular wires' are (wet: ~0.01-0.05), and modelled frictionless
        (0): a tip contact is then one constraint row instead of a friction pyramid's four, and
        the tip is where a wire pressed on a wall touches most (73 % of the contacts of the
        0.035" wire pushed up the vmtk aorta). In a scene, tip contacts take this coefficient
        whatever the walls' (see :func:`guidewire_spec`'s ``tip_contact``).
    joint : str
        ``"hinge"`` (two perpendicular hinges per joint, the default: no twist, so rotation at the
        inlet reaches the tip at once, and 2 instead of 3 degrees of freedom per joint, which
        matters because a chain's mass matrix is dense: cost grows with the cube of its dofs) or
        ``"ball"`` (bending in both planes and twist, one isotropic spring).
    damping_time_s : float
        Relaxation time of the bending springs (joint damping = stiffness * this).
    push_speed_max_m_s, spin_speed_max_rad_s : float
        Control ranges of the push/pull and rotation velocity servos.
    push_force_max_n, spin_torque_max_nm : float
        Force/torque limits of the servos (what a hand or a robot can apply). The servo gains
        reach them at a speed error of ``push_speed_max_m_s`` (resp. the spin speed), so the
        servos work in their linear range at navigation speeds.
    driver_mass_kg, driver_inertia_kgm2 : float
        Inertia of what drives the wire at the inlet (the wire outside the model, a hand or a
        robot), as armature of the push and spin joints; it also keeps the servos' time
        constants (``driver_mass / gain``) above the time step.
    insert_mm : float
        Length of wire inside the vessel at the start (tip ahead of the inlet).
    """

    name: str
    outer_diameter_mm: float
    length_mm: float
    segments: int = 80
    youngs_modulus_gpa: float = 60.0
    tip_length_mm: float = 10.0
    tip_stiffness_ratio: float = 0.1
    tip_angle_deg: float = 30.0
    distal_length_mm: float = 0.0
    distal_stiffness_ratio: float = 1.0
    density_kg_m3: float = 6450.0
    friction: float = 0.1
    tip_friction: float | None = None
    joint: str = "hinge"
    damping_time_s: float = 0.05
    push_speed_max_m_s: float = 0.05
    spin_speed_max_rad_s: float = 6.283
    push_force_max_n: float = 2.0
    spin_torque_max_nm: float = 0.005
    driver_mass_kg: float = 0.05
    driver_inertia_kgm2: float = 1e-6
    insert_mm: float = 2.0

    def __post_init__(self):
        for f in ("outer_diameter_mm", "length_mm", "youngs_modulus_gpa", "tip_stiffness_ratio",
                  "density_kg_m3", "damping_time_s", "push_speed_max_m_s", "spin_speed_max_rad_s",
                  "push_force_max_n", "spin_torque_max_nm", "driver_mass_kg", "driver_inertia_kgm2"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"wire {self.name!r}: {f}={v!r}, expected a positive number")
        if not (isinstance(self.segments, int) and self.segments >= 2):
            raise InputError(f"wire {self.name!r}: segments={self.segments!r}, expected an integer >= 2")
        if self.joint not in ("ball", "hinge"):
            raise InputError(f"wire {self.name!r}: joint={self.joint!r}, expected 'ball' or 'hinge'")
        if not (0 <= self.tip_length_mm < self.length_mm):
            raise InputError(f"wire {self.name!r}: tip_length_mm={self.tip_length_mm!r}, expected 0 <= tip < length")
        if not (isinstance(self.distal_length_mm, (int, float)) and 0 <= self.distal_length_mm < self.length_mm):
            raise InputError(f"wire {self.name!r}: distal_length_mm={self.distal_length_mm!r}, expected 0 <= distal < length")
        v = self.distal_stiffness_ratio
        if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= 1):
            raise InputError(f"wire {self.name!r}: distal_stiffness_ratio={v!r}, expected 0 < ratio <= 1")
        if not (0 <= self.insert_mm <= self.length_mm):
            raise InputError(f"wire {self.name!r}: insert_mm={self.insert_mm!r}, expected 0 <= insert <= length")
        if not (0 <= self.tip_angle_deg <= 180):
            raise InputError(f"wire {self.name!r}: tip_angle_deg={self.tip_angle_deg!r}, expected 0..180")
        for f in ("friction", "tip_friction"):
            v = getattr(self, f)
            if v is None and f == "tip_friction":
                continue
            if isinstance(v, (bool, np.bool_)) or not (isinstance(v, (int, float, np.integer, np.floating))
                                                       and math.isfinite(v) and v >= 0):
                raise InputError(f"wire {self.name!r}: {f}={v!r}, expected a friction coefficient >= 0")
        if self.segment_length_mm < self.outer_diameter_mm:
            raise InputError(
                f"wire {self.name!r}: segment length {self.segment_length_mm:.3g} mm is shorter than the "
                f"diameter {self.outer_diameter_mm:g} mm; use fewer segments or a longer wire")

    # ------------------------------------------------------------------ derived
    @property
    def segment_length_mm(self) -> float:
        return self.length_mm / self.segments

    @property
    def second_moment_m4(self) -> float:
        """I = pi d^4 / 64 of the solid round section, m^4."""
        d = self.outer_diameter_mm * 1e-3
        return math.pi * d ** 4 / 64.0

    @property
    def bending_stiffness_nm2(self) -> float:
        """Shaft EI, N m^2."""
        return self.youngs_modulus_gpa * 1e9 * self.second_moment_m4

    @property
    def tip_friction_value(self) -> float:
        """The soft tip's friction coefficient (``tip_friction``, or ``friction`` when None)."""
        return float(self.friction if self.tip_friction is None else self.tip_friction)

    @property
    def tip_segments(self) -> int:
        """Number of distal segments (joints) that form the soft tip."""
        if self.tip_length_mm <= 0:
            return 0
        return int(min(self.segments - 1, max(1, round(self.tip_length_mm / self.segment_length_mm))))

    def joint_stiffness(self) -> np.ndarray:
        """Rotational stiffness of joints 1..n-1 (between segment i-1 and i), N m / rad."""
        l = self.segment_length_mm * 1e-3
        k = np.full(self.segments - 1, self.bending_stiffness_nm2 / l)
        nt = self.tip_segments
        nd = self.distal_segments
        if nd:
            k[len(k) - nt - nd:len(k) - nt] *= self.distal_stiffness_ratio
        if nt:
            k[-nt:] *= self.tip_stiffness_ratio
        return k

    @property
    def distal_segments(self) -> int:
        """Number of joints of the flexible distal shaft (between the proximal shaft and the tip);
        the joint at the base always keeps the shaft's stiffness."""
        if self.distal_length_mm <= 0:
            return 0
        free = self.segments - 2 - self.tip_segments
        return int(min(max(free, 0), max(1, round(self.distal_length_mm / self.segment_length_mm))))

    def rest_angles(self) -> np.ndarray:
        """Rest bend of joints 1..n-1, rad (the shaped tip)."""
        a = np.zeros(self.segments - 1)
        nt = self.tip_segments
        if nt and self.tip_angle_deg > 0:
            a[-nt:] = math.radians(self.tip_angle_deg) / nt
        return a

    def mass_kg(self) -> float:
        """Mass of the capsule chain (cylinders plus one end sphere each), kg."""
        r = 0.5 * self.outer_diameter_mm * 1e-3
        l = self.segment_length_mm * 1e-3
        per = math.pi * r * r * l + 4.0 / 3.0 * math.pi * r ** 3
        return self.density_kg_m3 * per * self.segments

    def summary(self) -> dict:
        d = asdict(self)
        d.update(segment_length_mm=self.segment_length_mm, second_moment_m4=self.second_moment_m4,
                 bending_stiffness_nm2=self.bending_stiffness_nm2, tip_segments=self.tip_segments,
                 joint_stiffness_shaft_nm_per_rad=float(self.joint_stiffness()[0]),
                 joint_stiffness_tip_nm_per_rad=float(self.joint_stiffness()[-1]), mass_kg=self.mass_kg())
        return d


WIRE_PRESETS: dict[str, WireParams] = {
    # neurovascular / coronary: 0.014" = 0.3556 mm
    # (a tapered core: the distal 140 mm has a tenth of the shaft's EI, a ~0.2 mm core)
    "0.014": WireParams("0.014", outer_diameter_mm=0.014 * INCH_MM, length_mm=160.0, segments=80,
                        tip_length_mm=6.0, tip_angle_deg=45.0, tip_stiffness_ratio=0.05,
                        distal_length_mm=140.0, distal_stiffness_ratio=0.1,
                        tip_friction=0.0, push_force_max_n=0.5),
    # peripheral: 0.018" = 0.4572 mm
    "0.018": WireParams("0.018", outer_diameter_mm=0.018 * INCH_MM, length_mm=200.0, segments=80,
                        tip_length_mm=10.0, tip_angle_deg=45.0, tip_stiffness_ratio=0.05,
                        distal_length_mm=170.0, distal_stiffness_ratio=0.1,
                        tip_friction=0.0, push_force_max_n=0.6),
    # aortic / general: 0.035" = 0.889 mm (angled hydrophilic wire)
    "0.035": WireParams("0.035", outer_diameter_mm=0.035 * INCH_MM, length_mm=300.0, segments=80,
                        tip_length_mm=30.0, tip_angle_deg=45.0, tip_stiffness_ratio=0.02,
                        tip_friction=0.0, push_force_max_n=1.0),
}


# tip shapes people use (``tip_shape``): name -> (total rest bend in degrees, share of the soft tip it
# is spread over, from the distal end); an angled tip bends over its last few millimetres, a J tip
# curls back on itself
TIP_SHAPES: dict[str, tuple[float, float]] = {
    "straight": (0.0, 1.0),
    "angled45": (45.0, 1.0),
    "angled60": (60.0, 1.0),
    "angled90": (90.0, 1.0),
    "J": (180.0, 1.0),
}


def tip_shape(wire: WireParams, name: str) -> WireParams:
    """``wire`` with the shaped tip ``name`` (a key of :data:`TIP_SHAPES`; ``"angled<deg>"`` for any
    angle from 0 to 180 degrees): the rest bend spread over the soft tip's joints."""
    key = str(name).strip()
    if key in TIP_SHAPES:
        ang = TIP_SHAPES[key][0]
    elif key.lower() == "j":
        ang = TIP_SHAPES["J"][0]
    elif key.lower().startswith("angled"):
        try:
            ang = float(key[6:])
        except ValueError:
            raise InputError(f"tip shape {name!r}: expected one of {sorted(TIP_SHAPES)} or angled<degrees>") from None
    else:
        raise InputError(f"tip shape {name!r}: expected one of {sorted(TIP_SHAPES)} or angled<degrees>")
    if not 0 <= ang <= 180:
        raise InputError(f"tip shape {name!r}: the angle must be 0..180 degrees")
    return replace(wire, tip_angle_deg=float(ang))


def wire_preset(name, **overrides) -> WireParams:
    """A preset (``"0.014"``, ``"0.018"``, ``"0.035"``, also accepted with a trailing ``in``/``"``)
    with fields replaced by ``overrides``; a :class:`WireParams` passes through (with overrides)."""
    if isinstance(name, WireParams):
        return replace(name, **overrides) if overrides else name
    key = str(name).strip().lower().rstrip('"').removesuffix("in").strip()
    if key.startswith("."):
        key = "0" + key
    if key not in WIRE_PRESETS:
        raise InputError(f"wire preset {name!r}: expected one of {sorted(WIRE_PRESETS)}")
    w = WIRE_PRESETS[key]
    return replace(w, **overrides) if overrides else w


# geom groups and collision bits shared with scenes.mjcf
WIRE_GROUP = 1
WIRE_CONTYPE, WIRE_CONAFFINITY = 1, 2


def guidewire_spec(wire: WireParams, *, prefix: str = "wire", tip_contact: dict | None = None):
    """A standalone :class:`mujoco.MjSpec` with the guidewire along +z from the origin, metres.

    Names: bodies ``{prefix}_base``, ``{prefix}_seg{i}`` (``i`` = 1..n-1), joints ``{prefix}_push``
    (slide), ``{prefix}_spin`` (hinge), ``{prefix}_bend{i}`` (ball, or ``_bend{i}x``/``y`` hinges),
    geoms ``{prefix}_geom{i}``, site ``{prefix}_tip``, actuators ``{prefix}_push`` and
    ``{prefix}_spin`` (velocity servos: ctrl in m/s and rad/s). Attach it into a scene with
    ``scene_spec.attach(guidewire_spec(w), frame=frame)`` where the frame's +z is the inlet tangent.

    The tip geoms have the friction ``wire.tip_friction_value``, and contact dimension 1 where it
    is 0. ``tip_contact`` (``priority``, ``solref``, ``solimp``; a scene's, see
    :func:`scenes.mjcf.tip_contact`) makes them outrank the walls, so that a tip contact takes
    the tip's friction and condim, with the walls' stiffness (also where it equals the shaft's:
    a frictionless preset stays frictionless at its tip); without it, or with ``tip_friction``
    None, the walls decide every wire contact.
    """
    import mujoco

    spec = mujoco.MjSpec()
    spec.modelname = f"guidewire_{wire.name}"
    spec.compiler.degree = False
    l = wire.segment_length_mm * 1e-3
    rad = 0.5 * wire.outer_diameter_mm * 1e-3
    k = wire.joint_stiffness()
    rest = wire.rest_angles()
    tau = wire.damping_time_s
    mat = spec.add_material(name=f"{prefix}_mat", rgba=[0.15, 0.15, 0.17, 1.0], specular=0.6, shininess=0.6)
    tipmat = spec.add_material(name=f"{prefix}_tipmat", rgba=[0.85, 0.55, 0.1, 1.0], specular=0.6)

    # a tip with a coefficient of its own takes it whatever the walls' (tip_contact); None: the shaft's
    own_tip = wire.tip_friction is not None

    def geom(body, i, tip):
        mu = wire.tip_friction_value if tip else wire.friction
        kw = {}
        if tip and own_tip and tip_contact is not None:
            kw = dict(priority=int(tip_contact["priority"]), solref=list(tip_contact["solref"]),
                      solimp=list(tip_contact["solimp"]))
        return body.add_geom(
            name=f"{prefix}_geom{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, l],
            size=[rad, 0, 0], density=wire.density_kg_m3, friction=[mu, 0.005, 0.0001],
            condim=3 if mu > 0 else 1, contype=WIRE_CONTYPE, conaffinity=WIRE_CONAFFINITY, group=WIRE_GROUP,
            material=(tipmat if tip else mat).name, info=f"guidewire segment {i}{' (tip)' if tip else ''}", **kw)

    base = spec.worldbody.add_body(name=f"{prefix}_base", pos=[0, 0, 0], info="guidewire base segment 0")
    # push/pull and rotation at the inlet: the whole wire slides and spins about the tangent
    push_range = wire.length_mm * 1e-3
    base.add_joint(name=f"{prefix}_push", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1],
                   range=[-push_range, push_range], limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                   damping=0.0, armature=wire.driver_mass_kg, info="push/pull along the inlet tangent")
    base.add_joint(name=f"{prefix}_spin", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1],
                   damping=0.0, armature=wire.driver_inertia_kgm2,
                   info="rotation about the inlet tangent")
    geom(base, 0, False)
    parent = base
    n = wire.segments
    nt = wire.tip_segments
    bend_axis = np.array([1.0, 0.0, 0.0])
    for i in range(1, n):
        ang = float(rest[i - 1])
        tip = i >= n - nt
        ki = float(k[i - 1])
        if wire.joint == "ball":
            # a ball joint's spring pulls towards the model pose: build the shaped tip bent
            quat = [math.cos(ang / 2), *(math.sin(ang / 2) * bend_axis)]
            body = parent.add_body(name=f"{prefix}_seg{i}", pos=[0, 0, l], quat=quat,
                                   info=f"guidewire segment {i}{' (tip)' if tip else ''}")
            body.add_joint(name=f"{prefix}_bend{i}", type=mujoco.mjtJoint.mjJNT_BALL,
                           stiffness=ki, damping=ki * tau, info=f"guidewire joint {i}")
        else:
            # hinges: built straight, the shaped tip is the springs' reference angle
            body = parent.add_body(name=f"{prefix}_seg{i}", pos=[0, 0, l],
                                   info=f"guidewire segment {i}{' (tip)' if tip else ''}")
            for ax, nm, ref in (([1, 0, 0], "x", ang), ([0, 1, 0], "y", 0.0)):
                body.add_joint(name=f"{prefix}_bend{i}{nm}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=ax,
                               stiffness=ki, damping=ki * tau, springref=ref,
                               info=f"guidewire joint {i}{nm}")
        geom(body, i, tip)
        parent = body
    parent.add_site(name=f"{prefix}_tip", pos=[0, 0, l], size=[rad, 0.005, 0.005], rgba=[1, 0.3, 0, 0.0],
                    info="guidewire tip")
    # velocity servos in their linear range at navigation speeds (see WireParams)
    kv_push = wire.push_force_max_n / wire.push_speed_max_m_s
    kv_spin = wire.spin_torque_max_nm / wire.spin_speed_max_rad_s
    a = spec.add_actuator(name=f"{prefix}_push", target=f"{prefix}_push",
                          trntype=mujoco.mjtTrn.mjTRN_JOINT, info="push/pull velocity servo, m/s")
    a.set_to_velocity(kv=kv_push)
    a.ctrlrange = [-wire.push_speed_max_m_s, wire.push_speed_max_m_s]
    a.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    a.forcerange = [-wire.push_force_max_n, wire.push_force_max_n]
    a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    s = spec.add_actuator(name=f"{prefix}_spin", target=f"{prefix}_spin",
                          trntype=mujoco.mjtTrn.mjTRN_JOINT, info="rotation velocity servo, rad/s")
    s.set_to_velocity(kv=kv_spin)
    s.ctrlrange = [-wire.spin_speed_max_rad_s, wire.spin_speed_max_rad_s]
    s.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    s.forcerange = [-wire.spin_torque_max_nm, wire.spin_torque_max_nm]
    s.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    return spec
