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
def near_ends_kernel(
    pos_mm: wp.array(dtype=wp.vec3d),            # this wire's points, mm
    n_points: int,
    end_p: wp.array(dtype=wp.vec3d),
    end_r: wp.array(dtype=wp.float64),
    n_ends: int,
    radius: wp.float64,
    # Out: the ends whose ball (end radius + wire radius) meets the wire's bounding box
    end_idx: wp.array(dtype=wp.int32),
    n_on: wp.array(dtype=wp.int32),
):
    lo = pos_mm[0]
    hi = pos_mm[0]
    for i in range(1, n_points):
        lo = wp.min(lo, pos_mm[i])
        hi = wp.max(hi, pos_mm[i])
    k = int(0)
    for e in range(n_ends):
        c = end_p[e]
        gap = wp.max(wp.max(lo - c, c - hi), wp.vec3d())
        reach = end_r[e] + radius
        if wp.dot(gap, gap) <= reach * reach:
            end_idx[k] = e
            k += 1
    n_on[0] = k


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


# ----------------------------------------------------------------------------- query-mode response
# One thread does the whole implicit penalty solve of a step (CollisionMonitor._penalty, whose
# docstring has the equations): a few candidates, a few hundred dofs, so the work is a handful of
# small dense solves and what the single kernel saves is the Python around them. M_hat = U U^T,
# U upper triangular in MuJoCo's dof order (parents first): a point's Jacobian row is zero past the
# last dof that moves it (``top``), and so is its solve with U. For a chain (the wire alone: every
# point is moved by the dofs 0..top, ``prefix``) point velocities and generalised forces are prefix /
# suffix sums over the dofs; otherwise they go dof by dof through the masks.
#
# The chain's factor is semiseparable. With the composite inertias ``Ic`` of MuJoCo's ``crb`` and
# the motion axes ``S = cdof`` (com-based), ``M[k, j] = (Ic_k S_k) . S_j`` for ``j < k``. MuJoCo's
# factorisation ``M_hat = L^T D L`` (from the tip) then has ``L[k, j] = alpha_k . S_j`` with 6-vectors
#     a_k = Ic_k S_k - W_k S_k,  alpha_k = a_k / D_k,  W_(k-1) = W_k + a_k a_k^T / D_k   (W_(nv-1) = 0)
# (the articulated-body recursion), so a solve with ``U = L^T D^1/2`` carries one 6-vector from row to
# row: 18 multiply-adds a row instead of a dot product over the row (``chain_factor_kernel`` makes
# alpha once per calibration; the monitor checks it once against MuJoCo's own factor).


@wp.func
def _inert_mul(crb: wp.array2d(dtype=wp.float64), b: int, s: wp.spatial_vectord) -> wp.spatial_vectord:
    # the body's com-based spatial inertia (MuJoCo's 10-number layout: the rotational inertia's
    # xx yy zz xy xz yz, mass * com offset, mass) times the motion s = (angular; linear)
    w = wp.vec3d(s[0], s[1], s[2])
    v = wp.vec3d(s[3], s[4], s[5])
    mc = wp.vec3d(crb[b, 6], crb[b, 7], crb[b, 8])
    ang = wp.vec3d(crb[b, 0] * w[0] + crb[b, 3] * w[1] + crb[b, 4] * w[2],
                   crb[b, 3] * w[0] + crb[b, 1] * w[1] + crb[b, 5] * w[2],
                   crb[b, 4] * w[0] + crb[b, 5] * w[1] + crb[b, 2] * w[2]) + wp.cross(mc, v)
    lin = crb[b, 9] * v - wp.cross(mc, w)
    return wp.spatial_vectord(ang[0], ang[1], ang[2], lin[0], lin[1], lin[2])


