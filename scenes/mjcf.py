"""MuJoCo scene (MJCF, metres) built with :class:`mujoco.MjSpec`.

Layout of the model:

* body ``vessel`` (no joint, i.e. welded to the world) holding
  - ``vessel_surface``: the smooth surface as a mesh asset, visual only (group 0, no contacts);
  - wall capsules (unnamed, see below), the only vessel geoms that collide (group 3), in
    static child bodies (a dome each, and runs of nearly parallel ring segments), each turned so
    its z axis follows its capsules: MuJoCo prunes collision candidates with bounding boxes in
    the body's inertial frame, and boxes of oblique capsules in a world-aligned frame would all
    overlap the wire;
  - ``lumen_*``: lumen proxies, capsules of the mean radius of their round cone (group 4, no
    contacts), for queries and display;
* body ``sheath`` (static, z along the inlet tangent): a straight introducer sheath, capsules
  ``sheath_r<k>`` continuing the inlet's wall ring backwards, that holds the part of the wire
  not yet in the vessel;
* sites ``inlet`` (its +z is the inlet tangent) and ``end_<node id>`` at every vessel end;
* the guidewire of :mod:`scenes.guidewire`, attached under ``wire/`` at the inlet along its
  tangent, tip ``insert_mm`` past the inlet, with actuators ``wire/wire_push`` (m/s) and
  ``wire/wire_spin`` (rad/s);
* camera ``overview`` looking at the vessel along its thinnest principal axis.

Provenance: every vessel geom's ``info`` names its branch and segment (used in compiler
errors); since ``info`` is not saved in XML, the same ids are in its ``user`` data:
``[kind, branch, segment, ring, piece, level]`` with kind 1 wall, 2 lumen, 3 sheath,
4 surface (see ``GEOM_USER``). Lumen geoms are named ``lumen_b<branch>_s<segment>`` in a scene
of one piece; wall geoms have no name. MuJoCo 4.0.1 adds elements one at a time at a cost that
grows with the model (it re-signs the whole spec on every added element and checks names
against all others: mujoco issue #3397), whether through MjSpec or when parsing XML, so a
whole-brain vessel (~80 000 geoms) is built in *parts* of ``PART_ELEMENTS`` elements, each its
own MjSpec attached under ``vessel`` and written as ``parts/vessel_part<k>.xml``, which
``scene.xml`` attaches (``<asset><model>`` + ``<attach>``): each part costs the square of its own
size, not of the whole scene's (see :func:`build_mjcf_spec`). The wall rings are also built on
merged straight runs (``ProxyParams.wall_merge_tol_frac``).

Contacts: the wall and sheath geoms have geom ``priority`` 1 (the wire's is 0), so a wall
contact takes the walls' ``solref``/``solimp`` as :class:`SceneOptions` sets them; at equal
priority MuJoCo would average them with the wire geoms' defaults (solref 0.02 s, solimp
0.9-0.95), a contact about five times softer, in which the light tip of a wire sank past the
lumen by more than its radius. Their friction is the larger of ``wall_friction`` and the wire's
(what MuJoCo takes at equal priority). A wire whose soft tip has a friction of its own
(``WireParams.tip_friction``; the presets' hydrophilic tips are frictionless) has tip geoms of
priority 2 with the walls' solref/solimp (:func:`tip_contact`): a tip contact takes the tip's
coefficient, and a frictionless one is a single constraint row (condim 1).

Options (:class:`SceneOptions`) are tuned for a thin, light, stiff wire in a rigid vessel:
1 ms steps (real time at 1000 steps/s); MuJoCo's ``discrete`` integrator, which solves the
constraints and the implicit velocity update in one step in the metric ``M + hD + h^2 K``, so
the wire's stiff, overdamped bending springs and the servos are implicit (stable at 1 ms) and no
second factorisation of the 160-dof chain's dense mass matrix is needed (``implicitfast`` and
``euler`` with implicit damping refactor ``M + hD`` after the solve and measure slower, see
``tools/bench_scene.py --levers``); the PGS solver (a wire touches the wall at a few points, so
the dual problem is tiny, where Newton factorises a dense 160 x 160 Hessian every iteration);
a pyramidal friction cone (walls without friction, with a frictionless wire, get condim 1: one
constraint row a contact instead of four, see :func:`wall_condim`); contacts critically damped
with a 2 ms time constant, impedance 0.99-0.9999 over a width of a quarter of the wire radius.
"""

from __future__ import annotations

