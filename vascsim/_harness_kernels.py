"""Warp kernels of the guidewire monitor's per-step work (launched by :mod:`vascsim.harness`).

Only ``@wp.kernel`` / ``@wp.func`` live here; :class:`vascsim.harness.CollisionMonitor` owns the
arrays (zero-copy views of MuJoCo's ``MjData`` buffers and of the query's staging arrays) and the
meaning of every argument. Lengths are millimetres, MuJoCo's poses metres (float64).
"""

import warp as wp

REGION_VESSEL = wp.constant(0)
REGION_SHEATH = wp.constant(1)
REGION_BEYOND_END = wp.constant(2)
REGION_OUTSIDE = wp.constant(3)


@wp.kernel
def wire_points_kernel(
    # In: MuJoCo's geom poses (zero-copy views of data.geom_xpos / data.geom_xmat), metres
    geom_xpos: wp.array(dtype=wp.vec3d),
    geom_xmat: wp.array(dtype=wp.mat33d),
    point_geom: wp.array(dtype=wp.int32),       # capsule geom of each wire point
    point_u: wp.array(dtype=wp.float64),        # offset along the capsule's z axis, m
    lo: int,                                    # first slot of this wire in the query's points
    # Out:
    query_points: wp.array(dtype=wp.vec3),      # mm, float32 (the query's input)
    pos_mm: wp.array(dtype=wp.vec3d),           # mm, float64
):
    i = wp.tid()
    g = point_geom[i]
    R = geom_xmat[g]
    z = wp.vec3d(R[0, 2], R[1, 2], R[2, 2])
    p = (geom_xpos[g] + point_u[i] * z) * wp.float64(1000.0)
    pos_mm[i] = p
    query_points[lo + i] = wp.vec3(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2]))