@wp.kernel
def chain_factor_kernel(
    # In: the calibration's composite inertias (data.crb) and motion axes (data.cdof), zero-copy views
    # of the scratch MjData; each dof's body; the armature of M_hat (the model's plus h D + h^2 K)
    crb: wp.array2d(dtype=wp.float64),
    cdof: wp.array2d(dtype=wp.float64),
    dof_body: wp.array(dtype=wp.int32),
    arm: wp.array(dtype=wp.float64),
    nv: int,
    # Out: the generators of L (L[k, j] = alpha[k] . S[j], j < k), S, D^1/2
    alpha: wp.array(dtype=wp.spatial_vectord),
    S: wp.array(dtype=wp.spatial_vectord),
    sd: wp.array(dtype=wp.float64),
):
    W = wp.spatial_matrixd()
    for kk in range(nv):
        k = nv - 1 - kk
        s = wp.spatial_vectord(cdof[k, 0], cdof[k, 1], cdof[k, 2], cdof[k, 3], cdof[k, 4], cdof[k, 5])
        u = _inert_mul(crb, dof_body[k], s)
        Ws = W * s
        dk = wp.dot(s, u) + arm[k] - wp.dot(s, Ws)      # M_hat[k, k] less what the dofs past k took
        a = u - Ws
        alpha[k] = a / dk
        S[k] = s
        sd[k] = wp.sqrt(dk)
        W = W + wp.outer(a, a) / dk


@wp.kernel
def chain_solve_kernel(
    alpha: wp.array(dtype=wp.spatial_vectord),
    S: wp.array(dtype=wp.spatial_vectord),
    sd: wp.array(dtype=wp.float64),
    y: wp.array(dtype=wp.float64),
    nv: int,
    x: wp.array(dtype=wp.float64),
):
    # x = M_hat^-1 y with the chain's factor (CollisionMonitor._solve)
    _solve_m_chain(alpha, S, sd, y, nv, x)


@wp.func
def _half_chain(alpha: wp.array(dtype=wp.spatial_vectord), S: wp.array(dtype=wp.spatial_vectord),
                sd: wp.array(dtype=wp.float64), y: wp.array2d(dtype=wp.float64), row: int, top: int,
                x: wp.array2d(dtype=wp.float64)):
    # x[row, :top+1] = U^-1 y[row, :top+1] for the chain's U = L^T D^1/2: z_i = y_i - S_i . sum_(k>i) alpha_k z_k
    A = wp.spatial_vectord()
    for ii in range(top + 1):
        i = top - ii
        zi = y[row, i] - wp.dot(S[i], A)
        A = A + zi * alpha[i]
        x[row, i] = zi / sd[i]


@wp.func
def _solve_m_chain(alpha: wp.array(dtype=wp.spatial_vectord), S: wp.array(dtype=wp.spatial_vectord),
                   sd: wp.array(dtype=wp.float64), y: wp.array(dtype=wp.float64), nv: int,
                   x: wp.array(dtype=wp.float64)):
    # x = M_hat^-1 y: t = U^-1 y as in _half_chain, then U^T x = t: x_k = t_k / sd_k - alpha_k . sum_(j<k) S_j x_j
    A = wp.spatial_vectord()
    for ii in range(nv):
        i = nv - 1 - ii
        zi = y[i] - wp.dot(S[i], A)
        A = A + zi * alpha[i]
        x[i] = zi / sd[i]
    B = wp.spatial_vectord()
    for k in range(nv):
        xk = x[k] / sd[k] - wp.dot(alpha[k], B)
        B = B + xk * S[k]
        x[k] = xk


@wp.func
def _dot_rr(A: wp.array2d(dtype=wp.float64), ra: int, B: wp.array2d(dtype=wp.float64), rb: int, j0: int,
            j1: int) -> wp.float64:
    # sum_j A[ra, j] B[rb, j] over j0 <= j < j1, four partial sums (the loop-carried dependency of one
    # sum held these solves to a third of the core's rate)
    s0 = wp.float64(0.0)
    s1 = wp.float64(0.0)
    s2 = wp.float64(0.0)
    s3 = wp.float64(0.0)
    j = j0
    while j + 4 <= j1:
        s0 += A[ra, j] * B[rb, j]
        s1 += A[ra, j + 1] * B[rb, j + 1]
        s2 += A[ra, j + 2] * B[rb, j + 2]
        s3 += A[ra, j + 3] * B[rb, j + 3]
        j += 4
    while j < j1:
        s0 += A[ra, j] * B[rb, j]
        j += 1
    return (s0 + s1) + (s2 + s3)


