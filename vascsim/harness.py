"""Collision output for a guidewire in a MuJoCo scene, from the Warp distance queries.

:class:`CollisionMonitor` attaches to a MuJoCo ``(model, data)`` pair built from a vascsim scene
(``scenes.build.build_scene``; any model whose wire geoms share a name prefix works, the user's own
stepping loop included). At every step it samples points on the wire's capsule chain, asks
:class:`vascsim.query.VesselQuery` about them and returns this step's :class:`WallContacts`:
per wire point its position, the outward wall normal, the signed distance and clearance to the
wall (mm), branch and segment id, arc length along the branch, and, where MuJoCo made a native
contact with a wall proxy, the contact force (``mujoco.mj_contactForce``).

Two collision modes (:attr:`CollisionMonitor.mode`, switchable at any time):

``native``
    MuJoCo's own contacts between the wire capsules and the wall (and sheath) proxies keep the
    wire inside; the monitor only reports.
``query``
    MuJoCo's wall contacts are switched off (``contype``/``conaffinity`` of the wall and sheath
    geoms set to 0, and the contact stage disabled when nothing else can collide) and the monitor
    applies the wall response itself through ``data.qfrc_applied`` (the generalised force
    ``J^T F`` of the point forces ``F``; the user's own share of it is kept): a penalty spring plus damping
    along the wall normal wherever a wire point's axis is closer to the wall than the wire radius
    (clearance below 0), and Coulomb friction against the sliding direction. All wall contacts
    (vessel and sheath) go through one solve, so none lags behind another.

Definitions (per wire point ``i``, axis point of the wire, wire radius ``r``; mm):

* ``distance``: signed distance of the axis point to the vessel wall, negative inside the lumen
  (the query's answer; the introducer sheath before the inlet is a straight cylinder of the inlet
  radius, answered analytically; behind the inlet plane the lumen is the union of that cylinder
  and the vessel's own lumen, so a tip that has left the sheath and swings back behind the plane
  beside it, where the vessel is wider than the sheath, is still in the vessel);
* ``clearance = -distance - r``: gap between the wire surface and the wall, negative when the
  wire sinks into the wall; ``penetration = max(0, -clearance)``;
* the wire has *escaped* when a point is outside the wall by more than its radius
  (``distance > r``);
* ``region``: :data:`REGION_VESSEL`, :data:`REGION_SHEATH` (behind the inlet plane and inside
  the sheath rather than the vessel, i.e. not yet in the vessel), :data:`REGION_BEYOND_END`
  (past an open vessel end) or :data:`REGION_OUTSIDE` (behind the back end of the scene's
  sheath: the wire between the driver and the sheath, outside the patient, where MuJoCo's finite
  sheath leaves it free); no wall in the last two, so no penetration and no escape there (the
  query mode's response still guides an outside point along the sheath's cylinder, a sheath
  reaching to the driver).

Timing: :meth:`CollisionMonitor.step` splits ``mj_step`` into ``mj_step1``/``mj_step2`` so the
query sees the configuration MuJoCo is about to integrate and the penalty force acts in the same
step (no delay); its record is that configuration's (time ``t`` before the step). In a user loop,
call :meth:`CollisionMonitor.update` after each ``mj_step``: it refreshes the kinematics of the
new ``qpos`` (``mj_kinematics``), queries, and sets the forces for the next step; its native
forces are those MuJoCo computed during the step just taken.

The query-mode response is a penalty spring plus damping along the wall normal,
``f = k p' + c v'``, evaluated at the end of the step (implicitly, as MuJoCo treats its own
joint springs and dampers): ``p' = p + h v'`` and ``v' = v_free - h G f`` with ``v_free`` the
point's normal speed after this step without the wall (from MuJoCo's own forces of the step) and
``G`` the normal block of the one-step mobility ``J M_hat^-1 J^T`` over the touching points,
``M_hat = M + h D + h^2 K`` the matrix the model's integrator inverts (mass; joint and
velocity-servo damping; joint stiffness for ``discrete``), factorised every ``recalibrate_every``
steps (:meth:`CollisionMonitor.calibrate`): for a chain (the wire alone) by the articulated-body
recursion over MuJoCo's composite inertias, whose factor is semiseparable (``L[k, j] =
alpha_k . S_j``, solves in 18 multiply-adds a dof), else with MuJoCo's sparse tree factorisation. An explicit
spring would have to stay below ``m / h^2`` per point, about 100 N/m for the tip of a 0.035"
wire at 1 ms (effective masses of 1e-4 kg), i.e. millimetres of penetration; the implicit
spring keeps the steady penetration at ``force / k`` (1 um for 0.1 N at the default 1e5 N/m).
The forces of all candidate points are solved together as the non-negative quadratic programme
the implicit springs define (an active set with a KKT check), so pushing points never pull.
Coulomb friction is capped so that it never reverses the sliding velocity within a step.
The whole solve is one compiled Warp kernel on the CPU (``_harness_kernels.penalty_kernel``:
the Jacobian rows from MuJoCo's ``cdof``; the chain's generators, or ``M_hat = U U^T`` densely
from MuJoCo's own factor);
:meth:`CollisionMonitor._penalty_numpy` is the same solve in NumPy and MuJoCo's sparse solves,
the reference of the tests and the fallback.

Which points enter the solve: those touching or pushed in the last step, and every point that can
reach the wall within this step, judged from its velocity at the end of the step without the wall
(``v_free``: this step's forces, so a buckled wire that snaps is seen before it moves, not a step
late), ``clearance < margin + reach_factor h max(0, n . v_free)``, and every fast point: one whose
free motion within the step is longer than ``speculative_frac`` wire radii. A fast point is
constrained by the wall where that motion takes it (queried there, linearised about that point),
not by the nearest wall of its start: on a tube's axis that normal is arbitrary, and a 1 mm snap
would meet the wall sideways. In steps with fast points, points that the response itself brings
within reach join after the solve and it runs again (``reach_passes``).

In a user's own loop::

    from vascsim.query import VesselQuery
    from vascsim.harness import CollisionMonitor

    model = mujoco.MjModel.from_xml_path(f"{scene_dir}/scene.xml")
    data = mujoco.MjData(model)
    mon = CollisionMonitor(model, data, VesselQuery.from_scene(scene_dir), mode="query")
    for _ in range(1000):
        data.ctrl[mon.chain.push_actuator] = 0.02        # m/s
        mujoco.mj_step(model, data)
        wc = mon.update()                                # this step's WallContacts
        rows = wc.records()                              # the touching points only
    mon.detach()                                         # the model's contact flags as they were
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass

import numpy as np

from recon.errors import InputError

__all__ = ["CollisionMonitor", "MonitorBatch", "WallContacts", "PenaltyParams", "WireChain", "ContactLog",
           "MODES", "REGION_VESSEL", "REGION_SHEATH", "REGION_BEYOND_END", "REGION_OUTSIDE", "RECORD_FIELDS"]

MODES = ("native", "query")
REGION_VESSEL, REGION_SHEATH, REGION_BEYOND_END, REGION_OUTSIDE = 0, 1, 2, 3
_KIND_WALL, _KIND_SHEATH = 1, 3  # scenes.mjcf geom user data [kind, branch, segment, ...]
MM = 1e-3


@dataclass(frozen=True)
class PenaltyParams:
    """Wall response of the ``query`` mode (SI units).

    Attributes
    ----------
    stiffness_n_per_m : float
        Penalty spring per wire point: steady penetration is ``force / stiffness``.
    damping_ratio : float
        Normal damping ``c = damping_ratio * 2 sqrt(k m)`` with ``m`` the point's one-step
        effective mass along the normal.
    friction : float
        Coulomb coefficient against sliding along the wall (capped so it never reverses the
        sliding velocity within a step).
    recalibrate_every : int
        Steps between refreshes of the factorisation of ``M_hat`` (1: every step); it is also
        refreshed when a bending joint moved by more than ``recalibrate_angle_rad`` since the last
        one, or when a servo reaches or leaves its force limit.
    recalibrate_angle_rad : float
    friction_normal_pass : bool
        Solve the normal forces a second time with the friction forces' effect on the normal
        speeds (a wire dragged along a wall is pulled into it through its joints).
    activation_margin_frac : float
        Points closer to the wall than this fraction of the wire radius (surface gap), points
        pushed in the last step, and points whose speed would close the gap within the step enter
        the implicit solve; the solve itself decides which of them push (``f > 0``).
    reach_factor : float
        A point also enters the solve when its clearance is below ``reach_factor * h * max(0, n.v)``,
        with ``v`` its velocity at the end of this step without the wall (from MuJoCo's own forces
        of this step, so a buckled wire that snaps within one step is seen before it moves); above
        1 for the step's nonlinearity in the joint angles. Fast points (``speculative_frac``) always
        enter (sliding along a curved wall closes the gap by ``(h v)^2 / 2R``, which matters only
        for them).
    reach_passes : int
        In a step with fast candidates (free motion over ``speculative_frac`` radii), points that the
        wall forces themselves bring within reach (velocities with the response) join after the
        solve and it runs again, at most this many times.
    speculative_frac : float
        Candidates that can move more than this fraction of the wire radius within the step are
        constrained by the wall where their free motion takes them (a second query of those points),
        linearised there, rather than by the wall nearest to where they start.
    max_halvings : int
        Step rejection (:meth:`CollisionMonitor.step` in query mode; not :class:`MonitorBatch`,
        not :meth:`CollisionMonitor.update`): when a step leaves a wire point escaped or deeper in
        the wall than ``reject_penetration_frac`` of the wire radius (and the step before it did
        not), the step is taken again from its start state (MuJoCo's integration state with that
        step's controls and applied forces, the constraint forces, the monitor's own state) in 2,
        4, ... sub-steps of half, a quarter, ... of the model's timestep, at most this many
        halvings (0: off); so are steps whose inner configurations go that deep. A step's end is
        judged when the next step queries it: whatever reads ``data`` between two calls (a saved
        frame, a controller) may see a state that the next call takes back, and the last step of a
        run is not judged. Model fields the caller changes between steps (gravity, spring rest
        angles) are not taken back. The output returned for a step taken back stays as it was
        (the start configuration is the same; its applied forces are the first attempt's).
        :attr:`CollisionMonitor.refine` counts the rejections, the refined steps and the deepest
        penetration of the configurations inside refined steps (not in the outputs). The model's
        timestep is read when the monitor is made, and set back after each step.
    reject_penetration_frac : float
        The penetration (fraction of the wire radius) beyond which a step is taken again. A wire
        resting steadily deeper is not: only a step that made it so.
    refine_hold_steps : int
        Steps kept at a refined level before coarsening by one level.
    """

    stiffness_n_per_m: float = 1.0e5
    damping_ratio: float = 1.0
    friction: float = 0.05
    recalibrate_every: int = 20
    recalibrate_angle_rad: float = 0.02
    activation_margin_frac: float = 0.05
    friction_normal_pass: bool = True
    reach_factor: float = 1.5
    reach_passes: int = 3
    speculative_frac: float = 1.0
    max_halvings: int = 2
    reject_penetration_frac: float = 0.25
    refine_hold_steps: int = 100

    def __post_init__(self):
        v = self.stiffness_n_per_m
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise InputError(f"PenaltyParams.stiffness_n_per_m={v!r}: expected a positive number (N/m)")
        for f in ("damping_ratio", "friction", "reach_factor", "speculative_frac"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise InputError(f"PenaltyParams.{f}={v!r}: expected a number >= 0")
        if not (isinstance(self.recalibrate_every, int) and self.recalibrate_every >= 1):
            raise InputError(f"PenaltyParams.recalibrate_every={self.recalibrate_every!r}: expected an integer >= 1")
        if not (isinstance(self.reach_passes, int) and self.reach_passes >= 0):
            raise InputError(f"PenaltyParams.reach_passes={self.reach_passes!r}: expected an integer >= 0")
        if not (isinstance(self.max_halvings, int) and 0 <= self.max_halvings <= 6):
            raise InputError(f"PenaltyParams.max_halvings={self.max_halvings!r}: expected an integer 0..6")
        if not (isinstance(self.refine_hold_steps, int) and self.refine_hold_steps >= 1):
            raise InputError(f"PenaltyParams.refine_hold_steps={self.refine_hold_steps!r}: expected an integer >= 1")
        v = self.reject_penetration_frac
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise InputError(f"PenaltyParams.reject_penetration_frac={v!r}: expected a positive fraction")


# ----------------------------------------------------------------------------- the wire
class WireChain:
    """The wire's capsule geoms in a compiled model, found by name prefix, and points on them.

    Capsules are ordered from the base to the tip (by the number at the end of the geom name,
    else by body id). Each capsule is sampled at ``samples_per_segment`` points from its start
    (``t = 0, 1/m, ...``) and the chain's tip end is the last point: ``n_points = m * n + 1``.

    Attributes
    ----------
    geoms, bodies : (n,) int    geom and body ids, base to tip
    radius_mm : float           wire radius (the largest capsule radius)
    half_length_m : (n,) float64
    point_segment : (p,) int    capsule index of each point
    point_t : (p,) float64      position along the capsule, 0 (start) .. 1 (end)
    """

    def __init__(self, model, *, prefix: str = "wire/", samples_per_segment: int = 2):
        import mujoco

        if not (isinstance(samples_per_segment, int) and samples_per_segment >= 1):
            raise InputError(f"samples_per_segment={samples_per_segment!r}: expected an integer >= 1")
        found = []
        for g in range(model.ngeom):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
            if name.startswith(prefix) and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
                m = re.search(r"(\d+)$", name)
                found.append((int(m.group(1)) if m else 10 ** 9, int(model.geom_bodyid[g]), g))
        if len(found) < 1:
            raise InputError(f"prefix={prefix!r}: no capsule geom of the model has a name starting with it "
                             "(the wire's geoms are expected to share a prefix, e.g. 'wire/')")
        found.sort()
        self.prefix = prefix
        self.geoms = np.array([f[2] for f in found], np.int64)
        self.bodies = model.geom_bodyid[self.geoms].astype(np.int64)
        self.n = len(self.geoms)
        self.radius_m = float(model.geom_size[self.geoms, 0].max())
        self.radius_mm = self.radius_m / MM
        self.half_length_m = model.geom_size[self.geoms, 1].astype(np.float64).copy()
        self.length_mm = float(2.0 * self.half_length_m.sum() / MM)
        m = samples_per_segment
        self.samples_per_segment = m
        seg = np.repeat(np.arange(self.n), m)
        t = np.tile(np.arange(m) / m, self.n)
        self.point_segment = np.concatenate([seg, [self.n - 1]]).astype(np.int64)
        self.point_t = np.concatenate([t, [1.0]])
        self.point_body = self.bodies[self.point_segment]
        self.n_points = len(self.point_t)
        # the capsule frame's +z may point either way along the wire (MuJoCo's fromto): orient each
        # capsule from base to tip, using the reference pose (its centre lies tipwards of its body
        # origin, or else the next capsule's centre does)
        ref = mujoco.MjData(model)
        mujoco.mj_kinematics(model, ref)
        z = ref.geom_xmat[self.geoms][:, [2, 5, 8]]
        c = ref.geom_xpos[self.geoms]
        fwd = c - ref.xpos[self.bodies]
        nxt = np.vstack([c[1:] - c[:-1], c[-1:] - c[-2:-1]]) if self.n > 1 else fwd
        use = np.einsum("ij,ij->i", fwd, fwd) > 1e-18
        dirn = np.where(use[:, None], fwd, nxt)
        self.axis_sign = np.where(np.einsum("ij,ij->i", z, dirn) < 0, -1.0, 1.0)
        self._u = ((2.0 * self.point_t - 1.0) * self.half_length_m[self.point_segment]
                   * self.axis_sign[self.point_segment])  # along the geom's z axis, m
        # actuators of scenes.guidewire (optional)
        self.push_actuator = _find(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{prefix}wire_push", "push", prefix)
        self.spin_actuator = _find(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{prefix}wire_spin", "spin", prefix)
        self.push_joint = _find(model, mujoco.mjtObj.mjOBJ_JOINT, f"{prefix}wire_push", "push", prefix)
        self.spin_joint = _find(model, mujoco.mjtObj.mjOBJ_JOINT, f"{prefix}wire_spin", "spin", prefix)

    def points_m(self, data, out=None) -> np.ndarray:
        """Wire points ``(p, 3)`` in metres from the data's current geom poses."""
        c = data.geom_xpos[self.geoms]                          # (n, 3)
        z = data.geom_xmat[self.geoms][:, [2, 5, 8]]           # row-major 3x3: column 2 is the axis
        p = c[self.point_segment] + self._u[:, None] * z[self.point_segment]
        if out is not None:
            out[...] = p
            return out
        return p

    def axes(self, data) -> np.ndarray:
        """Unit axis (base to tip) of every capsule, ``(n, 3)``."""
        return data.geom_xmat[self.geoms][:, [2, 5, 8]] * self.axis_sign[:, None]


def _find(model, objtype, exact, word, prefix):
    import mujoco

    i = mujoco.mj_name2id(model, objtype, exact)
    if i >= 0:
        return int(i)
    n = {mujoco.mjtObj.mjOBJ_ACTUATOR: model.nu, mujoco.mjtObj.mjOBJ_JOINT: model.njnt}[objtype]
    for j in range(n):
        name = mujoco.mj_id2name(model, objtype, j) or ""
        if name.startswith(prefix) and name.endswith(word):
            return j
    return -1


# ----------------------------------------------------------------------------- one step's output
RECORD_FIELDS = ("point", "position_mm", "normal", "distance_mm", "clearance_mm", "penetration_mm", "branch",
                 "segment", "arclength_mm", "status", "region", "native_force_n", "native_count", "applied_force_n")


@dataclass
class WallContacts:
    """Collision output of one step for all ``p`` wire points (arrays own their memory).

    Attributes
    ----------
    step : int                      steps taken by the monitor when this configuration was queried
    time_s : float                  simulation time of the configuration
    point : (p,) int64              wire point index (base 0 .. tip p-1)
    position_mm : (p, 3) float64    wire axis point
    normal : (p, 3) float64         outward unit wall normal at the closest wall point
    distance_mm : (p,) float64      signed axis-to-wall distance, negative inside
    clearance_mm : (p,) float64     ``-distance - radius``: surface gap, negative = penetration
    penetration_mm : (p,) float64   ``max(0, -clearance)`` (0 outside the vessel/sheath regions)
    branch, segment : (p,) int64    answering lumen primitive's ids (-1: sheath/none)
    arclength_mm : (p,) float64     arc length along ``branch``
    status : (p,) int32             query status (``vascsim.query.STATUS_*``; -1 sheath)
    region : (p,) int8              ``REGION_*``
    native_force_n : (p, 3) float64 sum of MuJoCo's wall/sheath contact forces on the wire, world
                                    frame, N, attributed to the nearest point of the touching capsule
    native_count : (p,) int32       number of those MuJoCo contacts
    applied_force_n : (p, 3) float64 the monitor's wall response (query mode), N
    radius_mm : float               wire radius
    escaped : bool                  a vessel/sheath point has ``distance > radius``
    stable : bool                   every coordinate finite
    """

    step: int
    time_s: float
    point: np.ndarray
    position_mm: np.ndarray
    normal: np.ndarray
    distance_mm: np.ndarray
    clearance_mm: np.ndarray
    penetration_mm: np.ndarray
    branch: np.ndarray
    segment: np.ndarray
    arclength_mm: np.ndarray
    status: np.ndarray
    region: np.ndarray
    native_force_n: np.ndarray
    native_count: np.ndarray
    applied_force_n: np.ndarray
    radius_mm: float
    escaped: bool
    stable: bool
    margin_mm: float = 0.0

    def __len__(self) -> int:
        return len(self.point)

    @property
    def walled(self) -> np.ndarray:
        """(p,) bool: points in the vessel or the sheath (where a wall is defined)."""
        return self.region <= REGION_SHEATH

    @property
    def touching(self) -> np.ndarray:
        """(p,) bool: points in contact: clearance below the margin, or a native contact."""
        return self.walled & ((self.clearance_mm < self.margin_mm) | (self.native_count > 0))

    @property
    def max_penetration_mm(self) -> float:
        return float(self.penetration_mm.max()) if len(self) else 0.0

    @property
    def max_excursion_mm(self) -> float:
        """Largest ``distance`` of a walled point (axis beyond the wall when > 0)."""
        d = self.distance_mm[self.walled]
        return float(np.nanmax(d)) if len(d) else -np.inf

    def records(self, *, all_points: bool = False) -> dict:
        """The rows of the touching points (or all), as a dict of arrays named by ``RECORD_FIELDS``."""
        sel = slice(None) if all_points else np.nonzero(self.touching)[0]
        return {f: getattr(self, f)[sel] for f in RECORD_FIELDS}


# ----------------------------------------------------------------------------- the monitor
class CollisionMonitor:
    """Per-step collision output (and, in ``query`` mode, the wall response) for one wire.

    Parameters
    ----------
    model, data : mujoco.MjModel, mujoco.MjData
        A compiled scene with the wire (geoms named ``{prefix}...``), metres.
    query : vascsim.query.VesselQuery
        The vessel's distance query (mm; ``VesselQuery.from_scene(scene_dir)``).
    mode : ``"native"`` or ``"query"``
    geometry : ``"capsules"`` or ``"mesh"``
        Which geometry of the query answers (the lumen proxy union by default).
    prefix : str
        Name prefix of the wire's geoms/actuators (``"wire/"`` in vascsim scenes).
    samples_per_segment : int
        Points per capsule (see :class:`WireChain`).
    penalty : PenaltyParams
    margin_mm : float
        Points with ``clearance < margin_mm`` count as touching in the records.
    inlet_site : str or None
        Site whose +z is the inlet tangent (the sheath is behind its plane); None: no sheath.
    end_site_prefix : str
        Sites ``{prefix}<id>`` with +z outward mark open vessel ends.
    """

    def __init__(self, model, data, query, *, mode: str = "query", geometry: str = "capsules",
                 prefix: str = "wire/", samples_per_segment: int = 2, penalty: PenaltyParams = PenaltyParams(),
                 margin_mm: float = 0.0, inlet_site: str | None = "inlet", end_site_prefix: str = "end_",
                 _stage=None):
        import mujoco

        if geometry not in query.geometries:
            raise InputError(f"geometry={geometry!r}: the query answers on {list(query.geometries)}")
        if not math.isfinite(margin_mm):
            raise InputError(f"margin_mm={margin_mm!r}: expected a finite length in mm")
        self.model, self.data, self.query = model, data, query
        self.geometry = geometry
        self._penalty_params = penalty
        self.margin_mm = float(margin_mm)
        self.chain = WireChain(model, prefix=prefix, samples_per_segment=samples_per_segment)
        self.n_points = self.chain.n_points
        self.h = float(model.opt.timestep)
        self.steps = 0
        self.queries = 0
        self.timing = {"mujoco_s": 0.0, "query_s": 0.0, "monitor_s": 0.0}  # wall seconds inside step()
        self.timing_cpu = {"mujoco_s": 0.0, "query_s": 0.0, "monitor_s": 0.0}  # this thread's CPU seconds
        self._wire_geoms = set(self.chain.geoms.tolist())
        self._seg_of_geom = np.full(model.ngeom, -1, np.int64)
        self._seg_of_geom[self.chain.geoms] = np.arange(self.chain.n)
        self._wire_bodies = np.unique(self.chain.bodies)
        self._body_slot = {int(b): i for i, b in enumerate(self._wire_bodies)}
        self._point_slot = np.array([self._body_slot[int(b)] for b in self.chain.point_body], np.int64)
        order_ok = np.all(np.diff(self._point_slot) >= 0)
        if not order_ok:  # the chain's bodies are numbered base to tip in every MuJoCo model
            raise InputError(f"prefix={prefix!r}: the wire's bodies are not ordered base to tip")
        self._mine = np.zeros(model.nv)            # this monitor's share of data.qfrc_applied
        self._calibrated = False
        self._scratch = mujoco.MjData(model)
        self._servos = _velocity_servos(model)
        self._servo_lin = None
        self._limited_servos = any(lim for _, _, _, lim, _ in self._servos)   # (else never saturated)
        self._sv_in, self._sv_out = np.zeros((1, model.nv)), np.zeros((1, model.nv))
        self._point_ids = np.arange(self.n_points)
        self._sat_cal = ()
        self._bend_qadr = np.array([model.jnt_qposadr[j] for j in range(model.njnt)
                                    if model.jnt_bodyid[j] in set(self.chain.bodies.tolist())
                                    and j not in (self.chain.push_joint, self.chain.spin_joint)
                                    and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE], np.int64)
        self._q_cal = None
        self._diag_hat = (_dof_damping_total(model) * self.h * _uses_damping(model)
                          + _dof_stiffness(model) * self.h ** 2 * _uses_stiffness(model))
        self._qmine = np.zeros(model.nv)
        self._active = np.zeros(self.chain.n_points, np.int32)   # pushed last step (stays a candidate)
        self._was_active = np.zeros(self.chain.n_points, np.int32)
        self._point_root = model.body_rootid[self.chain.point_body]
        # the dofs that move each wire point (those of its body and the body's ancestors): with
        # MuJoCo's com-based motion axes ``cdof`` the point Jacobian is
        # ``J[:, v] = mask[v] (cdof_lin[v] + cdof_ang[v] x (p - subtree_com[root]))`` (what ``mj_jac`` computes)
        self._dof_mask = _dof_masks(model, self.chain.point_body)
        nz = self._dof_mask != 0
        self._point_top = np.where(nz.any(axis=1), model.nv - 1 - np.argmax(nz[:, ::-1], axis=1), -1).astype(np.int32)
        # a chain (the wire alone): every point is moved by the dofs 0..top, so the penalty kernel's
        # point velocities and generalised forces are prefix / suffix sums over the dofs
        self._dof_prefix = bool(np.all(nz == (np.arange(model.nv)[None, :] <= self._point_top[:, None])))
        self._U = np.zeros((model.nv, model.nv))    # M_hat = U U^T, U upper (dense; calibrate)
        self._Ut = np.zeros((model.nv, model.nv))   # U^T (rows of it are U's columns)
        self._ld_index, self._ld_ok = None, None
        # or, for a chain, the generators of its semiseparable factor (calibrate; _harness_kernels)
        self._chain_alpha = np.zeros((model.nv, 6))
        self._chain_S = np.zeros((model.nv, 6))
        self._chain_sd = np.zeros(model.nv)
        self._chain_on = np.zeros(1, np.int32)       # 1: the penalty kernel solves with them
        # (None: not yet checked against MuJoCo's factor; False: not one chain, every dof the child of
        # the one before it, so the dense factor)
        self._chain_ok = None if np.array_equal(model.dof_parentid, np.arange(model.nv) - 1) else False
        self._cmd_chain = None
        self._arm_hat = np.zeros(model.nv)             # M_hat's armature at the last calibration
        self._factored = False                         # MuJoCo's factor of that M_hat (_mj_factor)
        self._k_implicit = _dof_stiffness(model) if _uses_stiffness(model) else None
        self._since_cal = 0
        # step rejection (query mode, PenaltyParams.max_halvings): the level of the sub-steps
        # (2**level per step), the steps left at it, the start states of the last two steps
        self._h0 = self.h
        self._level, self._hold = 0, 0
        self._kerns = {}
        self._state_spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        nstate = mujoco.mj_stateSize(model, self._state_spec)
        self._snaps = [dict(state=np.zeros(nstate), ok=None, level=0) for _ in range(2)]
        self._snap_i = 0
        # the physics state a step of _adaptive_step left: the last snapshot is the start of the
        # step before only while the data still hold it (a reset, a new pose or steps outside
        # the monitor make it stale)
        self._phys_spec = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self._end_phys = np.zeros(mujoco.mj_stateSize(model, self._phys_spec))
        self._now_phys = np.zeros_like(self._end_phys)
        self._end_valid = False
        self.refine = {"rejected_steps": 0, "refined_steps": 0, "substeps": 0,
                       "substep_max_penetration_mm": 0.0, "max_level": 0}

        # ---- wall and sheath geoms
        kind = model.geom_user[:, 0] if model.nuser_geom >= 1 else np.zeros(model.ngeom)
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(model.ngeom)]
        wall = np.array([(kind[g] == _KIND_WALL or names[g].startswith("wall")) for g in range(model.ngeom)])
        sheath = np.array([(kind[g] == _KIND_SHEATH or names[g].startswith("sheath")) for g in range(model.ngeom)])
        self._wall_geoms = np.nonzero(wall | sheath)[0]         # switched off in query mode
        self._is_wall = np.zeros(model.ngeom, bool)             # native contacts that are recorded
        self._is_wall[self._wall_geoms] = True
        self._orig = (model.geom_contype[self._wall_geoms].copy(), model.geom_conaffinity[self._wall_geoms].copy(),
                      int(model.opt.disableflags))

        # ---- inlet (sheath) and open ends, from sites
        self.inlet = None
        if inlet_site is not None and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, inlet_site) >= 0:
            mujoco.mj_kinematics(model, data)
            sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, inlet_site)
            p = data.site_xpos[sid] / MM
            t = data.site_xmat[sid].reshape(3, 3)[:, 2].copy()
            r = -float(query.query(p[None], geometry="capsules" if "capsules" in query.geometries else geometry)
                       .distance[0])
            if not (r > 0 and math.isfinite(r)):
                raise InputError(f"inlet_site={inlet_site!r}: the site at {p.round(3).tolist()} mm is not inside the "
                                 f"vessel (signed distance {-r:.3g} mm)")
            t = t / np.linalg.norm(t)
            # the scene's sheath capsules end at ``back`` (mm along the tangent, <= 0): the wire behind
            # them is outside the patient; a model without sheath geoms gets an endless sheath
            back = -math.inf
            sg = np.flatnonzero(sheath)
            if len(sg):
                c = data.geom_xpos[sg] / MM
                ax = data.geom_xmat[sg].reshape(-1, 3, 3)[:, :, 2]
                hl = model.geom_size[sg, 1] / MM
                ends_mm = np.concatenate([c + hl[:, None] * ax, c - hl[:, None] * ax])
                a_end = (ends_mm - p) @ t
                back = float(min(0.0, a_end.min()))
            self.inlet = dict(point=p, tangent=t, radius=r, offset=float(p @ t), back=back)
        sites = [s for s in range(model.nsite)
                 if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, s) or "").startswith(end_site_prefix)]
        ep, et = np.zeros((0, 3)), np.zeros((0, 3))
        if sites:
            mujoco.mj_kinematics(model, data)
            ep = data.site_xpos[sites] / MM
            et = data.site_xmat[sites].reshape(-1, 3, 3)[:, :, 2]
            et = et / np.linalg.norm(et, axis=1, keepdims=True)
            if self.inlet is not None:   # the inlet's own end is the sheath's business
                keep = np.linalg.norm(ep - self.inlet["point"], axis=1) >= 1e-6
                ep, et = ep[keep], et[keep]
        er = np.maximum(0.0, -query.query(ep, geometry=geometry).distance) if len(ep) else np.zeros(0)
        self.ends = list(zip(ep, et, er))
        self._end_p, self._end_t, self._end_r = ep.reshape(-1, 3), et.reshape(-1, 3), er.reshape(-1)
        self._end_off = (self._end_p * self._end_t).sum(axis=1)

        # ---- query buffers (host staging; a MonitorBatch passes its own stage)
        self._stage = _stage if _stage is not None else _QueryStage(query, self.n_points, geometry)
        self._lo = 0
        self._kern = None           # _MonitorKernels, bound on the first step (after MonitorBatch sets _lo)
        self.mode = None
        self.set_mode(mode)

    @property
    def penalty(self) -> PenaltyParams:
        """The query mode's response parameters, fixed for the monitor's life (its Warp launches are
        recorded with them): a monitor with other parameters is a new ``CollisionMonitor``."""
        return self._penalty_params

    # ------------------------------------------------------------------ mode
    def set_mode(self, mode: str) -> None:
        """Switch between ``native`` and ``query`` (changes the model's wall contact flags)."""
        import mujoco

        if mode not in MODES:
            raise InputError(f"mode={mode!r}: expected one of {list(MODES)}")
        self._reset_refinement()
        m = self.model
        ct, ca, flags = self._orig
        if mode == "native":
            m.geom_contype[self._wall_geoms] = ct
            m.geom_conaffinity[self._wall_geoms] = ca
            m.opt.disableflags = flags
            self._clear_forces()
        else:
            m.geom_contype[self._wall_geoms] = 0
            m.geom_conaffinity[self._wall_geoms] = 0
            if not _any_collision_left(m, self._wire_geoms):
                m.opt.disableflags = flags | int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
            if not self._calibrated:
                self.calibrate()
        self.mode = mode

    def detach(self) -> None:
        """Restore the model's contact flags and remove this monitor's applied forces."""
        ct, ca, flags = self._orig
        self.model.geom_contype[self._wall_geoms] = ct
        self.model.geom_conaffinity[self._wall_geoms] = ca
        self.model.opt.disableflags = flags
        self._clear_forces()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.detach()

    def _clear_forces(self):
        if self._mine.any():
            self.data.qfrc_applied -= self._mine
        self._mine[:] = 0.0

    # ------------------------------------------------------------------ one-step mobility
    def calibrate(self) -> None:
        """Factorise ``M_hat = M + h D + h^2 K`` at the current ``qpos`` (in a scratch ``MjData``): the
        matrix the model's integrator inverts in a step (mass; joint and velocity-servo damping for
        the implicit integrators; joint stiffness for ``discrete``). For a chain, the generators of
        its semiseparable factor (:meth:`_kernel_factor`); else, or when the chain's factor fails its
        check, MuJoCo's sparse tree factorisation. :meth:`_solve` then applies ``M_hat^-1``."""
        import mujoco

        m, s = self.model, self._scratch
        s.qpos[:] = self.data.qpos
        sat = self._saturated()
        diag = self._diag_hat.copy()
        if self._servos and _uses_damping(m):
            for (a, dof, kv, _, _), on in zip(self._servos, sat):
                if on:      # a clamped servo force does not depend on the speed
                    diag[dof] -= self.h * kv
        arm = m.dof_armature.copy()
        self._arm_hat[:] = arm + diag
        try:
            m.dof_armature[:] = self._arm_hat
            mujoco.mj_kinematics(m, s)
            mujoco.mj_comPos(m, s)
            mujoco.mj_crb(m, s)          # (and qM: the armature is M_hat's here)
        finally:
            m.dof_armature[:] = arm
        self._factored = False
        self._calibrated = True
        self._since_cal = 0
        self._sat_cal = sat
        self._q_cal = self.data.qpos[self._bend_qadr].copy()
        self._kernel_factor()

    def _mj_factor(self) -> None:
        """MuJoCo's factorisation of the calibration's ``M_hat`` (``qM`` of the scratch data, made by
        :meth:`calibrate`), made when first needed: a chain's kernels solve with its generators."""
        import mujoco

        if not self._factored:
            mujoco.mj_factorM(self.model, self._scratch)
            self._sqrt_inv_d = np.sqrt(self._scratch.qLDiagInv).copy()   # for mj_solveM2 (half solves)
            self._factored = True

    def _kernel_factor(self) -> None:
        """The factor of ``M_hat`` the penalty kernel solves with: for a chain, the generators of its
        semiseparable factor (``_harness_kernels.chain_factor_kernel``, 18 multiply-adds a row of a
        solve), checked once against :meth:`_dense_factor`; else (or if the check fails) the dense ``U``."""
        if self._dof_prefix and self._chain_ok is not False:
            if self._cmd_chain is None:
                self._cmd_chain = self._chain_command()
            self._cmd_chain()
            if self._chain_ok is None:
                self._mj_factor()
                self._dense_factor()
                U = self._chain_U()
                self._chain_ok = bool(np.all(np.isfinite(U))
                                      and np.allclose(U, self._U, rtol=0, atol=1e-9 * np.abs(self._U).max()))
            # (every calibration: a factor with a non-positive or non-finite pivot is not used)
            if self._chain_ok and self._chain_sd.min() > 0 and np.isfinite(self._chain_alpha).all():
                self._chain_on[0] = 1
                return
        self._chain_on[0] = 0
        self._mj_factor()
        self._dense_factor()

    def _chain_U(self) -> np.ndarray:
        """The dense ``U`` of the chain's generators: ``U[i, j] = (S_i . alpha_j) D_j^1/2`` for ``i < j``."""
        U = np.triu(self._chain_S @ self._chain_alpha.T, 1)
        U.flat[::self.model.nv + 1] = 1.0
        return U * self._chain_sd[None, :]

    def _chain_command(self):
        """The recorded launch of ``chain_factor_kernel`` over the scratch data's ``crb`` and ``cdof``
        and the monitor's ``_arm_hat`` (zero-copy: MjData's buffers never move), and of
        ``chain_solve_kernel`` over the generators and the ``_sv_in`` / ``_sv_out`` rows."""
        from . import _harness_kernels as K
        from .query import _wp

        wp = _wp()
        m, s, cpu = self.model, self._scratch, "cpu"
        ins = [wp.array(s.crb, dtype=wp.float64, device=cpu, copy=False),
               wp.array(s.cdof, dtype=wp.float64, device=cpu, copy=False),
               wp.array(np.asarray(m.dof_bodyid, np.int32), dtype=wp.int32, device=cpu),
               wp.array(self._arm_hat, dtype=wp.float64, device=cpu, copy=False)]
        outs = [wp.array(self._chain_alpha, dtype=wp.spatial_vectord, device=cpu, copy=False),
                wp.array(self._chain_S, dtype=wp.spatial_vectord, device=cpu, copy=False),
                wp.array(self._chain_sd, dtype=wp.float64, device=cpu, copy=False)]
        yx = [wp.array(self._sv_in[0], dtype=wp.float64, device=cpu, copy=False),
              wp.array(self._sv_out[0], dtype=wp.float64, device=cpu, copy=False)]
        self._chain_keep = ins + outs + yx
        self._cmd_chain_solve = _Replay(wp.launch(K.chain_solve_kernel, dim=1, device=cpu, record_cmd=True,
                                                  inputs=[*outs, yx[0], int(m.nv)], outputs=[yx[1]]))
        return _Replay(wp.launch(K.chain_factor_kernel, dim=1, inputs=[*ins, int(m.nv)], outputs=outs,
                                 device=cpu, record_cmd=True))

    def _dense_factor(self) -> None:
        """``M_hat = U U^T`` densely for the penalty kernel, ``U`` upper triangular in the dof order,
        so a point's Jacobian row, zero past the last dof that moves the point, stays so in its
        solve with ``U``. MuJoCo's factor ``M_hat = L^T D L`` (``qLD`` in the CSR layout of ``M``:
        unit lower ``L`` off the diagonal, ``D`` on it) gives ``U = L^T D^1/2``; checked once
        against ``mj_fullM``, else (another layout) a Cholesky factor of the dof-reversed matrix."""
        import mujoco

        m, s = self.model, self._scratch
        full = None
        if self._ld_ok is not False:
            if self._ld_index is None:          # the off-diagonal entries of qLD: (row, column, slot)
                rows = np.repeat(np.arange(m.nv), m.M_rownnz)
                cols = np.asarray(m.M_colind, np.int64)
                k = np.flatnonzero(rows != cols)
                self._ld_index = (rows[k], cols[k], k)
            ro, co, k = self._ld_index
            sd = np.sqrt(1.0 / s.qLDiagInv)
            self._Ut[ro, co] = s.qLD[k] * sd[ro]
            self._Ut.flat[::m.nv + 1] = sd
            self._U[:] = self._Ut.T
            if self._ld_ok is None:
                full = np.zeros((m.nv, m.nv))
                mujoco.mj_fullM(m, s, full)
                self._ld_ok = bool(np.allclose(self._U @ self._Ut, full, rtol=1e-9, atol=1e-12 * np.abs(full).max()))
            if self._ld_ok:
                return
        if full is None:
            full = np.zeros((m.nv, m.nv))
            mujoco.mj_fullM(m, s, full)
        rev = np.ascontiguousarray(full[::-1, ::-1])
        mujoco.mju_cholFactor(rev, 1e-300)
        self._U[:] = np.tril(rev)[::-1, ::-1]
        self._Ut[:] = self._U.T

    def _saturated(self) -> tuple:
        """Which velocity servos are at their force limit now (clamped: no implicit damping)."""
        if self._servo_lin is None:      # the affine force law of each servo, read once
            m = self.model
            self._servo_lin = [(a, dof, int(m.jnt_qposadr[int(m.actuator_trnid[a, 0])]),
                                *(float(x) for x in (m.actuator_gainprm[a, 0], m.actuator_biasprm[a, 0],
                                                     m.actuator_biasprm[a, 1], m.actuator_biasprm[a, 2],
                                                     m.actuator_gear[a, 0])), lim, lo, hi)
                               for a, dof, kv, lim, (lo, hi) in self._servos]
        d = self.data
        ctrl, qpos, qvel = d.ctrl, d.qpos, d.qvel
        out = []
        for a, dof, qadr, g0, b0, b1, b2, gear, lim, lo, hi in self._servo_lin:
            if not lim:
                out.append(False)
                continue
            f = (g0 * ctrl[a] + b0 + b1 * qpos[qadr] + b2 * qvel[dof]) * gear
            out.append(bool(f <= lo or f >= hi))
        return tuple(out)

    def _needs_calibration(self) -> bool:
        if not self._calibrated or self._since_cal >= self.penalty.recalibrate_every:
            return True
        if self._limited_servos and self._saturated() != self._sat_cal:
            return True
        if len(self._bend_qadr):
            dq = np.abs(self.data.qpos[self._bend_qadr] - self._q_cal).max()
            if dq > self.penalty.recalibrate_angle_rad:
                return True
        return False

    def _solve(self, y: np.ndarray) -> np.ndarray:
        """``M_hat^-1 y`` for ``y`` (nv,): with a chain's generators (``chain_solve_kernel``) where the
        penalty kernel uses them, else MuJoCo's (:meth:`_solve_mj`)."""
        if self._chain_on[0]:
            self._sv_in[0] = y
            self._cmd_chain_solve()
            return self._sv_out[0].copy()
        return self._solve_mj(y)

    def _solve_mj(self, y: np.ndarray) -> np.ndarray:
        """``M_hat^-1 y`` for ``y`` (nv,) with MuJoCo's ``mj_solveM`` (the NumPy reference's)."""
        import mujoco

        self._mj_factor()
        self._sv_in[0] = y
        mujoco.mj_solveM(self.model, self._scratch, self._sv_out, self._sv_in)
        return self._sv_out[0].copy()

    # ------------------------------------------------------------------ stepping
    def step(self, n: int = 1) -> "WallContacts":
        """Take ``n`` MuJoCo steps with the monitor in the loop; returns the last step's output (the
        configuration each step started from). In query mode with ``PenaltyParams.max_halvings``,
        a step that leaves the wire escaped or deep in the wall is taken again in sub-steps."""
        out = None
        for _ in range(int(n)):
            if self.mode == "query" and self.penalty.max_halvings > 0:
                out = self._adaptive_step()
            else:
                self._forget_snapshots()
                out = self._finish_half(self._query_half())
        return out

    def _query_half(self):
        """``mj_step1``, the query of the configuration it made, the classification and (query mode)
        the wall response: the first half of a step; returns :meth:`_respond`'s output."""
        import mujoco

        tm, tc = self.timing, self.timing_cpu
        clock, cpu = time.perf_counter, time.thread_time
        t0, c0 = clock(), cpu()
        mujoco.mj_step1(self.model, self.data)
        t1, c1 = clock(), cpu()
        self._gather()
        self._stage.run(warm=self.queries > 0)
        t2, c2 = clock(), cpu()
        self.queries += 1
        pre = self._respond(fresh=True)
        t3, c3 = clock(), cpu()
        tm["mujoco_s"] += t1 - t0
        tm["query_s"] += t2 - t1
        tm["monitor_s"] += t3 - t2
        tc["mujoco_s"] += c1 - c0
        tc["query_s"] += c2 - c1
        tc["monitor_s"] += c3 - c2
        return pre

    def _finish_half(self, pre) -> "WallContacts":
        """``mj_step2`` and the output of the configuration :meth:`_query_half` queried."""
        import mujoco

        tm, tc = self.timing, self.timing_cpu
        clock, cpu = time.perf_counter, time.thread_time
        t3, c3 = clock(), cpu()
        mujoco.mj_step2(self.model, self.data)
        t4, c4 = clock(), cpu()
        out = self._finish(pre)
        t5, c5 = clock(), cpu()
        tm["mujoco_s"] += t4 - t3
        tm["monitor_s"] += t5 - t4
        tc["mujoco_s"] += c4 - c3
        tc["monitor_s"] += c5 - c4
        return out

    # ---- step rejection
    def _bad(self, pre) -> bool:
        """The configuration just queried is escaped, not finite or deeper in the wall than
        ``reject_penetration_frac`` of the wire radius."""
        lim = self.penalty.reject_penetration_frac * self.chain.radius_mm
        pen = pre["pen"]
        return bool(self._escaped_now or not np.isfinite(self._pos_mm).all() or (len(pen) and pen.max() > lim))

    def _set_level(self, level: int) -> None:
        """Step with ``2**level`` sub-steps of ``h0 / 2**level`` from now on (its own recorded
        kernels; ``M_hat`` is refactorised for the new step)."""
        if level == self._level:
            return
        self._kerns[self._level] = self._kern
        self._level = level
        self.h = self._h0 / 2 ** level
        self.model.opt.timestep = self.h
        self._diag_hat = (_dof_damping_total(self.model) * self.h * _uses_damping(self.model)
                          + _dof_stiffness(self.model) * self.h ** 2 * _uses_stiffness(self.model))
        self._kern = self._kerns.get(level)     # (None: built by the next _gather at this h)
        self._calibrated = False
        self.refine["max_level"] = max(self.refine["max_level"], level)

    def _forget_snapshots(self) -> None:
        for snap in self._snaps:
            snap["ok"] = None
        self._end_valid = False

    def _reset_refinement(self) -> None:
        """Back to the model's own timestep, no step to take again (a mode switch, a user loop)."""
        self._forget_snapshots()
        if getattr(self, "_level", 0):
            self._set_level(0)
        self._hold = 0

    def _snapshot(self, snap) -> None:
        """The start state of a step: MuJoCo's integration state (with this step's inputs), the
        constraint forces the free velocities use, the level it runs at and the monitor's own."""
        import mujoco

        d = self.data
        snap["ok"] = None
        mujoco.mj_getState(self.model, d, snap["state"], self._state_spec)
        snap.update(mine=self._mine.copy(), qmine=self._qmine.copy(), active=self._active.copy(),
                    was_active=self._was_active.copy(), since_cal=self._since_cal, steps=self.steps,
                    ctrl=d.ctrl.copy(), xfrc=d.xfrc_applied.copy(), user_q=d.qfrc_applied - self._mine,
                    qfrc_constraint=d.qfrc_constraint.copy(), level=self._level)

    def _restore(self, snap) -> None:
        import mujoco

        mujoco.mj_setState(self.model, self.data, snap["state"], self._state_spec)
        self.data.qfrc_constraint[:] = snap["qfrc_constraint"]
        self._mine[:] = snap["mine"]
        self._qmine[:] = snap["qmine"]
        self._active[:] = snap["active"]          # (in place: the kernels read it zero-copy)
        self._was_active[:] = snap["was_active"]
        self._since_cal = snap["since_cal"]
        self.steps = snap["steps"]

    def _inputs_of(self, snap) -> None:
        """The caller's inputs of the step ``snap`` started (controls and applied forces)."""
        d = self.data
        d.ctrl[:], d.xfrc_applied[:] = snap["ctrl"], snap["xfrc"]
        d.qfrc_applied[:] = snap["user_q"] + self._mine

    def _substeps(self, pre, *, check: bool):
        """The rest of a step at the current level after its first :meth:`_query_half` (``pre``).
        Returns ``(output of the first sub-step, whether an inner configuration was bad)``; with
        ``check`` and a finer level left, stops at the first bad one (the step is taken again)."""
        out = self._finish_half(pre)
        can_refine = check and self._level < self.penalty.max_halvings
        worst = 0.0
        for _ in range(2 ** self._level - 1):
            p = self._query_half()
            if can_refine and self._bad(p):
                return out, True
            if len(p["pen"]):
                worst = max(worst, float(p["pen"].max()))
            self._finish_half(p)
        self.refine["substeps"] += 2 ** self._level - 1
        self.refine["substep_max_penetration_mm"] = max(self.refine["substep_max_penetration_mm"], worst)
        return out, False

    def _redo(self, snap):
        """Take the step that started at ``snap`` again at the next finer level, and finer while its
        inner configurations go bad (up to ``max_halvings``); returns its first sub-step's output."""
        pp = self.penalty
        level = snap["level"]
        while True:
            self.refine["rejected_steps"] += 1
            self._restore(snap)
            level += 1
            self._set_level(level)
            self._hold = pp.refine_hold_steps
            self.model.opt.timestep = self.h
            self._inputs_of(snap)
            out, inner_bad = self._substeps(self._query_half(), check=True)
            if not inner_bad:
                self.steps = snap["steps"] + 1
                return out

    def _adaptive_step(self) -> "WallContacts":
        import mujoco

        pp = self.penalty
        try:
            cur, prev = self._snaps[self._snap_i], self._snaps[self._snap_i ^ 1]
            self._snap_i ^= 1
            if self._end_valid:          # the data must still be where the last step left them
                mujoco.mj_getState(self.model, self.data, self._now_phys, self._phys_spec)
                if not np.array_equal(self._now_phys, self._end_phys):
                    prev["ok"] = None
            else:
                prev["ok"] = None
            self._end_valid = False
            self.model.opt.timestep = self.h
            self._snapshot(cur)
            pre = self._query_half()
            bad = self._bad(pre)
            # the step's start is bad and the last step made it: that step again, finer
            while bad and prev["ok"] and prev["level"] < pp.max_halvings:
                self._redo(prev)
                prev["level"] = self._level       # (a further rejection goes finer still)
                self._inputs_of(cur)
                self._snapshot(cur)
                pre = self._query_half()
                bad = self._bad(pre)
            cur["ok"] = not bad
            out, inner_bad = self._substeps(pre, check=not bad)
            if inner_bad:                      # a configuration inside this step: it again, finer
                out = self._redo(cur)
            if self._level:
                self.refine["refined_steps"] += 1
            out.step = self.steps = cur["steps"] + 1
            if self._level:
                self._hold -= 1
                if self._hold <= 0:
                    self._set_level(self._level - 1)
                    self._hold = pp.refine_hold_steps
            mujoco.mj_getState(self.model, self.data, self._end_phys, self._phys_spec)
            self._end_valid = True
            return out
        finally:
            self.model.opt.timestep = self._h0

    def update(self, *, refresh: bool = True) -> "WallContacts":
        """After a plain ``mujoco.mj_step``: query the current configuration, set the forces for the
        next step, return the output. ``refresh=False`` uses the poses MuJoCo left (one step old)."""
        import mujoco

        self._reset_refinement()
        if refresh:
            mujoco.mj_kinematics(self.model, self.data)
            mujoco.mj_comPos(self.model, self.data)
        self._gather()
        self._stage.run(warm=self.queries > 0)
        self.queries += 1
        pre = self._respond(fresh=False)
        return self._finish(pre)

    # ---- internals, split so that MonitorBatch can query many wires in one launch
    def _gather(self):
        if self._kern is None:
            self._kern = _MonitorKernels(self)
        self._kern.points()
        self._pos_mm = self._kern.pos_mm.copy()
        self._time = float(self.data.time)

    def _respond(self, *, fresh: bool):
        """Read the query answers, classify the points, compute (query mode) and apply the forces.

        ``fresh``: called between ``mj_step1`` and ``mj_step2`` (the free forces of this step can be
        evaluated exactly); else after ``mj_step`` (the last step's are used)."""
        P = self._pos_mm
        r = self.chain.radius_mm
        free = None
        if self.mode == "query":
            self._since_cal += 1
            if self._needs_calibration():
                self.calibrate()
            # every point that can reach the wall within this step enters the solve: the free
            # velocities (MuJoCo's own forces of this step, no wall) bound each point's motion
            free = self._free_velocity(fresh)
            o = self._with_velocity(free[1], lambda: self._kern.classify(P, has_vel=True))
        else:
            o = self._kern.classify(P, has_vel=False)
        dist, normal, clearance, pen = o["dist"], o["normal"], o["clearance"], o["pen"]
        branch, segment, arcl, status, region = o["branch"], o["segment"], o["arcl"], o["status"], o["region"]
        flags = o["flags"]
        applied = np.zeros((self.n_points, 3))
        if self.mode == "query":
            # candidates (in the kernel): vessel and sheath points penetrating now, closer than the
            # activation margin plus what they can travel within this step, or pushed in the last step
            cand = np.flatnonzero(flags & 4)
            self._was_active[:] = self._active
            self._active[:] = 0
            if len(cand):
                fast = (flags & 16) != 0
                nc, pc = self._speculative(cand, normal, dist, region, free, fast)
                applied[cand] = self._penalty(cand, nc, pc, free)
                # the wall forces move the wire too (a push at one point swings its neighbours):
                # points that the response itself brings within reach join, and the solve runs again
                # (the same kernel with the velocities of the response: the rule of the candidates)
                # (only in a step with fast points: elsewhere the response changes speeds by far less
                # than the activation margin per step)
                passes = self.penalty.reach_passes if (fast[cand].any() and self._qmine.any()) else 0
                for _ in range(passes):
                    vnew = free[1] + self.h * self._solve(self._qmine)
                    more = self._with_velocity(vnew, lambda: self._kern.classify(P, has_vel=True, flags_only=True))
                    more[cand] = False
                    if not more.any():
                        break
                    cand = np.union1d(cand, np.flatnonzero(more))
                    applied[:] = 0.0
                    nc, pc = self._speculative(cand, normal, dist, region, free, fast)
                    applied[cand] = self._penalty(cand, nc, pc, free)
                self._active[cand] = (applied[cand] != 0.0).any(axis=1)
            else:
                self._qmine = np.zeros(self.model.nv)
            self._apply(self._qmine)
        self._escaped_now = bool((flags & 8).any())
        return dict(dist=dist, normal=normal, branch=branch, segment=segment, arcl=arcl, status=status,
                    region=region, clearance=clearance, pen=pen, applied=applied)

    def _free_velocity(self, fresh: bool):
        """This step's generalised force without the monitor's own and the velocity it gives at the
        end of the step without the wall: ``(qfree (nv,), vfree (nv,))``, SI.

        ``fresh``: between ``mj_step1`` and ``mj_step2`` (exact); else after ``mj_step`` (the last
        step's forces less the monitor's)."""
        import mujoco

        m, d, h = self.model, self.data, self.h
        if fresh:
            self._clear_forces()
            mujoco.mj_fwdActuation(m, d)
            mujoco.mj_fwdAcceleration(m, d)
            qfree = d.qfrc_smooth.copy()
        else:
            qfree = d.qfrc_smooth - self._qmine
        if self._k_implicit is not None:      # discrete: springs at q + h v' (M_hat holds h^2 K)
            qfree = qfree - h * self._k_implicit * d.qvel
        # MuJoCo's own constraints (joint limits; contacts not switched off) act in this step too:
        # their force of the last step is the estimate
        qfree = qfree + d.qfrc_constraint
        return qfree, d.qvel + h * self._solve(qfree)

    def _with_velocity(self, qvel, fn):
        """``fn()`` while ``data.cvel`` holds the body velocities of the joint velocities ``qvel`` (nv,)
        at the current poses (MuJoCo's ``mj_comVel`` with ``qvel`` swapped in); then the data's own
        velocities are restored (``cvel`` / ``cdof_dot`` recomputed from the same inputs, bit for bit)."""
        import mujoco

        m, d = self.model, self.data
        keep = d.qvel.copy()
        d.qvel[:] = qvel
        mujoco.mj_comVel(m, d)
        try:
            return fn()
        finally:
            d.qvel[:] = keep
            mujoco.mj_comVel(m, d)

    def _speculative(self, cand, normal, dist, region, free, fast):
        """Normals and penetrations (m) of the candidates for the solve: the wall at the current point,
        or, for points that can move more than ``speculative_frac`` of the wire radius within this
        step, the wall at the point's free end-of-step position ``q = p + h v_free``, linearised
        there: ``pen(p') ~ pen(q) + n_q . (p' - q)``, i.e. normal ``n_q`` and current penetration
        ``pen(q) - n_q . (q - p)``. A fast point then meets the wall it will reach, not the (possibly
        unrelated, e.g. on the axis of a tube) nearest wall of where it starts."""
        r = self.chain.radius_mm
        n = normal[cand].copy()
        p = (dist[cand] + r) * MM
        if not fast[cand].any():        # (the classify kernel's flag: free motion > speculative_frac * r)
            return n, p
        vel = np.empty((self.n_points, 3))
        self._with_velocity(free[1], lambda: self._point_velocities(out=vel))
        step = self.h * vel[cand]                              # mm
        lim = self.penalty.speculative_frac * r
        far = (np.einsum("ij,ij->i", step, step) > lim * lim) & (region[cand] != REGION_BEYOND_END)
        if far.any():
            Q = self._pos_mm[cand[far]] + step[far]
            dq, nq = self._wall_at(Q)
            ok = np.isfinite(dq) & np.isfinite(nq).all(axis=1)
            k = np.flatnonzero(far)[ok]
            n[k] = nq[ok]
            p[k] = (dq[ok] + r - np.einsum("ij,ij->i", nq[ok], step[k])) * MM
        return n, p

    def _wall_at(self, Q):
        """Signed distance (mm) and outward normal of the wall at points ``Q`` (k, 3) mm: the
        query's, or the introducer sheath's cylinder behind the inlet plane (as the classify kernel)."""
        res = self.query.query(Q, geometry=self.geometry)
        d, n = res.distance.astype(np.float64), res.normal.astype(np.float64)
        inl = self.inlet
        if inl is not None:
            a = Q @ inl["tangent"] - inl["offset"]
            radial = Q - inl["point"] - a[:, None] * inl["tangent"]
            rho = np.linalg.norm(radial, axis=1)
            dc = rho - inl["radius"]
            # behind the inlet plane the union of the sheath and the vessel; behind the sheath's back
            # end the cylinder guides the response all the way to the driver (the kernel's rule,
            # without its check of the points toward the driver: these are candidates already)
            behind = (a < inl["back"]) & ~(d <= 0.0)
            s = behind | ((a < 0.0) & ~(d <= dc))
            if s.any():
                d[s] = dc[s]
                n[s] = radial[s] / np.maximum(rho[s], 1e-12)[:, None]
        return d, n

    def _point_velocities(self, *, out) -> None:
        """Velocities (mm/s) of the wire points from ``data.cvel`` at the current poses, into
        ``out`` (p, 3) (what the classify kernel computes for its candidate rule)."""
        d = self.data
        cv = d.cvel[self.chain.point_body]                     # (p, 6): angular, linear at the tree's com
        r = self._pos_mm * MM - d.subtree_com[self._point_root]
        w, v = cv[:, :3], cv[:, 3:]
        out[:, 0] = (v[:, 0] + w[:, 1] * r[:, 2] - w[:, 2] * r[:, 1]) / MM
        out[:, 1] = (v[:, 1] + w[:, 2] * r[:, 0] - w[:, 0] * r[:, 2]) / MM
        out[:, 2] = (v[:, 2] + w[:, 0] * r[:, 1] - w[:, 1] * r[:, 0]) / MM

    def _penalty(self, idx, n, p_m, free):
        """The wall forces of the candidates ``idx`` (see :meth:`_penalty_numpy` for the equations):
        one launch of the compiled penalty kernel (``_harness_kernels.penalty_kernel``), the NumPy
        version where the kernel's active set did not settle."""
        kern = self._kern
        a = len(idx)
        if kern is None:                    # (before the first step binds the kernels)
            return self._penalty_numpy(idx, n, p_m, free)
        kern.pen_n[0] = a
        kern.pen_cand[:a] = idx
        kern.pen_normal[:a] = n
        kern.pen_p[:a] = p_m
        kern.pen_start[:a] = (self._was_active[idx] != 0) | (p_m > 0)
        kern.pen_vfree[:] = free[1]
        kern.cmd_penalty()
        if kern.pen_status[0] != 0:
            return self._penalty_numpy(idx, n, p_m, free)
        self._qmine = kern.pen_qmine.copy()
        return kern.pen_F[:a].copy()

    def _penalty_numpy(self, idx, n, p_m, free):
        """Normal forces ``f >= 0`` of the springs ``f = k p' + c v'`` evaluated at the end of the step
        (implicit: ``p' = p + h v'``, ``v' = v_free - h G f``, with ``G`` the normal block of
        ``J M_hat^-1 J^T`` over the candidate points), then capped Coulomb friction (two passes, so
        that the normal forces see the friction's normal effect). Returns the point forces ``(k, 3)`` N.

        The point Jacobians are never formed: their products come from MuJoCo's motion axes
        (``cdof``) and the dof masks (:func:`_dof_masks`), a few small matrix products per step;
        ``M_hat^-1`` is MuJoCo's (``mj_solveM`` / ``mj_solveM2`` on the tree factorisation,
        ``mju_mulMatMatT``, ``mju_cholFactor``): no BLAS threads in the hot loop."""
        import mujoco

        m, d = self.model, self.data
        pp = self.penalty
        h = self.h
        a = len(idx)
        ang, lin = d.cdof[:, :3], d.cdof[:, 3:]
        mask = self._dof_mask[idx]                                        # (a, nv)
        r = self._pos_mm[idx] * MM - d.subtree_com[self._point_root[idx]]
        ang_t, lin_t = ang.T, lin.T

        def jt(F):          # J^T F over the candidates: (nv,)
            return (mask * (F @ lin_t + _cross(r, F) @ ang_t)).sum(axis=0)

        def jv(q):          # point velocities J q of joint velocities q (nv,): (a, 3)
            w = mask * q
            return w @ lin + _cross(w @ ang, r)

        qfree, vfree = free                   # this step's forces without the monitor's own (_free_velocity)
        jn = mask * (n @ lin_t + _cross(r, n) @ ang_t)                   # (a, nv) normal rows
        # G = jn M_hat^-1 jn^T = Y Y^T with Y = D^-1/2 L^-T jn^T (half solves: half the work of mj_solveM)
        Y = np.empty_like(jn)
        self._mj_factor()
        mujoco.mj_solveM2(m, self._scratch, Y, jn, self._sqrt_inv_d)
        G = np.empty((a, a))
        mujoco.mju_mulMatMatT(G, Y, Y)
        G = 0.5 * (G + G.T)
        V = jv(vfree)
        vn = (V * n).sum(axis=1)
        k = pp.stiffness_n_per_m
        g = np.maximum(G.diagonal().copy(), 1e-300)
        w = 2.0 * pp.damping_ratio * np.sqrt(k / g) + h * k        # c + h k, c = 2 zeta sqrt(k m)
        # (I + h W G) f = k p + W v  <=>  (W^-1 + h G) f = W^-1 k p + v   (symmetric positive)
        S = h * G
        S.flat[::a + 1] += 1.0 / w
        rhs0 = k * p_m / w + vn
        Ft = np.zeros((a, 3))
        # the active set starts from the points pushed last step and those inside the wall now
        f, act = _nonneg_cholsolve(S, rhs0, active=(self._was_active[idx] != 0) | (p_m > 0))
        if pp.friction > 0 and (f > 0).any():
            # velocity change of the normal response: h M_hat^-1 jn^T (-f)
            Vn = V + jv(-h * self._solve_mj(f @ jn))
            vt = Vn - (Vn * n).sum(axis=1)[:, None] * n
            sl = np.sqrt((vt * vt).sum(axis=1))
            t = vt / np.maximum(sl, 1e-300)[:, None]
            # capped Coulomb: never more than what stops the sliding in one step (the normal
            # mobility standing in for the tangential one)
            ft = np.minimum(pp.friction * f, sl / (h * g))
            Ft = -ft[:, None] * t
            if pp.friction_normal_pass:
                # the normal forces again, with the friction's effect on the normal speeds
                dvt = h * self._solve_mj(jt(Ft))
                f, _ = _nonneg_cholsolve(S, rhs0 + jn @ dvt, active=act)
                fl = np.sqrt((Ft * Ft).sum(axis=1))
                Ft *= np.minimum(1.0, pp.friction * f / np.maximum(fl, 1e-300))[:, None]
        F = -f[:, None] * n + Ft
        self._qmine = jt(F)
        return F

    def _apply(self, q):
        """Set this monitor's share of ``qfrc_applied`` to ``q`` (nv,) N / N m: the generalised force
        ``J^T F`` of the point forces (what MuJoCo would make of them as ``xfrc_applied`` wrenches
        at this configuration; the user's own applied forces are kept)."""
        d = self.data
        d.qfrc_applied += q - self._mine
        self._mine[:] = q

    def _native(self):
        """MuJoCo contacts between wire and wall/sheath geoms: (force on the wire (p, 3) N, count (p,)).

        Vectorised ``mj_contactForce``: the contact-frame force from ``efc_force`` (pyramidal cone:
        normal = sum of the edge forces, friction_j = mu_j (f_2j - f_2j+1); elliptic: the rows as
        they are), turned to the world frame and attributed to the nearest point of the touching
        wire capsule."""
        m, d = self.model, self.data
        F = np.zeros((self.n_points, 3))
        cnt = np.zeros(self.n_points, np.int32)
        nc = d.ncon
        if nc == 0:
            return F, cnt
        con = d.contact
        geom = con.geom[:nc]
        g1, g2 = geom[:, 0], geom[:, 1]
        w1 = self._seg_of_geom[g1] >= 0
        w2 = self._seg_of_geom[g2] >= 0
        sel = np.nonzero((w1 & self._is_wall[g2]) | (w2 & self._is_wall[g1]))[0]
        sel = sel[con.efc_address[sel] >= 0]
        if not len(sel):
            return F, cnt
        adr = con.efc_address[sel]
        dim = con.dim[sel]
        efc = d.efc_force
        fc = np.zeros((len(sel), 3))
        pyramidal = m.opt.cone == 0
        for k in np.unique(dim):
            rows = np.nonzero(dim == k)[0]
            base = adr[rows]
            if k == 1:
                fc[rows, 0] = efc[base]
            elif pyramidal:
                ne = 2 * (k - 1)
                E = efc[base[:, None] + np.arange(ne)[None]]               # (r, ne) edge forces
                fc[rows, 0] = E.sum(axis=1)
                mu = con.friction[sel[rows]]
                for j in range(min(2, k - 1)):
                    fc[rows, 1 + j] = mu[:, j] * (E[:, 2 * j] - E[:, 2 * j + 1])
            else:
                E = efc[base[:, None] + np.arange(k)[None]]
                fc[rows, :min(3, k)] = E[:, :min(3, k)]
        fr = con.frame[sel].reshape(-1, 3, 3)                                # rows: normal, t1, t2
        world = np.einsum("cij,ci->cj", fr, fc)                             # force on geom2
        sign = np.where(w2[sel], 1.0, -1.0)                                  # the wire's share
        world *= sign[:, None]
        seg = np.where(w2[sel], self._seg_of_geom[g2[sel]], self._seg_of_geom[g1[sel]])
        # nearest sample of the touching capsule
        P = self._pos_mm * MM
        a0 = P[np.minimum(seg * self.chain.samples_per_segment, self.n_points - 1)]
        a1 = P[np.minimum((seg + 1) * self.chain.samples_per_segment, self.n_points - 1)]
        ab = a1 - a0
        t = np.einsum("ci,ci->c", con.pos[sel] - a0, ab) / np.maximum(np.einsum("ci,ci->c", ab, ab), 1e-300)
        j = seg * self.chain.samples_per_segment + np.rint(np.clip(t, 0.0, 1.0) * self.chain.samples_per_segment)
        j = np.minimum(j.astype(np.int64), self.n_points - 1)
        np.add.at(F, j, world)
        np.add.at(cnt, j, 1)
        return F, cnt

    def _finish(self, pre):
        nf, nc = self._native()
        escaped = self._escaped_now
        stable = math.isfinite(float(self._pos_mm.sum()))     # (a NaN or an infinity anywhere)
        self.steps += 1
        return WallContacts(
            step=self.steps, time_s=self._time, point=self._point_ids.copy(), position_mm=self._pos_mm,
            normal=pre["normal"], distance_mm=pre["dist"], clearance_mm=pre["clearance"],
            penetration_mm=pre["pen"], branch=pre["branch"], segment=pre["segment"], arclength_mm=pre["arcl"],
            status=pre["status"], region=pre["region"], native_force_n=nf, native_count=nc,
            applied_force_n=pre["applied"], radius_mm=self.chain.radius_mm, escaped=escaped, stable=stable,
            margin_mm=self.margin_mm)