import math
import numbers
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.errors import InputError
from recon.units import M_PER_MM

from ._geometry import quat_z_to
from .guidewire import WireParams, guidewire_spec
from .proxies import DOME_SOURCE, DOME_TARGET, PATCH, RING, LumenProxies, WallProxies

__all__ = ["SceneOptions", "Inlet", "build_mjcf_spec", "write_mjcf", "compare_models",
           "GEOM_USER", "WALL_GROUP", "LUMEN_GROUP", "SURFACE_GROUP", "WALL_PRIORITY", "TIP_PRIORITY",
           "tip_contact", "wall_condim"]

SURFACE_GROUP, WALL_GROUP, LUMEN_GROUP = 0, 3, 4
WALL_CONTYPE, WALL_CONAFFINITY = 2, 1       # collides with the wire (contype 1, conaffinity 2) only
WALL_PRIORITY = 1                           # above the wire's 0: wall contact parameters apply as set
TIP_PRIORITY = 2                            # a tip with its own friction outranks the walls (tip_contact)
GEOM_USER = ("kind", "branch", "segment", "ring", "piece", "level")
KIND_WALL, KIND_LUMEN, KIND_SHEATH, KIND_SURFACE = 1, 2, 3, 4
SHEATH = 3
PART_ELEMENTS = 4000   # vessel proxy elements per attached part (see build_mjcf_spec)


@dataclass(frozen=True)
class SceneOptions:
    """Simulation options written into the MJCF (SI units).

    Attributes
    ----------
    timestep_s : float
    integrator : str            ``discrete`` (default) | ``implicitfast`` | ``implicit`` | ``euler`` | ``rk4``
    solver : str                ``pgs`` (default) | ``newton`` | ``cg``
    iterations, ls_iterations : int
    tolerance : float
    cone : str                  ``pyramidal`` | ``elliptic``
    gravity_m_s2 : tuple        in scene (patient) coordinates
    contact_timeconst_s : float solref time constant of wall contacts (>= 2 timesteps unless
                                the integrator is ``discrete``, which treats constraint springs
                                implicitly)
    contact_dampratio : float
    solimp : tuple              (dmin, dmax, width [m], midpoint, power); width None = wire radius / 4
    wall_friction : float        sliding friction of the walls (the contacts take the larger of it and
                                the wire's); 0 with a frictionless wire gives one-row contacts
                                (condim 1, see :func:`wall_condim`)
    """

    timestep_s: float = 1e-3
    integrator: str = "discrete"
    solver: str = "pgs"
    iterations: int = 20
    ls_iterations: int = 10
    tolerance: float = 1e-8
    cone: str = "pyramidal"
    gravity_m_s2: tuple = (0.0, 0.0, -9.81)
    contact_timeconst_s: float = 2e-3
    contact_dampratio: float = 1.0
    solimp: tuple = (0.99, 0.9999, None, 0.5, 2.0)
    wall_friction: float = 0.05

    def __post_init__(self):
        if not (self.timestep_s > 0 and math.isfinite(self.timestep_s)):
            raise InputError(f"timestep_s={self.timestep_s!r}: expected a positive number of seconds")
        if self.integrator not in ("implicitfast", "implicit", "euler", "discrete", "rk4"):
            raise InputError(f"integrator={self.integrator!r}: expected implicitfast, implicit, euler, discrete or rk4")
        if self.solver not in ("newton", "cg", "pgs"):
            raise InputError(f"solver={self.solver!r}: expected newton, cg or pgs")
        if self.cone not in ("pyramidal", "elliptic"):
            raise InputError(f"cone={self.cone!r}: expected pyramidal or elliptic")
        if not (self.contact_timeconst_s > 0 and math.isfinite(self.contact_timeconst_s)):
            raise InputError(f"contact_timeconst_s={self.contact_timeconst_s!r}: expected a positive number of seconds")
        if isinstance(self.wall_friction, bool) or not (isinstance(self.wall_friction, numbers.Real)
                                                         and math.isfinite(self.wall_friction)
                                                         and self.wall_friction >= 0):
            raise InputError(f"wall_friction={self.wall_friction!r}: expected a friction coefficient >= 0")
        if self.integrator != "discrete" and self.contact_timeconst_s < 2 * self.timestep_s:
            raise InputError(f"contact_timeconst_s={self.contact_timeconst_s!r}: expected >= 2 timesteps "
                             f"({2 * self.timestep_s:g} s) so contacts stay stable (any positive value with "
                             f"integrator='discrete', which treats constraint springs implicitly)")

    def apply(self, spec) -> None:
        """Write the global options into ``spec.option``."""
        import mujoco

        o = spec.option
        o.timestep = self.timestep_s
        o.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{self.integrator.upper()}")
        o.solver = getattr(mujoco.mjtSolver, f"mjSOL_{self.solver.upper()}")
        o.iterations = self.iterations
        o.ls_iterations = self.ls_iterations
        o.tolerance = self.tolerance
        o.cone = getattr(mujoco.mjtCone, f"mjCONE_{self.cone.upper()}")
        o.gravity = list(self.gravity_m_s2)
        o.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE

    def wall_solimp(self, wire_radius_m: float):
        s = list(self.solimp)
        if s[2] is None:
            s[2] = 0.25 * wire_radius_m
        return s