@wp.func
def _solve_u(U: wp.array2d(dtype=wp.float64), y: wp.array2d(dtype=wp.float64), row: int, top: int,
             x: wp.array2d(dtype=wp.float64)):
    # x[row, :top+1] = U^-1 y[row, :top+1] (back substitution; the entries past top are zero)
    for ii in range(top + 1):
        i = top - ii
        x[row, i] = (y[row, i] - _dot_rr(U, i, x, row, i + 1, top + 1)) / U[i, i]


@wp.func
def _solve_m(U: wp.array2d(dtype=wp.float64), Ut: wp.array2d(dtype=wp.float64), y: wp.array(dtype=wp.float64),
             nv: int, z: wp.array2d(dtype=wp.float64), xw: wp.array2d(dtype=wp.float64),
             x: wp.array(dtype=wp.float64)):
    # x = M_hat^-1 y = U^-T U^-1 y (z, xw: (1, nv) scratch rows; Ut = U^T, so both passes read rows)
    for ii in range(nv):
        i = nv - 1 - ii
        z[0, i] = (y[i] - _dot_rr(U, i, z, 0, i + 1, nv)) / U[i, i]
    for i in range(nv):
        xw[0, i] = (z[0, i] - _dot_rr(Ut, i, xw, 0, 0, i)) / U[i, i]
        x[i] = xw[0, i]


@wp.func
def _solve_any(semi: int, U: wp.array2d(dtype=wp.float64), Ut: wp.array2d(dtype=wp.float64),
               alpha: wp.array(dtype=wp.spatial_vectord), S: wp.array(dtype=wp.spatial_vectord),
               sd: wp.array(dtype=wp.float64), y: wp.array(dtype=wp.float64), nv: int,
               z: wp.array2d(dtype=wp.float64), xw: wp.array2d(dtype=wp.float64), x: wp.array(dtype=wp.float64)):
    if semi != 0:
        _solve_m_chain(alpha, S, sd, y, nv, x)
    else:
        _solve_m(U, Ut, y, nv, z, xw, x)


@wp.func
def _nnls(S: wp.array2d(dtype=wp.float64), b: wp.array(dtype=wp.float64), na: int, scale: wp.float64,
          act: wp.array(dtype=wp.int32), sel: wp.array(dtype=wp.int32), C: wp.array2d(dtype=wp.float64),
          xs: wp.array(dtype=wp.float64), x: wp.array(dtype=wp.float64)) -> int:
    # x >= 0 with S x = b where x > 0 and S x >= b where x = 0: the active set of
    # harness._nonneg_cholsolve (started from act); 0 when settled, 1 when not after 2 na + 4 solves
    for it in range(2 * na + 4):
        ns = int(0)
        for i in range(na):
            x[i] = wp.float64(0.0)
            if act[i] != 0:
                sel[ns] = i
                ns += 1
        if ns > 0:
            for p in range(ns):                      # Cholesky of S[sel, sel] (lower, in C)
                for q in range(p + 1):
                    s = S[sel[p], sel[q]]
                    for t in range(q):
                        s -= C[p, t] * C[q, t]
                    if p == q:
                        C[p, p] = wp.sqrt(wp.max(s, wp.float64(1e-300)))
                    else:
                        C[p, q] = s / C[q, q]
            for p in range(ns):
                s = b[sel[p]]
                for t in range(p):
                    s -= C[p, t] * xs[t]
                xs[p] = s / C[p, p]
            for pp in range(ns):
                p = ns - 1 - pp
                s = xs[p]
                for t in range(p + 1, ns):
                    s -= C[t, p] * xs[t]
                xs[p] = s / C[p, p]
            nbad = int(0)
            for p in range(ns):
                if xs[p] < -scale:
                    act[sel[p]] = 0
                    nbad += 1
            if nbad > 0:
                continue
            for p in range(ns):
                x[sel[p]] = wp.max(xs[p], wp.float64(0.0))
            if ns == na:
                return 0
        kbest = int(-1)
        rbest = wp.float64(0.0)
        for i in range(na):
            if act[i] == 0:
                r = -b[i]
                for j in range(na):
                    r += S[i, j] * x[j]
                if kbest < 0 or r < rbest:
                    kbest = i
                    rbest = r
        if kbest < 0 or rbest >= -scale:
            return 0
        act[kbest] = 1
    return 1