@wp.kernel
def classify_kernel(
    # In: this step's points and the query's answers (slots lo .. lo + n)
    pos_mm: wp.array(dtype=wp.vec3d),
    q_distance: wp.array(dtype=wp.float32),
    q_normal: wp.array(dtype=wp.vec3),
    q_branch: wp.array(dtype=wp.int32),
    q_segment: wp.array(dtype=wp.int32),
    q_arclength: wp.array(dtype=wp.float32),
    q_status: wp.array(dtype=wp.int32),
    lo: int,
    # In: the introducer sheath (a cylinder behind the inlet plane), has_inlet 0/1
    has_inlet: int,
    inlet_point: wp.vec3d,
    inlet_tangent: wp.vec3d,
    inlet_radius: wp.float64,
    inlet_offset: wp.float64,
    inlet_back: wp.float64,                      # axial position of the sheath's back end (<= 0), mm
    # In: open vessel ends (plane point, outward unit normal, radius, plane offset)
    end_p: wp.array(dtype=wp.vec3d),
    end_t: wp.array(dtype=wp.vec3d),
    end_r: wp.array(dtype=wp.float64),
    end_off: wp.array(dtype=wp.float64),
    end_idx: wp.array(dtype=wp.int32),           # the ends near the wire this step (first n_on[0])
    n_on: wp.array(dtype=wp.int32),
    # In: wire radius (mm); the candidate rule of the query-mode response
    radius: wp.float64,
    # the body velocities of this step's free joint velocities (zero-copy views of data.cvel and
    # data.subtree_com while the monitor has them swapped in; angular, linear at the tree's com; m/s)
    cvel: wp.array2d(dtype=wp.float64),
    subtree_com: wp.array(dtype=wp.vec3d),
    point_body: wp.array(dtype=wp.int32),
    point_root: wp.array(dtype=wp.int32),
    has_vel: wp.array(dtype=wp.int32),           # [1: cvel holds this step's free velocities, 0: none]
    reach_s: wp.float64,                         # reach factor * h, s: how far a point can move in a step
    h_s: wp.float64,                             # the step, s
    fast_mm: wp.float64,                         # a free motion longer than this within the step is "fast"
    near_mm: wp.float64,                         # activation margin (surface gap), mm
    active: wp.array(dtype=wp.int32),            # pushed in the last step
    # Out (per point of this wire)
    dist: wp.array(dtype=wp.float64),
    normal: wp.array(dtype=wp.vec3d),
    branch: wp.array(dtype=wp.int64),
    segment: wp.array(dtype=wp.int64),
    arcl: wp.array(dtype=wp.float64),
    status: wp.array(dtype=wp.int32),
    region: wp.array(dtype=wp.int8),
    clearance: wp.array(dtype=wp.float64),
    pen: wp.array(dtype=wp.float64),
    flags: wp.array(dtype=wp.int32),             # bit 0 walled, 1 finite, 2 candidate, 3 escaped, 4 fast
):
    i = wp.tid()
    P = pos_mm[i]
    d = wp.float64(q_distance[lo + i])
    qn = q_normal[lo + i]
    nrm = wp.vec3d(wp.float64(qn[0]), wp.float64(qn[1]), wp.float64(qn[2]))
    br = wp.int64(q_branch[lo + i])
    sg = wp.int64(q_segment[lo + i])
    al = wp.float64(q_arclength[lo + i])
    stt = q_status[lo + i]
    reg = int(REGION_VESSEL)
    if has_inlet != 0:
        a = wp.dot(P, inlet_tangent) - inlet_offset
        if a < wp.float64(0.0):
            radial = P - inlet_point - a * inlet_tangent
            rho = wp.length(radial)
            dc = rho - inlet_radius
            # the wire between the driver and the sheath, outside the patient (no wall): this point
            # and every point before it (toward the driver) behind the sheath's back end, and this
            # one not inside the vessel (a vessel may run behind the inlet plane)
            behind = a < inlet_back and not (d <= wp.float64(0.0))
            j = int(0)
            while behind and j < i:
                if wp.dot(pos_mm[j], inlet_tangent) - inlet_offset >= inlet_back:
                    behind = False
                j += 1
            # outside: reported without a wall (no penetration, no escape), but the query mode's
            # response still guides it along the sheath's cylinder, as a sheath reaching to the
            # driver. Else, behind the inlet plane the lumen is the union of the sheath and the
            # vessel: a point still inside the vessel's own lumen there (where the vessel is wider
            # than the sheath, or leaves the inlet at an angle) is in the vessel, not the sheath
            if behind:
                reg = REGION_OUTSIDE
            elif not (d <= dc):
                reg = REGION_SHEATH
            if reg != REGION_VESSEL:
                d = dc
                nrm = radial / wp.max(rho, wp.float64(1e-12))
                br = wp.int64(-1)
                sg = wp.int64(-1)
                al = wp.float64(wp.nan)
                stt = -1
    if reg == REGION_VESSEL:
        for k in range(n_on[0]):
            e = end_idx[k]
            t = end_t[e]
            ax = wp.dot(P, t) - end_off[e]
            if ax > wp.float64(0.0):
                rr = P - end_p[e] - ax * t
                lim = end_r[e] + radius
                if wp.dot(rr, rr) <= lim * lim:
                    reg = REGION_BEYOND_END
                    break
    cl = -d - radius
    walled = reg == REGION_VESSEL or reg == REGION_SHEATH
    finite = wp.isfinite(d) and wp.isfinite(nrm[0]) and wp.isfinite(nrm[1]) and wp.isfinite(nrm[2])
    pe = wp.float64(0.0)
    if walled and finite:
        pe = wp.max(wp.float64(0.0), -cl)
    # how far a point closes its gap within the step (its free velocity's normal part; sliding along a
    # curved wall closes it by (h v)^2 / 2R only, which matters for fast points, candidates anyway:
    # their wall is looked up where their free motion ends)
    reach = wp.float64(0.0)
    fast = False
    if has_vel[0] != 0:
        b = point_body[i]
        w = wp.vec3d(cvel[b, 0], cvel[b, 1], cvel[b, 2])
        v = wp.vec3d(cvel[b, 3], cvel[b, 4], cvel[b, 5]) + wp.cross(w, P * wp.float64(0.001) - subtree_com[point_root[i]])
        v = v * wp.float64(1000.0)
        reach = reach_s * wp.max(wp.dot(v, nrm), wp.float64(0.0))
        fast = h_s * wp.length(v) > fast_mm
    f = int(0)
    if walled:
        f = f | 1
    if finite:
        f = f | 2
    guided = walled or (reg == REGION_OUTSIDE and has_vel[0] != 0)      # has_vel: the query mode's response
    if guided and finite and (cl < near_mm + reach or active[i] != 0 or fast):
        f = f | 4
    if walled and finite and d > radius:
        f = f | 8
    if fast:
        f = f | 16
    dist[i] = d
    normal[i] = nrm
    branch[i] = br
    segment[i] = sg
    arcl[i] = al
    status[i] = stt
    region[i] = wp.int8(reg)
    clearance[i] = cl
    pen[i] = pe
    flags[i] = f