def tip_contact(options: SceneOptions, wire: WireParams) -> dict | None:
    """Contact parameters that make the guidewire's tip geoms outrank the walls
    (``priority`` ``TIP_PRIORITY``) with the walls' stiffness (``solref``, ``solimp``), so that a
    tip contact takes the tip's own friction (:attr:`WireParams.tip_friction`; frictionless tips
    make one-row contacts); None where the wire's tip has no coefficient of its own."""
    if wire.tip_friction is None:
        return None
    return {"priority": TIP_PRIORITY, "solref": [options.contact_timeconst_s, options.contact_dampratio],
            "solimp": options.wall_solimp(0.5 * wire.outer_diameter_mm * M_PER_MM)}


def wall_condim(friction: float) -> int:
    """Contact dimension of the wall and sheath geoms (which outrank the wire's, so theirs is the
    contact's): 3 (normal and sliding friction, a pyramid of four rows) or, where the friction
    coefficient is 0, 1 (the normal alone: the same contact in one row)."""
    return 3 if friction > 0 else 1


@dataclass(frozen=True)
class Inlet:
    """Where the wire enters: node id, point (3,) mm, unit tangent (3,) into the vessel, radius mm,
    and the wall ring at the inlet (ring points (K, 3) mm and wall radius mm) for the sheath."""

    node: int
    branch: int
    point: np.ndarray
    tangent: np.ndarray
    radius: float
    ring_points: np.ndarray
    wall_radius: float


def _site_size(radius_m: float) -> list:
    """A sphere site's size; the unused entries keep MuJoCo's defaults (0.005), which the XML
    writer leaves out, so a saved and reloaded model has the same ``site_size``."""
    return [radius_m, 0.005, 0.005]


def _wall_groups(walls, *, max_angle_deg=180.0, max_segments=None):
    """Index arrays of wall capsules that share a static body: a dome each, and runs of
    consecutive ring segments of a branch whose directions stay within ``max_angle_deg`` of the
    run's first segment (at most ``max_segments``; by default a branch's rings are one run).

    MuJoCo's broadphase pairs bodies before its midphase walks each body's bounding-volume tree,
    so fewer, larger static bodies cost less per step than many tight ones. Measured (plain
    ``mj_step`` of the BraVa whole-brain scene, 77 121 geoms, 0.014" wire, same clock): runs of
    at most 12 segments within 20 degrees, 2455 bodies, 5.1-5.5 ms a step (broadphase 3.1-3.4 ms);
    one run a branch, 493 bodies, 3.9-4.0 ms (broadphase 2.1 ms); the same contacts. The vmtk
    aorta scene is unchanged (0.861x / 0.862x CathSim per CPU second in the scene bench)."""
    groups = []
    if not len(walls):
        return groups
    d = walls.p1 - walls.p0
    cos_max = math.cos(math.radians(max_angle_deg))
    for bid in np.unique(walls.branch):
        sel = np.nonzero(walls.branch == bid)[0]
        for kd in (DOME_TARGET, DOME_SOURCE, PATCH):
            dome = sel[walls.kind[sel] == kd]
            if len(dome):
                groups.append(dome)
        ring = sel[walls.kind[sel] == RING]
        if not len(ring):
            continue
        segs = np.unique(walls.segment[ring])
        cur, ref = [], None
        for sgm in segs:
            idx = ring[walls.segment[ring] == sgm]
            v = d[idx].sum(axis=0)
            v = v / max(np.linalg.norm(v), 1e-300)
            if cur and ((max_segments is not None and len(cur) >= max_segments) or float(v @ ref) < cos_max):
                groups.append(np.concatenate(cur))
                cur, ref = [], None
            if ref is None:
                ref = v
            cur.append(idx)
        if cur:
            groups.append(np.concatenate(cur))
    return groups