@wp.func
def _point_vel(cdof: wp.array2d(dtype=wp.float64), mask: wp.array2d(dtype=wp.float64), pidx: int, top: int,
               q: wp.array(dtype=wp.float64), r: wp.vec3d) -> wp.vec3d:
    # J q for the point pidx at offset r from its tree's com
    w = wp.vec3d()
    l = wp.vec3d()
    for v in range(top + 1):
        c = mask[pidx, v] * q[v]
        w += c * wp.vec3d(cdof[v, 0], cdof[v, 1], cdof[v, 2])
        l += c * wp.vec3d(cdof[v, 3], cdof[v, 4], cdof[v, 5])
    return l + wp.cross(w, r)


@wp.func
def _jt(cdof: wp.array2d(dtype=wp.float64), mask: wp.array2d(dtype=wp.float64), cand: wp.array(dtype=wp.int32),
        top: wp.array(dtype=wp.int32), R: wp.array(dtype=wp.vec3d), Fv: wp.array(dtype=wp.vec3d), na: int, nv: int,
        out: wp.array(dtype=wp.float64)):
    # out = J^T F over the candidates (generalised force of the point forces)
    for v in range(nv):
        out[v] = wp.float64(0.0)
    for i in range(na):
        Fi = Fv[i]
        tq = wp.cross(R[i], Fi)
        p = cand[i]
        for v in range(top[i] + 1):
            out[v] += mask[p, v] * (Fi[0] * cdof[v, 3] + Fi[1] * cdof[v, 4] + Fi[2] * cdof[v, 5]
                                    + tq[0] * cdof[v, 0] + tq[1] * cdof[v, 1] + tq[2] * cdof[v, 2])


@wp.func
def _prefix_sums(cdof: wp.array2d(dtype=wp.float64), q: wp.array(dtype=wp.float64), nv: int,
                 PW: wp.array(dtype=wp.vec3d), PL: wp.array(dtype=wp.vec3d)):
    # PW[v], PL[v] = sum over u <= v of q[u] (angular, linear) cdof[u]: a point moved by the dofs
    # 0..t (a chain) moves at PL[t] + PW[t] x r for joint velocities q
    w = wp.vec3d()
    l = wp.vec3d()
    for v in range(nv):
        w += q[v] * wp.vec3d(cdof[v, 0], cdof[v, 1], cdof[v, 2])
        l += q[v] * wp.vec3d(cdof[v, 3], cdof[v, 4], cdof[v, 5])
        PW[v] = w
        PL[v] = l


@wp.func
def _vel(prefix: int, cdof: wp.array2d(dtype=wp.float64), mask: wp.array2d(dtype=wp.float64), pidx: int, top: int,
         q: wp.array(dtype=wp.float64), PW: wp.array(dtype=wp.vec3d), PL: wp.array(dtype=wp.vec3d),
         r: wp.vec3d) -> wp.vec3d:
    # J q of the point: from the prefix sums (chain: the point's dofs are 0..top) or dof by dof
    if prefix != 0:
        if top < 0:
            return wp.vec3d()
        return PL[top] + wp.cross(PW[top], r)
    return _point_vel(cdof, mask, pidx, top, q, r)


@wp.func
def _jt_any(prefix: int, cdof: wp.array2d(dtype=wp.float64), mask: wp.array2d(dtype=wp.float64),
            cand: wp.array(dtype=wp.int32), top: wp.array(dtype=wp.int32), R: wp.array(dtype=wp.vec3d),
            Fv: wp.array(dtype=wp.vec3d), na: int, nv: int, SF: wp.array(dtype=wp.vec3d),
            ST: wp.array(dtype=wp.vec3d), out: wp.array(dtype=wp.float64)):
    # out = J^T F; for a chain, dof v feels the forces (and their moments) of the points with top >= v:
    # sums over the points bucketed by top, accumulated from the tip
    if prefix == 0:
        _jt(cdof, mask, cand, top, R, Fv, na, nv, out)
        return
    for v in range(nv):
        SF[v] = wp.vec3d()
        ST[v] = wp.vec3d()
    for i in range(na):
        t = top[i]
        if t >= 0:
            SF[t] = SF[t] + Fv[i]
            ST[t] = ST[t] + wp.cross(R[i], Fv[i])
    aF = wp.vec3d()
    aT = wp.vec3d()
    for vv in range(nv):
        v = nv - 1 - vv
        aF += SF[v]
        aT += ST[v]
        out[v] = (aF[0] * cdof[v, 3] + aF[1] * cdof[v, 4] + aF[2] * cdof[v, 5]
                  + aT[0] * cdof[v, 0] + aT[1] * cdof[v, 1] + aT[2] * cdof[v, 2])