def _cross(a, b):
    """Row-wise cross product of two ``(k, 3)`` arrays (half the overhead of ``np.cross`` for small k)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _dof_masks(model, bodies) -> np.ndarray:
    """``(len(bodies), nv)`` float64: 1 where the dof moves the body (a dof of the body or of one
    of its ancestors), the sparsity of every point Jacobian on that body."""
    nb = model.nbody
    moves = np.zeros((nb, model.nv))
    for b in range(1, nb):               # parents come before children in MuJoCo's body order
        moves[b] = moves[model.body_parentid[b]]
        a, k = int(model.body_dofadr[b]), int(model.body_dofnum[b])
        if k:
            moves[b, a:a + k] = 1.0
    return moves[np.asarray(bodies, np.int64)]


def _nonneg_cholsolve(S, b, tol: float = 1e-12, active=None):
    """The contact forces: ``x >= 0`` minimising ``x^T S x / 2 - b^T x`` (``S`` symmetric positive
    definite), i.e. ``S x = b`` where ``x > 0`` and ``S x >= b`` where ``x = 0``.

    An active set started from ``active`` (bool (n,), default all): drop the rows whose force
    comes out negative, take back the most violated free row, re-solve (MuJoCo's dense Cholesky)
    until the KKT conditions hold; falls back on ``scipy.optimize.nnls`` (Lawson-Hanson) if that
    has not settled after ``2 n + 4`` solves. Returns ``(x, active)``."""
    import mujoco

    n = len(b)
    b = np.ascontiguousarray(b, dtype=np.float64)
    chol_factor, chol_solve = mujoco.mju_cholFactor, mujoco.mju_cholSolve
    scale = tol * max(1.0, float(np.abs(b).max()))
    if active is None or active.all():
        # the common case (every candidate pushes): one factorisation
        L = S.copy()
        chol_factor(L, 1e-300)
        x = np.empty(n)
        chol_solve(x, L, b)
        if x.min() >= -scale:
            np.maximum(x, 0.0, out=x)
            return x, np.ones(n, bool)
    act = np.ones(n, bool) if active is None else np.array(active, bool)
    x = np.zeros(n)
    for _ in range(2 * n + 4):
        sel = np.flatnonzero(act)
        x[:] = 0.0
        if len(sel):
            L = S.copy() if len(sel) == n else S[sel[:, None], sel]
            chol_factor(L, 1e-300)
            xs = np.empty(len(sel))
            chol_solve(xs, L, b[sel])
            bad = xs < -scale
            if bad.any():
                act[sel[bad]] = False
                continue
            x[sel] = np.maximum(xs, 0.0)
            if len(sel) == n:
                return x, act
        free = np.flatnonzero(~act)
        r = S[free] @ x - b[free]           # must be >= 0 where the force is zero
        k = int(r.argmin())
        if r[k] >= -scale:
            return x, act
        act[free[k]] = True
    from scipy.linalg import cholesky, solve_triangular
    from scipy.optimize import nnls

    L = cholesky(S, lower=True, check_finite=False)
    x, _ = nnls(L.T, solve_triangular(L, b, lower=True, check_finite=False))
    x = np.maximum(x, 0.0)
    return x, x > 0


def _any_collision_left(model, wire_geoms) -> bool:
    """Whether some geom pair that involves the wire can still collide (contype/conaffinity)."""
    wg = np.array(sorted(wire_geoms))
    other = np.setdiff1d(np.arange(model.ngeom), wg)
    wt = np.bitwise_or.reduce(model.geom_contype[wg]) if len(wg) else 0
    wa = np.bitwise_or.reduce(model.geom_conaffinity[wg]) if len(wg) else 0
    ot = model.geom_contype[other]
    oa = model.geom_conaffinity[other]
    if model.npair or np.any((ot & wa) | (oa & wt)):
        return True
    # wire self-collision
    return bool(np.any((model.geom_contype[wg][:, None] & model.geom_conaffinity[wg][None]) != 0))


def _integrator(model):
    import mujoco

    return int(model.opt.integrator), mujoco.mjtIntegrator


def _uses_damping(model) -> float:
    i, I = _integrator(model)
    return 0.0 if i == int(I.mjINT_RK4) else 1.0


def _uses_stiffness(model) -> float:
    i, I = _integrator(model)
    return 1.0 if i == int(I.mjINT_DISCRETE) else 0.0


def _dof_damping_total(model) -> np.ndarray:
    """Joint damping plus the velocity gains of affine joint actuators, per dof (N s/m or N m s/rad).
    Euler integrates only the joint damping implicitly."""
    import mujoco

    D = model.dof_damping.astype(np.float64).copy()
    i, I = _integrator(model)
    if i == int(I.mjINT_EULER):
        return D
    for a in range(model.nu):
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            continue
        if model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_AFFINE:
            continue
        kv = -float(model.actuator_biasprm[a, 2])
        if kv <= 0:
            continue
        j = int(model.actuator_trnid[a, 0])
        dof = int(model.jnt_dofadr[j])
        g = float(model.actuator_gear[a, 0])
        D[dof] += kv * g * g
    return D


def _velocity_servos(model) -> list:
    """Affine joint actuators with velocity feedback: (actuator, dof, kv * gear^2, forcelimited, range)."""
    import mujoco

    out = []
    for a in range(model.nu):
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or \
                model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_AFFINE:
            continue
        kv = -float(model.actuator_biasprm[a, 2])
        if kv <= 0:
            continue
        dof = int(model.jnt_dofadr[int(model.actuator_trnid[a, 0])])
        g = float(model.actuator_gear[a, 0])
        out.append((a, dof, kv * g * g, bool(model.actuator_forcelimited[a]),
                    tuple(float(x) for x in model.actuator_forcerange[a])))
    return out


def _dof_stiffness(model) -> np.ndarray:
    import mujoco

    K = np.zeros(model.nv)
    for j in range(model.njnt):
        t = model.jnt_type[j]
        dof = int(model.jnt_dofadr[j])
        if t in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            K[dof] += model.jnt_stiffness[j]
        elif t == mujoco.mjtJoint.mjJNT_BALL:
            K[dof:dof + 3] += model.jnt_stiffness[j]
    return K


# ----------------------------------------------------------------------------- replayed CPU launches
class _Replay:
    """Replays a recorded CPU ``wp.Launch`` with its argument struct packed once.

    ``Launch.launch()`` on the CPU packs every kernel argument into a fresh ctypes struct at each
    call (about 1 us per argument: 35-40 us for the query's or the classification's launch). The
    arguments of a recorded launch never change (their arrays are fixed; per-step scalars travel in
    arrays), so the struct is packed once and the kernel's entry point called with it. Falls back on
    ``Launch.launch()`` when the Launch does not look as expected (another Warp version, a block
    launch, a capture in progress)."""

    def __init__(self, cmd):
        import ctypes

        self.cmd = cmd
        self._fwd = None
        try:
            if cmd.device.is_cpu and int(getattr(cmd, "block_dim", 1)) <= 1 and not cmd.adjoint:
                params = cmd.params
                cmd.launch()                     # fills the kernel's struct cache
                ArgsStruct, fields = cmd.kernel._invoke_cache[(tuple(type(x) for x in params[1:]), False)]
                args = ArgsStruct()
                for i, f in enumerate(fields):
                    setattr(args, f[0], params[1 + i])
                self._keep = (params, args)
                self._b, self._a = ctypes.byref(params[0]), ctypes.byref(args)
                self._fwd = cmd.hooks.forward
        except Exception:  # noqa: BLE001 (Warp internals changed: replay through Launch.launch)
            self._fwd = None

    def __call__(self) -> None:
        if self._fwd is not None:
            self._fwd(self._b, self._a)
        else:
            self.cmd.launch()


# ----------------------------------------------------------------------------- query staging
class _QueryStage:
    """Host arrays for the points and answers of one query launch over ``n`` points (mm), with
    device copies when the query lives on a GPU."""

    def __init__(self, query, n: int, geometry: str):
        from .query import _wp

        wp = _wp()
        self.query, self.n, self.geometry = query, int(n), geometry
        dev = query.device
        self.on_cpu = dev.is_cpu
        self.buf = query.allocate(self.n)
        self.cmd, self._tried = None, False
        if self.on_cpu:
            self.pts_dev = wp.zeros(self.n, dtype=wp.vec3, device=dev)
            self.points = self.pts_dev.numpy()     # shares memory with the Warp array
            b = self.buf
            self.distance, self.normal = b.distance.numpy(), b.normal.numpy()
            self.branch, self.segment = b.branch.numpy(), b.segment.numpy()
            self.arclength, self.status = b.arclength.numpy(), b.status.numpy()
            # host-side Warp arrays of the points and the answers (the monitor's kernels run on the CPU)
            self.host_points = self.pts_dev
            self.host = {k: getattr(b, k) for k in ("distance", "normal", "branch", "segment", "arclength", "status")}
        else:
            self.pts_host = wp.zeros(self.n, dtype=wp.vec3, device="cpu", pinned=True)
            self.pts_dev = wp.zeros(self.n, dtype=wp.vec3, device=dev)
            self.points = self.pts_host.numpy()
            self._host = {k: wp.zeros(self.n, dtype=getattr(self.buf, k).dtype, device="cpu", pinned=True)
                          for k in ("distance", "normal", "branch", "segment", "arclength", "status")}
            for k, a in self._host.items():
                setattr(self, k, a.numpy())
            self.host_points = self.pts_host
            self.host = self._host

    def run(self, *, warm: bool) -> None:
        if not self.n:
            return
        if self.on_cpu and warm and self.cmd is not None:     # the hot loop: one replayed launch
            self.cmd()
            return
        from .query import _wp

        wp = _wp()
        if not self.on_cpu:
            wp.copy(self.pts_dev, self.pts_host)
        if warm and self.cmd is None and not self._tried:
            self.cmd = self._record()
        if warm and self.cmd is not None:
            self.cmd()
        else:
            self.query.query_into(self.pts_dev, out=self.buf, geometry=self.geometry, units="mm", warm=warm)
        if self.on_cpu:
            return
        for k, a in self._host.items():
            wp.copy(a, getattr(self.buf, k))
        wp.synchronize_device(self.query.device)


    def _record(self):
        """A recorded Warp launch of the warm query over these buffers (``wp.Launch``), replayed each
        step without re-packing the ~30 kernel arguments (about 10x less launch overhead for a
        wire's few hundred points). The launch that :meth:`VesselQuery.query_into` makes is captured
        with ``record_cmd=True``; it is used only if there was exactly one and its answers equal a
        plain warm query's, else every step goes through ``query_into``."""
        import warp

        self._tried = True
        q, buf = self.query, self.buf
        q.query_into(self.pts_dev, out=buf, geometry=self.geometry, units="mm", warm=True)
        ref = [np.array(getattr(buf, k).numpy(), copy=True) for k in ("distance", "status", "branch")]
        captured = []
        orig = warp.launch

        def capture(*args, **kwargs):
            kwargs["record_cmd"] = True
            cmd = orig(*args, **kwargs)
            captured.append(cmd)
            return cmd

        warp.launch = capture
        try:
            q.query_into(self.pts_dev, out=buf, geometry=self.geometry, units="mm", warm=True)
        except Exception:  # noqa: BLE001 (an API change in the query or Warp: stay on query_into)
            return None
        finally:
            warp.launch = orig
        if len(captured) != 1 or not hasattr(captured[0], "launch"):
            return None
        cmd = _Replay(captured[0]) if q.device.is_cpu else captured[0].launch
        cmd()
        warp.synchronize_device(q.device)
        got = [getattr(buf, k).numpy() for k in ("distance", "status", "branch")]
        same = all(np.array_equal(a, b, equal_nan=True) for a, b in zip(ref, got))
        return cmd if same else None


class _MonitorKernels:
    """A monitor's per-step Warp launches on the CPU, recorded once (``record_cmd=True``) over
    fixed arrays and replayed each step: the wire points straight from zero-copy views of MuJoCo's
    ``data.geom_xpos`` / ``data.geom_xmat`` into the query's input, and the classification of the
    query's answers (sheath, open ends, clearance, penetration, query-mode candidates, escape).
    Per-step scalars travel in small arrays, so the recorded launches never change."""

    def __init__(self, mon):
        from . import _harness_kernels as K
        from .query import _wp

        wp = _wp()
        cpu = "cpu"
        d, ch, st = mon.data, mon.chain, mon._stage
        n = mon.n_points
        self.n, self.lo = n, int(mon._lo)
        # zero-copy views of MuJoCo's memory (MjData's buffers never move)
        self._mj = (d.geom_xpos, d.geom_xmat.reshape(-1, 3, 3))
        xpos = wp.array(self._mj[0], dtype=wp.vec3d, device=cpu, copy=False)
        xmat = wp.array(self._mj[1], dtype=wp.mat33d, device=cpu, copy=False)
        pgeom = wp.array(ch.geoms[ch.point_segment].astype(np.int32), dtype=wp.int32, device=cpu)
        pu = wp.array(np.ascontiguousarray(ch._u, np.float64), dtype=wp.float64, device=cpu)
        self._pos = wp.zeros(n, dtype=wp.vec3d, device=cpu)
        self.pos_mm = self._pos.numpy()
        self._keep = [xpos, xmat, pgeom, pu]
        self.cmd_points = _Replay(wp.launch(K.wire_points_kernel, dim=n, inputs=[xpos, xmat, pgeom, pu, self.lo],
                                            outputs=[st.host_points, self._pos], device=cpu, record_cmd=True))
        # classification
        inl = mon.inlet
        has = 0 if inl is None else 1
        ip = np.zeros(3) if inl is None else np.asarray(inl["point"], float)
        it = np.zeros(3) if inl is None else np.asarray(inl["tangent"], float)
        ir = 0.0 if inl is None else float(inl["radius"])
        io = 0.0 if inl is None else float(inl["offset"])
        ib = -math.inf if inl is None else float(inl["back"])
        ne = len(mon._end_r)
        m = max(ne, 1)

        def arr(a, dt, shape):
            x = np.zeros(shape)
            if ne:
                x[:ne] = a
            return wp.array(x, dtype=dt, device=cpu)

        self._end_p = mon._end_p.reshape(-1, 3)
        self._end_r = mon._end_r.reshape(-1)
        ends = [arr(self._end_p, wp.vec3d, (m, 3)), arr(mon._end_t.reshape(-1, 3), wp.vec3d, (m, 3)),
                arr(self._end_r, wp.float64, (m,)), arr(mon._end_off.reshape(-1), wp.float64, (m,))]
        self._end_idx = wp.zeros(m, dtype=wp.int32, device=cpu)
        self._n_on = wp.zeros(1, dtype=wp.int32, device=cpu)
        self.end_idx, self.n_on = self._end_idx.numpy(), self._n_on.numpy()
        self.cmd_ends = None
        if ne:
            self.cmd_ends = _Replay(wp.launch(
                K.near_ends_kernel, dim=1, device=cpu, record_cmd=True,
                inputs=[self._pos, n, ends[0], ends[2], ne, wp.float64(float(ch.radius_mm))],
                outputs=[self._end_idx, self._n_on]))
        self._has_vel = wp.zeros(1, dtype=wp.int32, device=cpu)
        self.has_vel = self._has_vel.numpy()
        cvel = wp.array(d.cvel, dtype=wp.float64, device=cpu, copy=False)
        com = wp.array(d.subtree_com, dtype=wp.vec3d, device=cpu, copy=False)
        pbody = wp.array(ch.point_body.astype(np.int32), dtype=wp.int32, device=cpu)
        proot = wp.array(mon._point_root.astype(np.int32), dtype=wp.int32, device=cpu)
        self._keep += [cvel, com, pbody, proot]
        self._active = wp.array(mon._active, dtype=wp.int32, device=cpu, copy=False)   # the monitor's own
        r = float(ch.radius_mm)
        self.radius = r
        near = float(mon.penalty.activation_margin_frac) * r
        out = {"dist": (wp.float64, ()), "normal": (wp.vec3d, ()), "branch": (wp.int64, ()),
               "segment": (wp.int64, ()), "arcl": (wp.float64, ()), "status": (wp.int32, ()),
               "region": (wp.int8, ()), "clearance": (wp.float64, ()), "pen": (wp.float64, ()),
               "flags": (wp.int32, ())}
        self._out = {k: wp.zeros(n, dtype=t, device=cpu) for k, (t, _) in out.items()}
        self.out = {k: a.numpy() for k, a in self._out.items()}
        h = st.host
        self._keep += ends + [h]
        self.cmd_classify = _Replay(wp.launch(
            K.classify_kernel, dim=n, device=cpu, record_cmd=True,
            inputs=[self._pos, h["distance"], h["normal"], h["branch"], h["segment"], h["arclength"], h["status"],
                    self.lo, has, wp.vec3d(*ip), wp.vec3d(*it), wp.float64(ir), wp.float64(io), wp.float64(ib), *ends,
                    self._end_idx, self._n_on, wp.float64(r), cvel, com, pbody, proot, self._has_vel,
                    wp.float64(float(mon.penalty.reach_factor) * mon.h), wp.float64(mon.h),
                    wp.float64(float(mon.penalty.speculative_frac) * r), wp.float64(near), self._active],
            outputs=[self._out[k] for k in out]))

        # the query-mode response (CollisionMonitor._penalty): scratch sized for every point a candidate
        nv = int(mon.model.nv)
        pp = mon.penalty

        def z(shape, dt=wp.float64):
            return wp.zeros(shape, dtype=dt, device=cpu)

        pen_in = {"n": z(1, wp.int32), "cand": z(n, wp.int32), "normal": z(n, wp.vec3d), "p": z(n),
                  "start": z(n, wp.int32), "vfree": z(nv)}
        pen_out = {"F": z(n, wp.vec3d), "qmine": z(nv), "status": z(1, wp.int32)}
        for k_, a_ in (pen_in | pen_out).items():
            setattr(self, f"pen_{k_}", a_.numpy())
        cdof = wp.array(d.cdof, dtype=wp.float64, device=cpu, copy=False)
        mask = wp.array(mon._dof_mask, dtype=wp.float64, device=cpu, copy=False)
        ptop = wp.array(mon._point_top, dtype=wp.int32, device=cpu)
        U = wp.array(mon._U, dtype=wp.float64, device=cpu, copy=False)
        Ut = wp.array(mon._Ut, dtype=wp.float64, device=cpu, copy=False)
        scratch = [z((n, nv)), z((n, nv)), z((n, n)), z((n, n)), z(n, wp.vec3d), z(n, wp.vec3d), z(n, wp.int32),
                   z(n), z(n), z(n), z(n), z(n), z(n, wp.int32), z(n, wp.int32), z(nv), z((1, nv)), z((1, nv)), z(nv),
                   z(nv, wp.vec3d), z(nv, wp.vec3d), z(nv, wp.vec3d), z(nv, wp.vec3d), z(n, wp.vec3d)]
        chain = [wp.array(mon._chain_on, dtype=wp.int32, device=cpu, copy=False),
                 wp.array(mon._chain_alpha, dtype=wp.spatial_vectord, device=cpu, copy=False),
                 wp.array(mon._chain_S, dtype=wp.spatial_vectord, device=cpu, copy=False),
                 wp.array(mon._chain_sd, dtype=wp.float64, device=cpu, copy=False)]
        self._keep += [pen_in, pen_out, cdof, mask, ptop, U, Ut, chain, scratch]
        self.cmd_penalty = _Replay(wp.launch(
            K.penalty_kernel, dim=1, device=cpu, record_cmd=True,
            inputs=[pen_in["n"], pen_in["cand"], pen_in["normal"], pen_in["p"], pen_in["start"], self._pos, com,
                    proot, cdof, mask, ptop, int(mon._dof_prefix), U, Ut, *chain, pen_in["vfree"], nv, wp.float64(mon.h),
                    wp.float64(pp.stiffness_n_per_m), wp.float64(pp.damping_ratio), wp.float64(pp.friction),
                    1 if pp.friction_normal_pass else 0, wp.float64(1e-12), *scratch],
            outputs=[pen_out["F"], pen_out["qmine"], pen_out["status"]]))

    def points(self) -> None:
        """The wire points of the current poses into the query's input and :attr:`pos_mm`."""
        self.cmd_points()

    def classify(self, P, *, has_vel: bool, flags_only: bool = False):
        """Classify this step's points (after the query ran); returns copies (the arrays own
        their memory) and the flags as bool arrays. ``P``: this step's :attr:`pos_mm` copy;
        ``has_vel``: ``data.cvel`` holds the body velocities of this step's free joint velocities.
        ``flags_only``: return only the candidate flags (a bool copy), for a re-check of the rule."""
        if self.cmd_ends is not None:
            # open ends within reach of the wire's bounding box (a whole-brain tree has ~80)
            self.cmd_ends()
        self.has_vel[0] = 1 if has_vel else 0
        self.cmd_classify()
        if flags_only:
            return (self.out["flags"] & 4) != 0
        # copies (the records keep them); the flags: bit 0 walled, 1 finite, 2 candidate, 3 escaped, 4 fast
        return {k: a.copy() for k, a in self.out.items()}


class MonitorBatch:
    """Many wires (each its own ``(model, data)``) against one vessel: one query launch per step
    for all of their points (the GPU path: ``VesselQuery(..., device="cuda:0")``).

    ``MonitorBatch(pairs, query, **monitor_kwargs)`` with ``pairs`` a list of ``(model, data)``;
    :meth:`step` steps every data once and returns the list of :class:`WallContacts`.
    """

    def __init__(self, pairs, query, *, geometry: str = "capsules", **kwargs):
        import mujoco

        pairs = list(pairs)
        if not pairs:
            raise InputError("pairs: expected at least one (model, data) pair")
        n_each = [WireChain(m, prefix=kwargs.get("prefix", "wire/"),
                            samples_per_segment=kwargs.get("samples_per_segment", 2)).n_points for m, _ in pairs]
        self.stage = _QueryStage(query, int(sum(n_each)), geometry)
        self.monitors = []
        lo = 0
        for (m, d), n in zip(pairs, n_each):
            mon = CollisionMonitor(m, d, query, geometry=geometry, _stage=self.stage, **kwargs)
            mon._lo = lo
            lo += n
            self.monitors.append(mon)
        self.queries = 0
        self.query_seconds = 0.0      # wall seconds of the query launches (copies and sync included)
        self._mj = mujoco

    @property
    def n_points(self) -> int:
        return self.stage.n

    def step(self) -> list:
        mj = self._mj
        for mon in self.monitors:
            mj.mj_step1(mon.model, mon.data)
            mon._gather()
        t0 = time.perf_counter()
        self.stage.run(warm=self.queries > 0)
        self.query_seconds += time.perf_counter() - t0
        self.queries += 1
        out = []
        for mon in self.monitors:
            mon.queries += 1
            pre = mon._respond(fresh=True)
            mj.mj_step2(mon.model, mon.data)
            out.append(mon._finish(pre))
        return out


# ----------------------------------------------------------------------------- the run log
class ContactLog:
    """Accumulates :class:`WallContacts` records step by step (touching points only) plus per-step
    series; :meth:`arrays` gives what ``contacts.npz`` holds.

    Per record (rows ``r``): ``step (r,) int64``, ``time_s (r,)`` and every field of
    :data:`RECORD_FIELDS`. Per step (``s``): ``step_time_s``, ``step_tip_mm (s, 3)``,
    ``step_contacts``, ``step_native_contacts``, ``step_max_penetration_mm``,
    ``step_min_clearance_mm``, ``step_max_excursion_mm``, ``step_record_offset`` (first record of
    each step; records of step ``i`` are ``step_record_offset[i]:step_record_offset[i + 1]``).

    The steps are selected in chunks of :attr:`CHUNK` (one array operation per field and chunk,
    not per step): the log keeps the records it was given until then, so their arrays must not be
    changed after :meth:`add` (the monitor's never are: each step's arrays are new).
    """

    CHUNK = 64

    def __init__(self):
        self._rec = {f: [] for f in RECORD_FIELDS}
        self._rec_step, self._rec_time = [], []
        self._series = {k: [] for k in ("step_time_s", "step_tip_mm", "step_contacts", "step_native_contacts",
                                        "step_max_penetration_mm", "step_min_clearance_mm", "step_max_excursion_mm",
                                        "step_record_offset")}
        self._pending = []
        self._n = 0

    def add(self, wc: WallContacts) -> None:
        self._pending.append(wc)
        if len(self._pending) >= self.CHUNK:
            self._flush()

    def _flush(self) -> None:
        P, self._pending = self._pending, []
        i = 0
        while i < len(P):           # runs of records with the same number of points (one wire: all)
            j = i + 1
            while j < len(P) and len(P[j]) == len(P[i]):
                j += 1
            try:
                self._select(P[i:j])
            except Exception:
                self._pending = P[i:] + self._pending      # nothing is lost: the records not taken stay
                raise
            i = j

    def _select(self, P) -> None:
        k, p = len(P), len(P[0])
        s = self._series

        def rows(f):        # (k, p, ...) of field f (a third of the time of stacking the arrays)
            v = [getattr(w, f) for w in P]
            return np.concatenate(v).reshape(k, *v[0].shape)

        walled = rows("region") <= REGION_SHEATH                                        # (k, p)
        clear = rows("clearance_mm")
        ncount = rows("native_count")
        margin = np.array([w.margin_mm for w in P], np.float64)[:, None]
        touch = walled & ((clear < margin) | (ncount > 0))                              # wc.touching
        counts = touch.sum(axis=1).astype(np.int64)
        s["step_record_offset"].append(self._n + np.cumsum(counts) - counts)
        times = np.array([w.time_s for w in P], np.float64)
        s["step_time_s"].append(times)
        s["step_tip_mm"].append(np.array([w.position_mm[-1] for w in P], np.float64).reshape(k, 3))
        s["step_contacts"].append(counts)
        s["step_native_contacts"].append(ncount.sum(axis=1).astype(np.int64))
        if p:
            s["step_max_penetration_mm"].append(rows("penetration_mm").max(axis=1))
            # (fmin / fmax skip NaN like nanmin / nanmax, at a fraction of their overhead)
            s["step_min_clearance_mm"].append(np.fmin.reduce(np.where(walled, clear, np.nan), axis=1))
            dist = rows("distance_mm")
            ex = np.fmax.reduce(np.where(walled, dist, np.nan), axis=1)
            ex[~walled.any(axis=1)] = -np.inf
            s["step_max_excursion_mm"].append(ex)
        else:
            s["step_max_penetration_mm"].append(np.zeros(k))
            s["step_min_clearance_mm"].append(np.full(k, np.nan))
            s["step_max_excursion_mm"].append(np.full(k, -np.inf))
        total = int(counts.sum())
        if total:
            for f in RECORD_FIELDS:
                self._rec[f].append((clear if f == "clearance_mm" else rows(f))[touch])
            self._rec_step.append(np.repeat(np.array([w.step for w in P], np.int64), counts))
            self._rec_time.append(np.repeat(times, counts))
        self._n += total

    @property
    def records(self) -> int:
        self._flush()
        return self._n

    def arrays(self) -> dict:
        self._flush()
        out = {}
        shapes = {"position_mm": (0, 3), "normal": (0, 3), "native_force_n": (0, 3), "applied_force_n": (0, 3)}
        dtypes = {"point": np.int64, "branch": np.int64, "segment": np.int64, "status": np.int32, "region": np.int8,
                  "native_count": np.int32}
        for f in RECORD_FIELDS:
            v = self._rec[f]
            out[f] = np.concatenate(v) if v else np.zeros(shapes.get(f, (0,)), dtypes.get(f, np.float64))
        out["step"] = np.concatenate(self._rec_step) if self._rec_step else np.zeros(0, np.int64)
        out["time_s"] = np.concatenate(self._rec_time) if self._rec_time else np.zeros(0)
        for k, v in self._series.items():
            if k == "step_tip_mm":
                out[k] = np.concatenate(v).reshape(-1, 3) if v else np.zeros((0, 3))
            elif k in ("step_contacts", "step_native_contacts", "step_record_offset"):
                out[k] = np.concatenate(v).astype(np.int64) if v else np.zeros(0, np.int64)
            else:
                out[k] = np.concatenate(v).astype(np.float64) if v else np.zeros(0)
        out["step_record_offset"] = np.append(out["step_record_offset"], self._n)
        return out

    def penetration_stats(self, region: int | None = REGION_VESSEL) -> tuple[float, float]:
        """(max, 95th percentile) of the penetration over the contact records of ``region``
        (``REGION_VESSEL`` by default: the vessel wall, not the sheath; None: all), mm; 0 if none."""
        self._flush()
        if not self._rec["penetration_mm"]:
            return 0.0, 0.0
        p = np.concatenate(self._rec["penetration_mm"])
        if region is not None:
            p = p[np.concatenate(self._rec["region"]) == region]
        if not len(p):
            return 0.0, 0.0
        return float(p.max()), float(np.percentile(p, 95))