def _sheath_length(wire, inlet) -> float:
    """Default sheath length, mm: enough to hold the shaped tip straight and guide the wire into
    the inlet (1.5 tips plus four inlet radii), not the whole proximal wire: every wire segment
    inside the sheath is tested against its capsules each step (a 113 mm sheath in the vmtk
    aorta cost ~12 % of the step time against 80 mm, with the same contacts)."""
    tip = wire.tip_length_mm if wire is not None else 0.0
    L = 1.5 * tip + 4.0 * inlet.radius
    return float(min(L, wire.length_mm - wire.insert_mm)) if wire is not None else L


def _quat_to_mat(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# MuJoCo (4.0.1) refuses a ``fromto`` shorter than about 2e-7 m ("fromto points too close in
# geom"); a capsule shorter than a micrometre is written as a sphere at its midpoint (a wall
# piece of a reconstruction at 0.04 mm voxels was 1e-8 m long)
_MIN_FROMTO_M = 1e-6


def _frame_quat(z_axis) -> list:
    return quat_z_to(np.asarray(z_axis, float)[None])[0].tolist()


def build_mjcf_spec(*, lumen: LumenProxies, walls: WallProxies, surface_vertices=None, surface_faces=None,
                    mesh_file: str | None = None, ends: dict | None = None, inlet: Inlet | None = None,
                    wire: WireParams | None = None, options: SceneOptions = SceneOptions(),
                    model_name: str = "vessel", sheath_length_mm: float | None = None,
                    part_elements: int | None = PART_ELEMENTS):
    """Build the scene's :class:`mujoco.MjSpec` (nothing is written to disk).

    Parameters
    ----------
    lumen, walls : proxies in mm (converted to metres here).
    surface_vertices : (v, 3) float64, mm, optional
        Smooth surface; used to aim the camera. The mesh itself is referenced by ``mesh_file``
        (relative to the scene's ``meshdir``, vertices in metres) and must be written by the caller
        (see :func:`write_mjcf`).
    ends : dict node id -> dict(point (3,) mm, tangent (3,) outward, branch, role), optional
        Vessel ends for the ``end_<id>`` sites.
    inlet : Inlet, optional
        Required with ``wire``.
    wire : WireParams, optional
    options : SceneOptions
    sheath_length_mm : float, optional
        Length of the introducer sheath (default: :func:`_sheath_length`).
    part_elements : int or None
        A vessel with more proxy elements (wall and lumen geoms plus wall bodies) than this is
        built in parts of at most this many, each its own MjSpec attached under ``vessel``
        (frames ``vessel_part<k>``, part bodies ``p<k>/vessel_part``), and :func:`write_mjcf`
        writes each part as ``parts/vessel_part<k>.xml``, which ``scene.xml`` attaches
        (``<asset><model>`` + ``<attach>``). MuJoCo adds elements one by one at a cost that grows
        with the size of the model (mujoco issue #3397), so building and parsing a whole-brain
        vessel in pieces of a few thousand elements is several times faster. Lumen geoms of a
        split scene are not named (their user data give kind, branch and segment). None: one piece.
    """
    import mujoco

    if wire is not None and inlet is None:
        raise InputError("inlet: required when a wire is placed")
    spec = mujoco.MjSpec()
    spec.modelname = model_name
    spec.compiler.degree = False
    spec.compiler.autolimits = True
    spec.meshdir = "assets"
    spec.nuser_geom = len(GEOM_USER)
    options.apply(spec)
    spec.visual.global_.offwidth = 1600
    spec.visual.global_.offheight = 1200
    spec.visual.quality.shadowsize = 4096
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.65, 0.65, 0.65]
    spec.visual.rgba.haze = [0.15, 0.18, 0.22, 1.0]
    wire_r = 0.5 * (wire.outer_diameter_mm if wire else 0.5) * M_PER_MM
    solimp = options.wall_solimp(wire_r)
    solref = [options.contact_timeconst_s, options.contact_dampratio]
    # the walls outrank the wire (geom priority), so a contact takes the walls' solref/solimp
    # as they are: at equal priority MuJoCo averages them with the wire geoms' defaults (solref
    # 0.02 s, solimp 0.9-0.95), which made the contacts ~5x softer than these options say; the
    # friction then is the walls', so they get the larger of the two coefficients (what MuJoCo
    # takes at equal priority)
    friction = max(options.wall_friction, wire.friction if wire is not None else 0.0)
    # without friction a contact needs one constraint row, not a pyramid's four (each row costs a
    # solve in the wire's dense metric: 1.2-1.3x the steps per second in the vmtk aorta)
    condim = wall_condim(friction)

    m_surface = spec.add_material(name="vessel_surface", rgba=[0.80, 0.22, 0.20, 0.35], specular=0.3,
                                  shininess=0.4)
    m_wall = spec.add_material(name="vessel_wall", rgba=[0.95, 0.75, 0.55, 0.5])
    m_lumen = spec.add_material(name="vessel_lumen", rgba=[0.25, 0.55, 0.95, 0.35])
    spec.worldbody.add_light(name="key", pos=[0, 0, 2], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                             diffuse=[0.6, 0.6, 0.6], specular=[0.2, 0.2, 0.2], castshadow=False)
    vessel = spec.worldbody.add_body(name="vessel", info="static vessel: surface, wall and lumen proxies")
    # a welded body: its inertia is irrelevant, so every vessel geom has mass 0

    if mesh_file is not None:
        mesh = spec.add_mesh(name="vessel_surface", file=mesh_file, info="smooth vessel surface (visual)")
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
        vessel.add_geom(name="vessel_surface", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="vessel_surface",
                        contype=0, conaffinity=0, group=SURFACE_GROUP, material=m_surface.name,
                        mass=0, userdata=[KIND_SURFACE, -1, -1, -1, -1, -1], info="smooth vessel surface")

    def capsule(name, a, b, r, user, info, group, material, collide, body=None, frame=None):
        """Add a capsule from world points ``a``-``b`` (mm) to ``body``, in the body's ``frame``
        (origin (3,) m, rotation (3, 3)) when given."""
        a = np.asarray(a, float) * M_PER_MM
        b = np.asarray(b, float) * M_PER_MM
        if frame is not None:
            o, rot = frame
            a, b = rot.T @ (a - o), rot.T @ (b - o)
        kw = dict(size=[r * M_PER_MM, 0, 0], group=group, material=material, userdata=user, info=info,
                  mass=0)
        if name is not None:
            kw["name"] = name
        if collide:
            kw.update(contype=WALL_CONTYPE, conaffinity=WALL_CONAFFINITY, condim=condim, priority=WALL_PRIORITY,
                      friction=[friction, 0.005, 0.0001], solref=solref, solimp=solimp)
        else:
            kw.update(contype=0, conaffinity=0)
        body = vessel if body is None else body
        if np.linalg.norm(b - a) < _MIN_FROMTO_M:
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, pos=(0.5 * (a + b)).tolist(), **kw)
        else:
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[*a, *b], **kw)

    def aligned_body(parent, pts_a, pts_b, info):
        """A static child body whose z axis follows the mean direction of the capsules (so
        their bounding boxes in the body frame, which MuJoCo's midphase prunes with, are tight)."""
        A = np.asarray(pts_a, float) * M_PER_MM
        B = np.asarray(pts_b, float) * M_PER_MM
        d = (B - A)
        if len(d) > 1:
            # the principal direction of the capsule axes (sign-free)
            _, _, vt = np.linalg.svd(d, full_matrices=False)
            z = vt[0]
        else:
            z = d[0]
        if np.linalg.norm(z) < 1e-12:
            z = np.array([0.0, 0.0, 1.0])
        z = z / np.linalg.norm(z)
        q = quat_z_to(z[None])[0]
        rot = _quat_to_mat(q)
        o = 0.5 * (A.mean(axis=0) + B.mean(axis=0))
        body = parent.add_body(pos=o.tolist(), quat=q.tolist(), info=info)
        # MuJoCo builds a body's collision bounding boxes in its inertial frame: state that frame
        # (the body frame) explicitly, since massless geoms leave it undefined (the body is
        # welded, so the nominal mass and inertia have no effect on the dynamics)
        body.explicitinertial = True
        body.mass = 1.0
        body.ipos = [0.0, 0.0, 0.0]
        body.iquat = [1.0, 0.0, 0.0, 0.0]
        body.inertia = [1e-3, 1e-3, 1e-3]
        return body, (o, rot)

    kind_tag = {RING: "r", DOME_TARGET: "dt", DOME_SOURCE: "ds", PATCH: "pt"}
    groups = _wall_groups(walls)
    n_elements = len(walls) + len(lumen) + len(groups)
    split = part_elements is not None and n_elements > part_elements
    parts = []        # (part spec, part body, elements so far)

    def holder(n):
        """The body that receives the next ``n`` elements: ``vessel``, or the current part."""
        if not split:
            return vessel
        if not parts or (parts[-1][2] and parts[-1][2] + n > part_elements):
            ps = mujoco.MjSpec()
            ps.modelname = f"vessel_part{len(parts)}"
            ps.compiler.degree = False
            ps.compiler.autolimits = True
            ps.nuser_geom = len(GEOM_USER)
            for m in (m_wall, m_lumen):
                ps.add_material(name=m.name, rgba=list(m.rgba))
            pb = ps.worldbody.add_body(name="vessel_part", info=f"vessel proxies, part {len(parts)}")
            parts.append([ps, pb, 0])
        parts[-1][2] += n
        return parts[-1][1]

    for idx in groups:
        b, s, kd = int(walls.branch[idx[0]]), int(walls.segment[idx[0]]), int(walls.kind[idx[0]])
        tag = kind_tag[kd]
        body, frame = aligned_body(holder(len(idx) + 1), walls.p0[idx], walls.p1[idx],
                                   f"wall group branch={b} from segment={s} kind={tag}")
        for j in idx:
            s, k, pc, lv = int(walls.segment[j]), int(walls.ring[j]), int(walls.piece[j]), int(walls.level[j])
            # wall geoms stay unnamed: MjSpec's name check is quadratic in the element count
            # (mujoco issue #3397), and the user data and info carry the provenance
            capsule(None, walls.p0[j], walls.p1[j], float(walls.radius[j]), [KIND_WALL, b, s, k, pc, kd * 100 + lv],
                    f"wall branch={b} segment={s} ring={k} piece={pc} kind={tag} level={lv}", WALL_GROUP,
                    m_wall.name, True, body, frame)
    for j in range(len(lumen)):
        b, s = int(lumen.branch[j]), int(lumen.segment[j])
        capsule(None if split else f"lumen_b{b}_s{s}", lumen.p0[j], lumen.p1[j],
                0.5 * float(lumen.r0[j] + lumen.r1[j]), [KIND_LUMEN, b, s, -1, -1, -1],
                f"lumen branch={b} segment={s} s={lumen.s0[j]:.3f}..{lumen.s1[j]:.3f} mm "
                f"r={lumen.r0[j]:.3f}..{lumen.r1[j]:.3f} mm", LUMEN_GROUP, m_lumen.name, False,
                body=holder(1))
    frames = [vessel.add_frame(name=f"vessel_part{k}") for k in range(len(parts))]

    for node, e in sorted((ends or {}).items()):
        spec.worldbody.add_site(name=f"end_{node}", pos=(np.asarray(e["point"]) * M_PER_MM).tolist(),
                                quat=_frame_quat(e["tangent"]), size=_site_size(0.2 * float(e.get("radius", 1.0)) * M_PER_MM),
                                rgba=[0.1, 0.8, 0.2, 0.8],
                                info=f"vessel end node={node} branch={e.get('branch')} role={e.get('role')}")

    if inlet is not None:
        t = np.asarray(inlet.tangent, float)
        t = t / np.linalg.norm(t)
        spec.worldbody.add_site(name="inlet", pos=(np.asarray(inlet.point) * M_PER_MM).tolist(), quat=_frame_quat(t),
                                size=_site_size(0.2 * inlet.radius * M_PER_MM), rgba=[0.1, 0.3, 1.0, 0.8],
                                info=f"inlet node={inlet.node} branch={inlet.branch}")
        L = sheath_length_mm if sheath_length_mm is not None else _sheath_length(wire, inlet)
        rp = np.asarray(inlet.ring_points, float)
        sheath, frame = aligned_body(spec.worldbody, rp - L * t, rp, f"introducer sheath before the inlet (node {inlet.node})")
        sheath.name = "sheath"
        for k, p in enumerate(rp):
            capsule(f"sheath_r{k}", p - L * t, p, inlet.wall_radius, [KIND_SHEATH, inlet.branch, -1, k, 0, SHEATH],
                    f"introducer sheath before the inlet (node {inlet.node}), ring={k}", WALL_GROUP,
                    m_wall.name, True, sheath, frame)

    if wire is not None:
        t = np.asarray(inlet.tangent, float)
        t = t / np.linalg.norm(t)
        base = np.asarray(inlet.point, float) - (wire.length_mm - wire.insert_mm) * t
        frame = spec.worldbody.add_frame(name="wire_mount", pos=(base * M_PER_MM).tolist(), quat=_frame_quat(t))
        spec.attach(guidewire_spec(wire, tip_contact=tip_contact(options, wire)), frame=frame, prefix="wire/")

    if surface_vertices is not None and len(surface_vertices):
        _add_overview_camera(spec, np.asarray(surface_vertices, float) * M_PER_MM)
    if parts:
        # the XML of the scene without its parts, and of each part, before they are attached
        # (MuJoCo cannot write a child spec attached by reference)
        main = spec.copy()
        part_xml = [ps.to_xml() for ps, _, _ in parts]
        for k, ((ps, pb, _), fr) in enumerate(zip(parts, frames)):
            fr.attach_body(pb, f"p{k}/", "")
        _SPLIT[spec] = _SplitXml(main, part_xml, _fingerprint(spec))
    return spec