@wp.kernel
def penalty_kernel(
    # In: this solve's candidates (first n_cand[0] slots): point ids, outward normals, penetration (m),
    # pushed in the last step or inside the wall now (the active set's start)
    n_cand: wp.array(dtype=wp.int32),
    cand: wp.array(dtype=wp.int32),
    cn: wp.array(dtype=wp.vec3d),
    cp: wp.array(dtype=wp.float64),
    cstart: wp.array(dtype=wp.int32),
    # In: the points (mm), their trees' com (zero-copy data.subtree_com), MuJoCo's motion axes
    # (zero-copy data.cdof), the dofs that move each point, the last of them
    pos_mm: wp.array(dtype=wp.vec3d),
    subtree_com: wp.array(dtype=wp.vec3d),
    point_root: wp.array(dtype=wp.int32),
    cdof: wp.array2d(dtype=wp.float64),
    mask: wp.array2d(dtype=wp.float64),
    point_top: wp.array(dtype=wp.int32),
    prefix: int,                                 # 1: every point's dofs are 0..top (a chain)
    # In: M_hat = U U^T (refreshed at each calibration), this step's free joint velocities
    U: wp.array2d(dtype=wp.float64),
    Ut: wp.array2d(dtype=wp.float64),
    # or, for a chain whose factor passed the monitor's check (chain[0] = 1), its generators
    chain: wp.array(dtype=wp.int32),
    alpha: wp.array(dtype=wp.spatial_vectord),
    Sc: wp.array(dtype=wp.spatial_vectord),
    sd: wp.array(dtype=wp.float64),
    vfree: wp.array(dtype=wp.float64),
    nv: int,
    h: wp.float64,
    k: wp.float64,
    zeta: wp.float64,
    mu: wp.float64,
    normal_pass: int,
    tol: wp.float64,
    # scratch
    JN: wp.array2d(dtype=wp.float64),
    Y: wp.array2d(dtype=wp.float64),
    S: wp.array2d(dtype=wp.float64),
    C: wp.array2d(dtype=wp.float64),
    R: wp.array(dtype=wp.vec3d),
    V: wp.array(dtype=wp.vec3d),
    top: wp.array(dtype=wp.int32),
    g: wp.array(dtype=wp.float64),
    rhs0: wp.array(dtype=wp.float64),
    rhs: wp.array(dtype=wp.float64),
    f: wp.array(dtype=wp.float64),
    xs: wp.array(dtype=wp.float64),
    act: wp.array(dtype=wp.int32),
    sel: wp.array(dtype=wp.int32),
    tv: wp.array(dtype=wp.float64),
    tz: wp.array2d(dtype=wp.float64),
    tx: wp.array2d(dtype=wp.float64),
    dv: wp.array(dtype=wp.float64),
    PW: wp.array(dtype=wp.vec3d),
    PL: wp.array(dtype=wp.vec3d),
    SF: wp.array(dtype=wp.vec3d),
    ST: wp.array(dtype=wp.vec3d),
    Fn: wp.array(dtype=wp.vec3d),
    # Out: point forces (N) of the candidates, their generalised force J^T F, status (0 solved,
    # 1 / 2 the first / second active-set solve did not settle: the caller falls back)
    F: wp.array(dtype=wp.vec3d),
    qmine: wp.array(dtype=wp.float64),
    status: wp.array(dtype=wp.int32),
):
    na = n_cand[0]
    semi = chain[0]
    status[0] = 0
    zero = wp.float64(0.0)
    if prefix != 0:
        _prefix_sums(cdof, vfree, nv, PW, PL)
    # normal rows of the Jacobians and the points' free velocities
    for i in range(na):
        p = cand[i]
        r = pos_mm[p] * wp.float64(0.001) - subtree_com[point_root[p]]
        R[i] = r
        n = cn[i]
        rn = wp.cross(r, n)
        tp = point_top[p]
        top[i] = tp
        for v in range(tp + 1):       # (entries past top are never read)
            JN[i, v] = mask[p, v] * (n[0] * cdof[v, 3] + n[1] * cdof[v, 4] + n[2] * cdof[v, 5]
                                     + rn[0] * cdof[v, 0] + rn[1] * cdof[v, 1] + rn[2] * cdof[v, 2])
        V[i] = _vel(prefix, cdof, mask, p, tp, vfree, PW, PL, r)
        if semi != 0:
            _half_chain(alpha, Sc, sd, JN, i, tp, Y)
        else:
            _solve_u(U, JN, i, tp, Y)
    # G = Y Y^T (rows of Y past top are zero); S = h G + diag(1 / w)
    bmax = wp.float64(1.0)
    for i in range(na):
        for j in range(i + 1):
            s = _dot_rr(Y, i, Y, j, 0, wp.min(top[i], top[j]) + 1)
            S[i, j] = h * s
            S[j, i] = h * s
        gi = wp.max(S[i, i] / h, wp.float64(1e-300))
        g[i] = gi
        w = wp.float64(2.0) * zeta * wp.sqrt(k / gi) + h * k
        S[i, i] += wp.float64(1.0) / w
        rhs0[i] = k * cp[i] / w + wp.dot(V[i], cn[i])
        bmax = wp.max(bmax, wp.abs(rhs0[i]))
        act[i] = 0
        if cstart[i] != 0 or cp[i] > zero:
            act[i] = 1
    scale = tol * bmax
    if _nnls(S, rhs0, na, scale, act, sel, C, xs, f) != 0:
        status[0] = 1
        return
    anyf = int(0)
    for i in range(na):
        F[i] = wp.vec3d()
        if f[i] > zero:
            anyf = 1
    if mu > zero and anyf != 0:
        # velocity change of the normal response: h M_hat^-1 J^T (-f n)
        for i in range(na):
            Fn[i] = -h * f[i] * cn[i]
        _jt_any(prefix, cdof, mask, cand, top, R, Fn, na, nv, SF, ST, tv)
        _solve_any(semi, U, Ut, alpha, Sc, sd, tv, nv, tz, tx, dv)
        if prefix != 0:
            _prefix_sums(cdof, dv, nv, PW, PL)
        for i in range(na):
            n = cn[i]
            vn = V[i] + _vel(prefix, cdof, mask, cand[i], top[i], dv, PW, PL, R[i])
            vt = vn - wp.dot(vn, n) * n
            sl = wp.length(vt)
            t = vt / wp.max(sl, wp.float64(1e-300))
            ft = wp.min(mu * f[i], sl / (h * g[i]))
            F[i] = -ft * t
        if normal_pass != 0:
            # the normal forces again, with the friction's effect on the normal speeds
            _jt_any(prefix, cdof, mask, cand, top, R, F, na, nv, SF, ST, tv)
            _solve_any(semi, U, Ut, alpha, Sc, sd, tv, nv, tz, tx, dv)
            if prefix != 0:
                _prefix_sums(cdof, dv, nv, PW, PL)
            bmax2 = wp.float64(1.0)
            for i in range(na):
                s = rhs0[i] + h * wp.dot(cn[i], _vel(prefix, cdof, mask, cand[i], top[i], dv, PW, PL, R[i]))
                rhs[i] = s
                bmax2 = wp.max(bmax2, wp.abs(s))
            if _nnls(S, rhs, na, tol * bmax2, act, sel, C, xs, f) != 0:
                status[0] = 2
                return
            for i in range(na):
                fl = wp.length(F[i])
                F[i] = F[i] * wp.min(wp.float64(1.0), mu * f[i] / wp.max(fl, wp.float64(1e-300)))
    for i in range(na):
        F[i] = F[i] - f[i] * cn[i]
    _jt_any(prefix, cdof, mask, cand, top, R, F, na, nv, SF, ST, qmine)