@dataclass(frozen=True)
class _SplitXml:
    main: object         # a copy of the scene's MjSpec without the parts (their frames are empty)
    parts: list          # XML of each part
    fingerprint: tuple   # element counts of the spec when it was built


_SPLIT = weakref.WeakKeyDictionary()
PART_DIR = "parts"


def _fingerprint(spec) -> tuple:
    """Cheap counts that change when a spec is edited at its top level (world children, actuators,
    assets); ``spec.geoms`` and the like would wrap every element (~20 s for a whole brain)."""
    w = spec.worldbody
    return (len(w.bodies), len(w.geoms), len(w.sites), len(w.frames), len(w.cameras), len(spec.actuators),
            len(spec.materials), len(spec.meshes), len(spec.sensors), len(spec.tendons), len(spec.equalities))


def _split_xml(spec):
    """The split XML recorded by :func:`build_mjcf_spec`, or None (one piece, or edited since)."""
    rec = _SPLIT.get(spec)
    if rec is None or rec.fingerprint != _fingerprint(spec):
        return None
    return rec


def _attach_parts(main_xml: str, n_parts: int) -> str:
    """``main_xml`` with a ``<model>`` asset per part and an ``<attach>`` in each part's frame."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(main_xml)
    asset = root.find("asset")
    if asset is None:
        asset = ET.SubElement(root, "asset")
    for k in range(n_parts):
        ET.SubElement(asset, "model", name=f"vessel_part{k}", file=f"{PART_DIR}/vessel_part{k}.xml")
    frames = {f.get("name"): f for f in root.iter("frame")}
    for k in range(n_parts):
        fr = frames.get(f"vessel_part{k}")
        if fr is None:
            raise RuntimeError(f"scene XML: frame vessel_part{k} missing (cannot attach part {k})")
        ET.SubElement(fr, "attach", model=f"vessel_part{k}", body="vessel_part", prefix=f"p{k}/")
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"


def _add_overview_camera(spec, V, fovy_deg=45.0, aspect=4 / 3):
    c = V.mean(axis=0)
    X = V - c
    _, _, vt = np.linalg.svd(X[:: max(1, len(X) // 20000)], full_matrices=False)
    e1, e2, e3 = vt
    if np.dot(np.cross(e1, e2), e3) < 0:
        e3 = -e3
    ext1 = np.ptp(X @ e1)
    ext2 = np.ptp(X @ e2)
    depth = np.ptp(X @ e3)
    half = 0.5 * max(ext1 / aspect, ext2) * 1.08
    dist = half / math.tan(math.radians(fovy_deg) / 2) + 0.5 * depth
    lo1, lo2 = (X @ e1).min(), (X @ e2).min()
    centre = c + (lo1 + 0.5 * ext1) * e1 + (lo2 + 0.5 * ext2) * e2
    pos = centre + dist * e3
    spec.worldbody.add_camera(name="overview", pos=pos.tolist(), xyaxes=[*e1, *e2], fovy=fovy_deg,
                              info="looks at the vessel along its thinnest principal axis")
    spec.stat.center = centre.tolist()
    spec.stat.extent = float(max(ext1, ext2, depth))


def write_mjcf(spec, out_dir, *, surface_vertices=None, surface_faces=None,
               mesh_name: str = "vessel_surface.obj", xml_name: str = "scene.xml"):
    """Write ``scene.xml`` and ``assets/<mesh_name>`` (vertices in metres) into ``out_dir``.

    A vessel that :func:`build_mjcf_spec` built in parts is written as ``scene.xml`` plus
    ``parts/vessel_part<k>.xml`` (the split recorded when it was built); if the spec was edited at
    its top level since (world children, actuators, assets), it is written as one flat XML.

    Returns ``(xml path, compiled model)``.
    """
    from recon._files import atomic_write_text

    out_dir = Path(out_dir)
    (out_dir / "assets").mkdir(parents=True, exist_ok=True)
    if surface_vertices is not None:
        write_obj(out_dir / "assets" / mesh_name, np.asarray(surface_vertices, float) * M_PER_MM,
                  np.asarray(surface_faces, np.int64))
    spec.modelfiledir = str(out_dir)
    model = spec.compile()
    split = _split_xml(spec)
    if split is None:
        xml = spec.to_xml()
    else:
        (out_dir / PART_DIR).mkdir(exist_ok=True)
        for k, text in enumerate(split.parts):
            atomic_write_text(out_dir / PART_DIR / f"vessel_part{k}.xml", text)
        split.main.modelfiledir = str(out_dir)
        xml = _attach_parts(split.main.to_xml(), len(split.parts))
    path = out_dir / xml_name
    atomic_write_text(path, xml)
    return path, model


def obj_bytes(vertices, faces) -> bytes:
    """A triangle (or polygon, list of index lists) mesh as OBJ text, 1-based, ``%.9g``."""
    V = np.asarray(vertices, float).reshape(-1, 3)
    parts = ["# vascsim vessel surface (metres)\n", ("v %.9g %.9g %.9g\n" * len(V)) % tuple(V.ravel())]
    if isinstance(faces, np.ndarray) and faces.ndim == 2:
        # one printf-style format over the whole array (a 1e6-triangle surface in ~1 s, not ~20 s)
        F = np.asarray(faces, np.int64) + 1
        if F.size:
            parts.append((("f" + " %d" * F.shape[1] + "\n") * len(F)) % tuple(F.ravel().tolist()))
    else:
        parts += ["f " + " ".join(str(int(i) + 1) for i in f) + "\n" for f in faces]
    return "".join(parts).encode("utf-8")


def write_obj(path, vertices, faces) -> None:
    """Write a triangle (or polygon, list of index lists) mesh as OBJ, 1-based, ``%.9g``."""
    from recon._files import atomic_write_bytes

    atomic_write_bytes(path, obj_bytes(vertices, faces))


# text and where it sits: the asset paths differ between a model compiled in memory (its mesh in
# MjSpec.assets) and the same model loaded from its folder (an absolute path), and so do the sizes
# of what holds them
_SKIP_FIELDS = {"names", "name_bodyadr", "text_data", "paths", "buffer", "signature", "npaths", "nbuffer",
                "mesh_pathadr", "skin_pathadr", "hfield_pathadr", "tex_pathadr", "plugin_pathadr"}


def compare_models(m1, m2, *, rtol=1e-6, atol=1e-9) -> list[str]:
    """Names of the numeric :class:`mujoco.MjModel` arrays (and sizes) that differ between two models."""
    diffs = []
    for f in dir(m1):
        if f.startswith("_") or f in _SKIP_FIELDS:
            continue
        try:
            a, b = getattr(m1, f), getattr(m2, f)
        except Exception:  # noqa: BLE001 (properties that need arguments)
            continue
        if isinstance(a, (int, np.integer)) and isinstance(b, (int, np.integer)):
            if int(a) != int(b):
                diffs.append(f"{f}: {a} != {b}")
        elif isinstance(a, np.ndarray) and isinstance(b, np.ndarray):
            if a.dtype.kind not in "fiub":
                continue
            if a.shape != b.shape:
                diffs.append(f"{f}: shape {a.shape} != {b.shape}")
            elif a.size and not np.allclose(a, b, rtol=rtol, atol=atol, equal_nan=True):
                i = int(np.argmax(np.abs(a.astype(float) - b.astype(float)).reshape(-1)))
                diffs.append(f"{f}: max diff {np.abs(a.astype(float) - b.astype(float)).max():.3g} at {i}")
    for f in ("opt",):
        o1, o2 = getattr(m1, f), getattr(m2, f)
        for k in dir(o1):
            if k.startswith("_"):
                continue
            v1, v2 = getattr(o1, k), getattr(o2, k)
            if isinstance(v1, (int, float, np.ndarray)) and not callable(v1):
                if not np.allclose(np.asarray(v1, float), np.asarray(v2, float), rtol=rtol, atol=atol):
                    diffs.append(f"opt.{k}: {v1} != {v2}")
    return diffs

