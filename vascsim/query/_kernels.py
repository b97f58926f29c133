"""Warp kernels for point-to-vessel distance queries (launched by :mod:`vascsim.query`).

(Why one long module: Warp builds and caches one native module per Python module, with every
``@wp.func`` it calls; the four query kernels share the round-cone, crease and pseudo-normal
functions, so kept together they compile once, in about 20 s on a 2-core CPU.)

Only ``@wp.func`` / ``@wp.kernel`` live here; :mod:`vascsim.query` owns devices,
arrays and the meaning of every argument. All lengths are in the query's local
frame: millimetres, shifted by the scene origin so float32 keeps its precision.

Round-cone primitive ``j`` is packed in three ``vec4``:

* ``prim_a[j] = (a.x, a.y, a.z, r0)``: centre and radius of the first sphere;
* ``prim_b[j] = (e.x, e.y, e.z, L)``: unit axis and axis length (``L == 0``: a sphere);
* ``prim_c[j] = (r1, sn, cs, 0)``: second radius, ``sn = (r0 - r1) / L``, ``cs = sqrt(1 - sn^2)``;
* ``prim_sphere[j] = (m.x, m.y, m.z, rho)``: a bounding sphere (``sdf_j >= |p - m| - rho``).

Status codes written by the query kernels: ``STATUS_INVALID`` (a coordinate is NaN
or infinite), ``STATUS_EXACT``, ``STATUS_BOUND`` (capsules, inside: the nearest wall
point could not be certified, the value is the conservative min-SDF bound),
``STATUS_FAR`` (a coordinate beyond ``max_coord``).
"""

import warp as wp

STATUS_INVALID = wp.constant(0)
STATUS_EXACT = wp.constant(1)
STATUS_BOUND = wp.constant(2)
STATUS_FAR = wp.constant(3)

# Candidate list kept per point (primitives whose |SDF| is within the search radius).
MAX_CAND = 32
cand_ivec = wp.types.vector(length=MAX_CAND, dtype=wp.int32)
cand_fvec = wp.types.vector(length=MAX_CAND, dtype=wp.float32)
MAX_CAND_C = wp.constant(MAX_CAND)
NEWTON_ITERS = wp.constant(16)
CREASE_BUDGET = wp.constant(48)  # pair solves per point in the general crease search
COVER_TRIES = wp.constant(4)  # creases of the deepest primitive tried first


# ----------------------------------------------------------------------------- argument groups
# The arguments that travel together, one struct each, filled once by :mod:`vascsim.query`
# (the geometry when it is built, the answers per output buffer); a kernel unpacks the members
# it reads into locals of the same names at its top.
@wp.struct
class Frame:
    """Points in: local = p * in_scale - in_shift (mm, origin-shifted); answers out:
    (local + out_shift) * out_scale."""
    in_scale: float
    in_shift: wp.vec3
    out_scale: float
    out_shift: wp.vec3


@wp.struct
class Answers:
    """Per point: signed distance, wall point, outward normal, branch, segment, the primitive
    (capsules) or face (mesh) index, arc length along the branch, status."""
    distance: wp.array(dtype=wp.float32)
    closest: wp.array(dtype=wp.vec3)
    normal: wp.array(dtype=wp.vec3)
    branch: wp.array(dtype=wp.int32)
    segment: wp.array(dtype=wp.int32)
    index: wp.array(dtype=wp.int32)
    arclength: wp.array(dtype=wp.float32)
    status: wp.array(dtype=wp.int32)


@wp.struct
class Capsules:
    """The round-cone primitives (see the module docs) and their BVH."""
    bvh_id: wp.uint64
    prim_a: wp.array(dtype=wp.vec4)
    prim_b: wp.array(dtype=wp.vec4)
    prim_c: wp.array(dtype=wp.vec4)
    prim_sphere: wp.array(dtype=wp.vec4)
    prim_p0: wp.array(dtype=wp.vec3)
    prim_w: wp.array(dtype=wp.vec3)
    prim_s: wp.array(dtype=wp.vec2)
    prim_branch: wp.array(dtype=wp.int32)
    prim_segment: wp.array(dtype=wp.int32)


@wp.struct
class SeedGrid:
    """Cold-start search radius: a coarse grid of upper bounds on the distance to the wall."""
    lo: wp.vec3
    h: float
    dims: wp.vec3i
    seeds: wp.array2d(dtype=wp.int32)
    ub: wp.array(dtype=wp.float32)


@wp.struct
class Surface:
    """The triangulated surface: its Warp mesh, per face its three vertices, the
    pseudo-normals, provenance (branch, round cone) and the round cones' arc-length frames."""
    mesh_id: wp.uint64
    tri_a: wp.array(dtype=wp.vec3)
    tri_b: wp.array(dtype=wp.vec3)
    tri_c: wp.array(dtype=wp.vec3)
    mesh_indices: wp.array(dtype=wp.int32)
    vert_normal: wp.array(dtype=wp.vec3)
    edge_normal: wp.array(dtype=wp.vec3)
    face_branch: wp.array(dtype=wp.int32)
    face_prim: wp.array(dtype=wp.int32)
    prim_p0: wp.array(dtype=wp.vec3)
    prim_w: wp.array(dtype=wp.vec3)
    prim_s: wp.array(dtype=wp.vec2)
    prim_segment: wp.array(dtype=wp.int32)


@wp.struct
class Band:
    """The narrow band: cells of side h from lo in blocks (block_table), each with its range
    of candidates (index, key, gradient) and the bound on what was left out (cell_rest)."""
    lo: wp.vec3
    h: float
    bdims: wp.vec3i
    block_table: wp.array(dtype=wp.int32)
    cell_range: wp.array(dtype=wp.vec2i)
    cell_rest: wp.array(dtype=wp.float32)
    cand_idx: wp.array(dtype=wp.int32)
    cand_key: wp.array(dtype=wp.float32)
    cand_grad: wp.array(dtype=wp.vec3)


@wp.func
def any_perp(e: wp.vec3):
    """A unit vector perpendicular to the unit vector ``e`` (deterministic)."""
    ax = wp.abs(e[0])
    ay = wp.abs(e[1])
    az = wp.abs(e[2])
    t = wp.vec3(1.0, 0.0, 0.0)
    if ay <= ax and ay <= az:
        t = wp.vec3(0.0, 1.0, 0.0)
    elif az <= ax and az <= ay:
        t = wp.vec3(0.0, 0.0, 1.0)
    return wp.normalize(wp.cross(e, t))


@wp.func
def rc_eval(p: wp.vec3, pa: wp.vec4, pb: wp.vec4, pc: wp.vec4):
    """Signed distance of ``p`` to one round cone and its unit gradient (outward normal)."""
    a = wp.vec3(pa[0], pa[1], pa[2])
    r0 = pa[3]
    e = wp.vec3(pb[0], pb[1], pb[2])
    ln = pb[3]
    r1 = pc[0]
    sn = pc[1]
    cs = pc[2]
    d = p - a
    u = wp.dot(d, e)
    rad = d - u * e
    rad = rad - wp.dot(rad, e) * e  # near the axis rounding leaves an axial part; remove it
    v = wp.length(rad)
    tau = u * cs - v * sn
    if ln <= 0.0 or tau <= 0.0:
        dl = wp.length(d)
        n = any_perp(e)
        if dl > 0.0:
            n = d / dl
        return dl - r0, n
    if tau >= ln * cs:
        db = d - ln * e
        dl = wp.length(db)
        n = any_perp(e)
        if dl > 0.0:
            n = db / dl
        return dl - r1, n
    rdir = wp.vec3(0.0)
    if v > 0.0:
        rdir = rad / v
    else:
        rdir = any_perp(e)
    return u * sn + v * cs - r0, sn * e + cs * rdir


@wp.func
def is_finite3(p: wp.vec3):
    return wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])


@wp.func
def rc_sdf(p: wp.vec3, j: int, prim_a: wp.array(dtype=wp.vec4), prim_b: wp.array(dtype=wp.vec4),
           prim_c: wp.array(dtype=wp.vec4)):
    f, n = rc_eval(p, prim_a[j], prim_b[j], prim_c[j])
    return f


@wp.func
def rc_overlap(i: int, j: int, prim_a: wp.array(dtype=wp.vec4), prim_b: wp.array(dtype=wp.vec4),
               prim_c: wp.array(dtype=wp.vec4)):
    """Whether the bounding boxes of primitives ``i`` and ``j`` overlap."""
    ai = prim_a[i]
    bi = prim_b[i]
    ci = prim_c[i]
    aj = prim_a[j]
    bj = prim_b[j]
    cj = prim_c[j]
    pi0 = wp.vec3(ai[0], ai[1], ai[2])
    pi1 = pi0 + bi[3] * wp.vec3(bi[0], bi[1], bi[2])
    pj0 = wp.vec3(aj[0], aj[1], aj[2])
    pj1 = pj0 + bj[3] * wp.vec3(bj[0], bj[1], bj[2])
    ri = wp.max(ai[3], ci[0])
    rj = wp.max(aj[3], cj[0])
    lo_i = wp.min(pi0, pi1) - wp.vec3(ri)
    hi_i = wp.max(pi0, pi1) + wp.vec3(ri)
    lo_j = wp.min(pj0, pj1) - wp.vec3(rj)
    hi_j = wp.max(pj0, pj1) + wp.vec3(rj)
    ok = bool(True)
    for k in range(3):
        if lo_i[k] > hi_j[k] or lo_j[k] > hi_i[k]:
            ok = bool(False)
    return ok


@wp.func
def coverer_bvh(x: wp.vec3, skip_a: int, skip_b: int, skip_c: int, tol: float, bvh_id: wp.uint64,
                prim_a: wp.array(dtype=wp.vec4), prim_b: wp.array(dtype=wp.vec4),
                prim_c: wp.array(dtype=wp.vec4)):
    """A primitive (not a skipped one) that holds ``x`` deeper than ``tol``, or -1."""
    q = wp.bvh_query_aabb(bvh_id, x, x)
    k = int(0)
    hit = int(-1)
    while wp.bvh_query_next(q, k):
        if k != skip_a and k != skip_b and k != skip_c:
            if rc_sdf(x, k, prim_a, prim_b, prim_c) < -tol:
                hit = k
                break
    return hit


@wp.func
def coverer_list(x: wp.vec3, skip_a: int, skip_b: int, skip_c: int, tol: float, cidx: cand_ivec, ncand: int,
                 prim_a: wp.array(dtype=wp.vec4), prim_b: wp.array(dtype=wp.vec4),
                 prim_c: wp.array(dtype=wp.vec4)):
    """As :func:`coverer_bvh`, over the candidate list (complete when it holds every
    primitive within ``|x - p|`` of the query point ``p``)."""
    hit = int(-1)
    for m in range(ncand):
        k = cidx[m]
        if k != skip_a and k != skip_b and k != skip_c:
            if rc_sdf(x, k, prim_a, prim_b, prim_c) < -tol:
                hit = k
                break
    return hit


@wp.func
def coverer(x: wp.vec3, skip_a: int, skip_b: int, skip_c: int, tol: float, use_list: bool, cidx: cand_ivec,
            ncand: int, bvh_id: wp.uint64, prim_a: wp.array(dtype=wp.vec4), prim_b: wp.array(dtype=wp.vec4),
            prim_c: wp.array(dtype=wp.vec4)):
    k = int(-1)
    if use_list:
        k = coverer_list(x, skip_a, skip_b, skip_c, tol, cidx, ncand, prim_a, prim_b, prim_c)
    else:
        k = coverer_bvh(x, skip_a, skip_b, skip_c, tol, bvh_id, prim_a, prim_b, prim_c)
    return k


@wp.func
def covered_bvh(x: wp.vec3, skip_a: int, skip_b: int, tol: float, bvh_id: wp.uint64,
                prim_a: wp.array(dtype=wp.vec4), prim_b: wp.array(dtype=wp.vec4),
                prim_c: wp.array(dtype=wp.vec4)):
    """Whether ``x`` lies deeper than ``tol`` inside a primitive other than ``skip_a``/``skip_b``."""
    return coverer_bvh(x, skip_a, skip_b, -1, tol, bvh_id, prim_a, prim_b, prim_c) >= 0


@wp.func
def crease_project(x0: wp.vec3, i: int, j: int, tol: float, prim_a: wp.array(dtype=wp.vec4),
                   prim_b: wp.array(dtype=wp.vec4), prim_c: wp.array(dtype=wp.vec4)):
    """Onto the crease of ``i`` and ``j`` from ``x0``: minimum-norm Gauss-Newton steps on
    ``f_i = f_j = 0``. Returns ``(ok, x, t)`` with ``t`` the unit tangent of the crease at ``x``."""
    x = x0
    t = wp.vec3(0.0)
    ok = bool(False)
    for it in range(8):
        fi, ni = rc_eval(x, prim_a[i], prim_b[i], prim_c[i])
        fj, nj = rc_eval(x, prim_a[j], prim_b[j], prim_c[j])
        g = wp.dot(ni, nj)
        det = 1.0 - g * g
        if det < 1.0e-10:
            break
        al = (-fi + g * fj) / det
        be = (-fj + g * fi) / det
        dx = al * ni + be * nj
        x = x + dx
        t = wp.normalize(wp.cross(ni, nj))
        if wp.length(dx) <= 0.25 * tol:
            ok = True
            break
    if not ok:
        ok = (wp.abs(rc_sdf(x, i, prim_a, prim_b, prim_c)) <= 8.0 * tol
              and wp.abs(rc_sdf(x, j, prim_a, prim_b, prim_c)) <= 8.0 * tol)
    return ok and is_finite3(x), x, t


@wp.func
def crease_start(p: wp.vec3, i: int, j: int, prim_a: wp.array(dtype=wp.vec4), prim_b: wp.array(dtype=wp.vec4),
                 prim_c: wp.array(dtype=wp.vec4)):
    """Nearest point to ``p`` on the line where the tangent planes of ``i`` and ``j`` at ``p`` meet."""
    fi, ni = rc_eval(p, prim_a[i], prim_b[i], prim_c[i])
    fj, nj = rc_eval(p, prim_a[j], prim_b[j], prim_c[j])
    g = wp.dot(ni, nj)
    det = wp.max(1.0 - g * g, 1.0e-10)
    return p + ((-fi + g * fj) / det) * ni + ((-fj + g * fi) / det) * nj


@wp.func
def crease_point(p: wp.vec3, x0: wp.vec3, i: int, j: int, tol: float, prim_a: wp.array(dtype=wp.vec4),
                 prim_b: wp.array(dtype=wp.vec4), prim_c: wp.array(dtype=wp.vec4)):
    """Nearest point to ``p`` on the curve where the surfaces of ``i`` and ``j`` meet (the
    local minimum of the distance along the curve reached from ``x0``): ``x0`` projected onto
    the curve, then descent along it on ``g(s) = t(s) . (x(s) - p)`` with secant steps where
    ``g`` increases, halved until the distance drops (so maxima are never taken; robust where
    the distance is comparable to the surfaces' radii of curvature). Returns ``(converged, x)``."""
    conv = bool(False)
    ok0, x, t = crease_project(x0, i, j, tol, prim_a, prim_b, prim_c)
    if ok0:
        g = wp.dot(t, x - p)
        d = wp.length(x - p)
        step = -g
        for it in range(NEWTON_ITERS):
            if wp.abs(g) <= tol:
                conv = True
                break
            moved = bool(False)
            xc = x
            tc = t
            for bt in range(6):
                okc, xt, tt = crease_project(x + step * t, i, j, tol, prim_a, prim_b, prim_c)
                if okc and wp.length(xt - p) <= d:
                    moved = True
                    xc = xt
                    tc = tt
                    break
                step = 0.5 * step
            if not moved:
                break
            if wp.dot(tc, t) < 0.0:
                tc = -tc
            gc = wp.dot(tc, xc - p)
            ds = wp.sign(step) * wp.length(xc - x)
            nstep = -gc
            if ds != 0.0:
                slope = (gc - g) / ds
                if slope > 1.0e-3:
                    nstep = -gc / slope
            lim = 4.0 * wp.abs(ds) + tol
            step = wp.clamp(nstep, -lim, lim)
            x = xc
            t = tc
            g = gc
            d = wp.length(xc - p)
        if not conv:
            conv = wp.abs(g) <= 1.0e-4 * d + tol
    return conv, x


@wp.func
def corner_point(p: wp.vec3, x0: wp.vec3, i: int, j: int, k: int, tol: float, prim_a: wp.array(dtype=wp.vec4),
                 prim_b: wp.array(dtype=wp.vec4), prim_c: wp.array(dtype=wp.vec4)):
    """Point where the surfaces of ``i``, ``j`` and ``k`` meet, by Newton from ``x0`` (a point
    of the ``i``/``j`` crease): ``(converged, x)``."""
    x = x0
    for it in range(NEWTON_ITERS):
        fi, ni = rc_eval(x, prim_a[i], prim_b[i], prim_c[i])
        fj, nj = rc_eval(x, prim_a[j], prim_b[j], prim_c[j])
        fk, nk = rc_eval(x, prim_a[k], prim_b[k], prim_c[k])
        jac = wp.mat33(ni[0], ni[1], ni[2], nj[0], nj[1], nj[2], nk[0], nk[1], nk[2])
        det = wp.determinant(jac)
        if wp.abs(det) < 1.0e-6:
            break
        dx = wp.inverse(jac) * wp.vec3(-fi, -fj, -fk)
        x = x + dx
        if wp.length(dx) <= tol:
            break
    ok = is_finite3(x)
    if ok:
        ok = (wp.abs(rc_sdf(x, i, prim_a, prim_b, prim_c)) <= 8.0 * tol
              and wp.abs(rc_sdf(x, j, prim_a, prim_b, prim_c)) <= 8.0 * tol
              and wp.abs(rc_sdf(x, k, prim_a, prim_b, prim_c)) <= 8.0 * tol)
    return ok, x


@wp.func
def crease_candidate(p: wp.vec3, x0: wp.vec3, i: int, j: int, tol: float, complete: bool, r_eff: float, cidx: cand_ivec,
                     ncand: int, bvh_id: wp.uint64, prim_a: wp.array(dtype=wp.vec4),
                     prim_b: wp.array(dtype=wp.vec4), prim_c: wp.array(dtype=wp.vec4)):
    """A wall point of the union on the crease of ``i`` and ``j`` near ``p``: the crease's
    nearest point (searched from ``x0``) if no other primitive covers it, else the corner where the crease enters
    the (first) covering primitive, if that corner is uncovered. Returns ``(ok, x)``."""
    conv, x = crease_point(p, x0, i, j, tol, prim_a, prim_b, prim_c)
    ok = bool(False)
    if conv:
        use_list = complete and wp.length(x - p) <= r_eff
        k = coverer(x, i, j, -1, tol, use_list, cidx, ncand, bvh_id, prim_a, prim_b, prim_c)
        if k < 0:
            ok = True
        else:
            conv2, x2 = corner_point(p, x, i, j, k, tol, prim_a, prim_b, prim_c)
            if conv2:
                use_list2 = complete and wp.length(x2 - p) <= r_eff
                k2 = coverer(x2, i, j, k, tol, use_list2, cidx, ncand, bvh_id, prim_a, prim_b, prim_c)
                if k2 < 0:
                    ok = True
                    x = x2
    return ok, x


@wp.func
def prim_arclength(q: wp.vec3, j: int, prim_p0: wp.array(dtype=wp.vec3), prim_w: wp.array(dtype=wp.vec3),
                   prim_s: wp.array(dtype=wp.vec2)):
    """Arc length along the branch (local units) of the point of primitive j's axis nearest q."""
    t = wp.clamp(wp.dot(q - prim_p0[j], prim_w[j]), 0.0, 1.0)
    s01 = prim_s[j]
    return s01[0] + t * (s01[1] - s01[0])


@wp.func
def write_mesh_answer(tid: int, d: float, c: wp.vec3, n: wp.vec3, fidx: int, out_scale: float, out_shift: wp.vec3,
                      face_branch: wp.array(dtype=wp.int32), face_prim: wp.array(dtype=wp.int32),
                      prim_p0: wp.array(dtype=wp.vec3), prim_w: wp.array(dtype=wp.vec3),
                      prim_s: wp.array(dtype=wp.vec2), prim_segment: wp.array(dtype=wp.int32),
                      distance: wp.array(dtype=wp.float32), closest: wp.array(dtype=wp.vec3),
                      normal: wp.array(dtype=wp.vec3), branch: wp.array(dtype=wp.int32),
                      segment: wp.array(dtype=wp.int32), face: wp.array(dtype=wp.int32),
                      arclength: wp.array(dtype=wp.float32), status: wp.array(dtype=wp.int32)):
    """One exact mesh answer: signed distance d, closest point c (local), normal n, face fidx."""
    distance[tid] = d * out_scale
    closest[tid] = (c + out_shift) * out_scale
    normal[tid] = n
    face[tid] = fidx
    status[tid] = STATUS_EXACT
    branch[tid] = face_branch[fidx]
    j = face_prim[fidx]
    if j >= 0:
        segment[tid] = prim_segment[j]
        arclength[tid] = prim_arclength(c, j, prim_p0, prim_w, prim_s) * out_scale
    else:
        segment[tid] = -1
        arclength[tid] = wp.nan


@wp.func
def nan3():
    return wp.vec3(wp.nan, wp.nan, wp.nan)


@wp.kernel
def capsule_query_kernel(
    geometry: Capsules,
    grid: SeedGrid,
    # In: points (visited in the order ``order`` when use_order) and frame
    points: wp.array(dtype=wp.vec3),
    order: wp.array(dtype=wp.int32),
    use_order: int,
    # In: when use_active, only the first active[0] entries of ``order`` are visited (the rest return)
    active: wp.array(dtype=wp.int32),
    use_active: int,
    frame: Frame,
    warm: int,
    tol: float,
    max_coord: float,
    # Out (closest and status are also read when warm == 1)
    answers: Answers,
):
    bvh_id = geometry.bvh_id
    prim_a = geometry.prim_a
    prim_b = geometry.prim_b
    prim_c = geometry.prim_c
    prim_sphere = geometry.prim_sphere
    prim_p0 = geometry.prim_p0
    prim_w = geometry.prim_w
    prim_s = geometry.prim_s
    prim_branch = geometry.prim_branch
    prim_segment = geometry.prim_segment
    grid_lo = grid.lo
    grid_h = grid.h
    grid_dims = grid.dims
    grid_seeds = grid.seeds
    grid_ub = grid.ub
    in_scale = frame.in_scale
    in_shift = frame.in_shift
    out_scale = frame.out_scale
    out_shift = frame.out_shift
    distance = answers.distance
    closest = answers.closest
    normal = answers.normal
    branch = answers.branch
    segment = answers.segment
    primitive = answers.index
    arclength = answers.arclength
    status = answers.status
    tid = wp.tid()
    if use_active != 0:
        if tid >= active[0]:
            return
    if use_order != 0:
        tid = order[tid]
    p_in = points[tid]
    if not is_finite3(p_in):
        distance[tid] = wp.nan
        closest[tid] = nan3()
        normal[tid] = nan3()
        branch[tid] = -1
        segment[tid] = -1
        primitive[tid] = -1
        arclength[tid] = wp.nan
        status[tid] = STATUS_INVALID
        return
    p = p_in * in_scale - in_shift
    if wp.max(wp.abs(p[0]), wp.max(wp.abs(p[1]), wp.abs(p[2]))) > max_coord:
        distance[tid] = wp.inf
        closest[tid] = nan3()
        normal[tid] = nan3()
        branch[tid] = -1
        segment[tid] = -1
        primitive[tid] = -1
        arclength[tid] = wp.nan
        status[tid] = STATUS_FAR
        return

    # ---- safe search radius from the seed grid: ub(cell) + |p - centre| >= distance to the wall
    cx = wp.clamp(int(wp.floor((p[0] - grid_lo[0]) / grid_h)), 0, grid_dims[0] - 1)
    cy = wp.clamp(int(wp.floor((p[1] - grid_lo[1]) / grid_h)), 0, grid_dims[1] - 1)
    cz = wp.clamp(int(wp.floor((p[2] - grid_lo[2]) / grid_h)), 0, grid_dims[2] - 1)
    cell = (cz * grid_dims[1] + cy) * grid_dims[0] + cx
    centre = grid_lo + grid_h * wp.vec3(float(cx) + 0.5, float(cy) + 0.5, float(cz) + 0.5)
    r_safe = grid_ub[cell] + wp.length(p - centre)

    # ---- first, optimistic radius: warm start (previous wall point) or the cell's seeds
    r_first = r_safe
    used_warm = bool(False)
    if warm != 0:
        if status[tid] == STATUS_EXACT:
            q_prev = closest[tid] / out_scale - out_shift
            if is_finite3(q_prev):
                r_first = wp.min(wp.length(p - q_prev), r_safe)
                used_warm = bool(True)
    if not used_warm:
        fseed = float(wp.inf)
        for m in range(grid_seeds.shape[1]):
            s = grid_seeds[cell, m]
            if s >= 0:
                fseed = wp.min(fseed, rc_sdf(p, s, prim_a, prim_b, prim_c))
        if wp.isfinite(fseed):
            r_first = wp.min(wp.abs(fseed), r_safe)

    # ---- up to two passes: r_first, then r_safe (always enough)
    res_d = float(0.0)
    res_q = wp.vec3(0.0)
    res_n = wp.vec3(0.0)
    res_j = int(-1)
    res_status = STATUS_BOUND
    npass = int(2)
    if r_first >= r_safe:
        npass = 1
    for ps in range(npass):
        radius = r_first
        if ps == npass - 1:
            radius = r_safe
        r_eff = radius * (1.0 + 1.0e-5) + 2.0 * tol
        last = ps == npass - 1

        # phase A: nearest primitive only (outside points and smooth inside points end here)
        fmin = float(wp.inf)
        jmin = int(-1)
        nmin = wp.vec3(0.0)
        query = wp.bvh_query_sphere(bvh_id, p, r_eff)
        j = int(0)
        while wp.bvh_query_next(query, j):
            # bounding sphere: f_j >= |p - centre| - radius; skip what cannot beat fmin
            bs = prim_sphere[j]
            if wp.length(p - wp.vec3(bs[0], bs[1], bs[2])) - bs[3] > fmin:
                continue
            f, n = rc_eval(p, prim_a[j], prim_b[j], prim_c[j])
            if f < fmin or (f == fmin and j < jmin):
                fmin = f
                jmin = j
                nmin = n
        if jmin < 0:
            continue  # nothing within the radius (only possible in the first pass)

        if fmin >= 0.0:
            # outside (or on) the union: the nearest primitive gives the exact answer
            res_d = fmin
            res_q = p - fmin * nmin
            res_n = nmin
            res_j = jmin
            res_status = STATUS_EXACT
            if fmin <= r_eff:
                break
            continue

        # inside: the wall is at least depth_lo = -fmin away, exactly that far when the
        # deepest primitive's wall point is not covered by another primitive
        depth_lo = -fmin
        if depth_lo > r_eff and not last:
            continue
        qs = p - fmin * nmin
        if not covered_bvh(qs, jmin, -1, tol, bvh_id, prim_a, prim_b, prim_c):
            res_d = fmin
            res_q = qs
            res_n = nmin
            res_j = jmin
            res_status = STATUS_EXACT
            break

        # phase B: candidates with |f| <= r_eff, sorted by (|f|, index), the MAX_CAND first kept
        cidx = cand_ivec()
        cf = cand_fvec()
        ncand = int(0)
        overflow = bool(False)
        drop_min = float(wp.inf)
        query2 = wp.bvh_query_sphere(bvh_id, p, r_eff)
        while wp.bvh_query_next(query2, j):
            f = rc_sdf(p, j, prim_a, prim_b, prim_c)
            af = wp.abs(f)
            if af <= r_eff:
                m = ncand
                if ncand == MAX_CAND_C:
                    al = wp.abs(cf[MAX_CAND_C - 1])
                    if af > al or (af == al and j > cidx[MAX_CAND_C - 1]):
                        m = -1
                        drop_min = wp.min(drop_min, af)
                    else:
                        m = MAX_CAND_C - 1
                        drop_min = wp.min(drop_min, al)
                    overflow = True
                else:
                    ncand += 1
                if m >= 0:
                    while m > 0:
                        am = wp.abs(cf[m - 1])
                        if am > af or (am == af and cidx[m - 1] > j):
                            cidx[m] = cidx[m - 1]
                            cf[m] = cf[m - 1]
                            m -= 1
                        else:
                            break
                    cidx[m] = j
                    cf[m] = f
        complete = (not overflow) and depth_lo <= r_eff

        # the nearest wall point is on a crease where two primitive surfaces meet;
        # any uncovered crease point is a wall point, so its distance bounds the depth
        # from above: accept within gap_tol of depth_lo, else search all pairs
        gap_tol = 1.0e-3 * depth_lo + 4.0 * tol
        found = bool(False)
        best_d = float(wp.inf)
        best_q = wp.vec3(0.0)
        best_j = int(-1)
        best_a = int(-1)
        best_b = int(-1)
        ntry = int(0)
        for m in range(ncand):
            k = cidx[m]
            if k == jmin:
                continue
            if rc_sdf(qs, k, prim_a, prim_b, prim_c) >= -tol:
                continue
            ntry += 1
            okc, xc = crease_candidate(p, qs, jmin, k, tol, complete, r_eff, cidx, ncand, bvh_id,
                                       prim_a, prim_b, prim_c)
            if okc:
                dc = wp.length(xc - p)
                if dc < best_d:
                    found = True
                    best_d = dc
                    best_q = xc
                    best_a = jmin
                    best_b = k
            if ntry >= COVER_TRIES:
                break
        exhausted = bool(False)
        if not (found and best_d - depth_lo <= gap_tol):
            # general search, pairs in order of their lower bound max(|f_a|, |f_b|) (canonical)
            budget = int(CREASE_BUDGET)
            for m2 in range(1, ncand):
                lb = wp.abs(cf[m2])
                if lb >= best_d or lb > r_eff:
                    break
                i2 = cidx[m2]
                for m1 in range(m2):
                    i1 = cidx[m1]
                    if not rc_overlap(i1, i2, prim_a, prim_b, prim_c):
                        continue
                    if budget <= 0:
                        exhausted = True
                        break
                    budget -= 1
                    xs = crease_start(p, i1, i2, prim_a, prim_b, prim_c)
                    okc, xc = crease_candidate(p, xs, i1, i2, tol, complete, r_eff, cidx, ncand, bvh_id,
                                               prim_a, prim_b, prim_c)
                    if not okc:
                        continue
                    dc = wp.length(xc - p)
                    if dc < best_d:
                        found = True
                        best_d = dc
                        best_q = xc
                        best_a = i1
                        best_b = i2
                if exhausted:
                    break
        ok = found and best_d <= r_eff
        if ok and best_d - depth_lo > gap_tol:
            if exhausted or (overflow and best_d > drop_min):
                ok = False  # an unexamined pair could hold a nearer crease point
        if ok:
            res_d = -best_d
            res_q = best_q
            nn = wp.vec3(0.0)
            f1, n1 = rc_eval(best_q, prim_a[best_a], prim_b[best_a], prim_c[best_a])
            f2, n2 = rc_eval(best_q, prim_a[best_b], prim_b[best_b], prim_c[best_b])
            if best_d > tol:
                nn = (best_q - p) / best_d
            else:
                nn = wp.normalize(n1 + n2)
            res_n = nn
            # report the primitive the point is deeper in (ties: lower index)
            f1p = rc_sdf(p, best_a, prim_a, prim_b, prim_c)
            f2p = rc_sdf(p, best_b, prim_a, prim_b, prim_c)
            best_j = wp.min(best_a, best_b)
            if f1p < f2p:
                best_j = best_a
            elif f2p < f1p:
                best_j = best_b
            res_j = best_j
            res_status = STATUS_EXACT
            break
        # not certified: conservative min-SDF bound (|distance| <= true depth)
        res_d = fmin
        res_q = qs
        res_n = nmin
        res_j = jmin
        res_status = STATUS_BOUND

    distance[tid] = res_d * out_scale
    closest[tid] = (res_q + out_shift) * out_scale
    normal[tid] = res_n
    primitive[tid] = res_j
    status[tid] = res_status
    if res_j >= 0:
        branch[tid] = prim_branch[res_j]
        segment[tid] = prim_segment[res_j]
        arclength[tid] = prim_arclength(res_q, res_j, prim_p0, prim_w, prim_s) * out_scale
    else:
        branch[tid] = -1
        segment[tid] = -1
        arclength[tid] = wp.nan


@wp.func
def mesh_closest(mesh_id: wp.uint64, p: wp.vec3, max_dist: float, winding: int,
                 mesh_indices: wp.array(dtype=wp.int32), vert_normal: wp.array(dtype=wp.vec3),
                 edge_normal: wp.array(dtype=wp.vec3)):
    """Closest face to ``p`` within ``max_dist`` and the inside/outside sign: (found, sign, face, u, v).

    Sign from the angle-weighted pseudo-normal of the closest feature (Baerentzen & Aanaes
    2005): the face normal inside a face, the sum of the two face normals on an edge, the
    angle-weighted vertex normal at a vertex; or the winding number when ``winding``."""
    found = bool(False)
    sign = float(1.0)
    fidx = int(-1)
    bu = float(0.0)
    bv = float(0.0)
    if winding != 0:
        mq = wp.mesh_query_point_sign_winding_number(mesh_id, p, max_dist, 2.0, 0.5)
        found = mq.result
        sign = mq.sign
        fidx = mq.face
        bu = mq.u
        bv = mq.v
    else:
        mq = wp.mesh_query_point_no_sign(mesh_id, p, max_dist)
        found = mq.result
        fidx = mq.face
        bu = mq.u
        bv = mq.v
        if found:
            c = wp.mesh_eval_position(mesh_id, fidx, bu, bv)
            w = wp.vec3(bu, bv, 1.0 - bu - bv)
            nrm = wp.mesh_eval_face_normal(mesh_id, fidx)
            eps = float(1.0e-4)
            for k in range(3):
                if w[k] >= 1.0 - eps:
                    nrm = vert_normal[mesh_indices[3 * fidx + k]]
            if w[0] < 1.0 - eps and w[1] < 1.0 - eps and w[2] < 1.0 - eps:
                for k in range(3):
                    if w[k] <= eps:
                        nrm = edge_normal[3 * fidx + k]
            if wp.dot(p - c, nrm) < 0.0:
                sign = -1.0
    return found, sign, fidx, bu, bv


@wp.kernel
def mesh_query_kernel(
    geometry: Surface,
    # In: points (visited in the order ``order`` when use_order) and frame
    points: wp.array(dtype=wp.vec3),
    order: wp.array(dtype=wp.int32),
    use_order: int,
    # In: when use_active, only the first active[0] entries of ``order`` are visited (the rest return)
    active: wp.array(dtype=wp.int32),
    use_active: int,
    frame: Frame,
    warm: int,
    tol: float,
    max_coord: float,
    winding: int,
    # Out (closest and status are also read when warm == 1)
    answers: Answers,
):
    mesh_id = geometry.mesh_id
    mesh_indices = geometry.mesh_indices
    vert_normal = geometry.vert_normal
    edge_normal = geometry.edge_normal
    face_branch = geometry.face_branch
    face_prim = geometry.face_prim
    prim_p0 = geometry.prim_p0
    prim_w = geometry.prim_w
    prim_s = geometry.prim_s
    prim_segment = geometry.prim_segment
    in_scale = frame.in_scale
    in_shift = frame.in_shift
    out_scale = frame.out_scale
    out_shift = frame.out_shift
    distance = answers.distance
    closest = answers.closest
    normal = answers.normal
    branch = answers.branch
    segment = answers.segment
    face = answers.index
    arclength = answers.arclength
    status = answers.status
    tid = wp.tid()
    if use_active != 0:
        if tid >= active[0]:
            return
    if use_order != 0:
        tid = order[tid]
    p_in = points[tid]
    bad = int(-1)
    if not is_finite3(p_in):
        bad = STATUS_INVALID
    p = p_in * in_scale - in_shift
    if bad < 0:
        if wp.max(wp.abs(p[0]), wp.max(wp.abs(p[1]), wp.abs(p[2]))) > max_coord:
            bad = STATUS_FAR
    found = bool(False)
    sign = float(1.0)
    fidx = int(-1)
    bu = float(0.0)
    bv = float(0.0)
    if bad < 0:
        max_dist = float(1.0e30)
        if warm != 0:
            if status[tid] == STATUS_EXACT:
                q_prev = closest[tid] / out_scale - out_shift
                if is_finite3(q_prev):
                    max_dist = wp.length(p - q_prev) * (1.0 + 1.0e-5) + 2.0 * tol
        found, sign, fidx, bu, bv = mesh_closest(mesh_id, p, max_dist, winding, mesh_indices, vert_normal,
                                                 edge_normal)
        if not found and max_dist < 1.0e30:
            found, sign, fidx, bu, bv = mesh_closest(mesh_id, p, 1.0e30, winding, mesh_indices, vert_normal,
                                                     edge_normal)
    if not found:
        if bad == STATUS_FAR:
            distance[tid] = wp.inf
        else:
            distance[tid] = wp.nan
        closest[tid] = nan3()
        normal[tid] = nan3()
        branch[tid] = -1
        segment[tid] = -1
        face[tid] = -1
        arclength[tid] = wp.nan
        if bad < 0:
            bad = STATUS_INVALID
        status[tid] = bad
        return
    c = wp.mesh_eval_position(mesh_id, fidx, bu, bv)
    dv = p - c
    dl = wp.length(dv)
    d = dl * sign
    n = wp.mesh_eval_face_normal(mesh_id, fidx)
    if dl > tol:
        n = dv / d
    write_mesh_answer(tid, d, c, n, fidx, out_scale, out_shift, face_branch, face_prim, prim_p0, prim_w, prim_s, prim_segment,
                      distance, closest, normal, branch, segment, face, arclength, status)


@wp.kernel
def sample_cover_kernel(
    # In
    bvh_id: wp.uint64,
    prim_a: wp.array(dtype=wp.vec4),
    prim_b: wp.array(dtype=wp.vec4),
    prim_c: wp.array(dtype=wp.vec4),
    samples: wp.array(dtype=wp.vec3),
    tol: float,
    # Out
    covered: wp.array(dtype=wp.int32),
):
    """1 where a sample lies inside a primitive, by more than ``tol`` (negative: outside by less)."""
    tid = wp.tid()
    c = int(0)
    if covered_bvh(samples[tid], -1, -1, tol, bvh_id, prim_a, prim_b, prim_c):
        c = 1
    covered[tid] = c


@wp.kernel
def morton_kernel(
    # In
    points: wp.array(dtype=wp.vec3),
    in_scale: float,
    in_shift: wp.vec3,
    lo: wp.vec3,
    inv_h: wp.vec3,
    # Out (the first len(points) entries; radix sort needs twice the room)
    keys: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.int32),
):
    """30-bit Morton code of each point in the scene box (10 bits per axis), for ordering."""
    tid = wp.tid()
    p = points[tid] * in_scale - in_shift
    code = int(0)
    if is_finite3(p):
        q = wp.cw_mul(p - lo, inv_h)
        ix = int(wp.clamp(q[0], 0.0, 1023.0))
        iy = int(wp.clamp(q[1], 0.0, 1023.0))
        iz = int(wp.clamp(q[2], 0.0, 1023.0))
        for b in range(10):
            code = code | (((ix >> b) & 1) << (3 * b)) | (((iy >> b) & 1) << (3 * b + 1)) | (((iz >> b) & 1) << (3 * b + 2))
    keys[tid] = code
    values[tid] = tid


# ----------------------------------------------------------------------------- narrow band
# A sparse grid of cells of side ``h`` over a band around the wall (vascsim.query._band builds it):
# blocks of 8^3 cells, ``block_table[(bz * by + by) * bx + bx]`` = brick number or -1, and
# ``cell_range[brick * 512 + (lz * 8 + ly) * 8 + lx] = (start, count)`` into the candidate arrays,
# sorted by ``cand_key`` ascending (the candidate's distance from the cell centre; capsules: its
# signed distance f_k(centre), mesh: the triangle's distance). Distances are 1-Lipschitz, so a
# candidate k whose key exceeds the best value found plus |p - centre| cannot win at p. Lists
# are truncated to their smallest keys; ``cell_rest`` holds the smallest key left out (+inf:
# none), which certifies an answer found without reaching the end of the list.
BAND_B = wp.constant(8)


@wp.func
def band_lookup(p: wp.vec3, band: Band):
    """(start, count, centre, slot) of the band cell holding ``p``; count 0 outside the band."""
    band_lo = band.lo
    band_h = band.h
    band_bdims = band.bdims
    block_table = band.block_table
    cell_range = band.cell_range
    q = (p - band_lo) / band_h
    start = int(0)
    count = int(0)
    slot = int(-1)
    centre = wp.vec3(0.0)
    nx = float(band_bdims[0] * BAND_B)
    ny = float(band_bdims[1] * BAND_B)
    nz = float(band_bdims[2] * BAND_B)
    if q[0] >= 0.0 and q[1] >= 0.0 and q[2] >= 0.0 and q[0] < nx and q[1] < ny and q[2] < nz:
        ix = int(q[0])
        iy = int(q[1])
        iz = int(q[2])
        b = block_table[((iz >> 3) * band_bdims[1] + (iy >> 3)) * band_bdims[0] + (ix >> 3)]
        if b >= 0:
            slot = b * 512 + ((iz & 7) * 8 + (iy & 7)) * 8 + (ix & 7)
            e = cell_range[slot]
            start = e[0]
            count = e[1]
            centre = band_lo + band_h * wp.vec3(float(ix) + 0.5, float(iy) + 0.5, float(iz) + 0.5)
    return start, count, centre, slot


@wp.func
def tri_closest(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Closest point of triangle ``abc`` to ``p`` and its barycentric weights (of a, b, c);
    region tests on the Voronoi regions of the vertices, edges and face (degenerate faces: the
    nearest of the three edges)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    w = wp.vec3(0.0)
    if d1 <= 0.0 and d2 <= 0.0:
        w = wp.vec3(1.0, 0.0, 0.0)
    elif d3 >= 0.0 and d4 <= d3:
        w = wp.vec3(0.0, 1.0, 0.0)
    elif d6 >= 0.0 and d5 <= d6:
        w = wp.vec3(0.0, 0.0, 1.0)
    elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        w = wp.vec3(1.0 - t, t, 0.0)
    elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6)
        w = wp.vec3(1.0 - t, 0.0, t)
    elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        w = wp.vec3(0.0, 1.0 - t, t)
    else:
        s = va + vb + vc
        if s > 0.0:
            v = vb / s
            u = vc / s
            w = wp.vec3(1.0 - v - u, v, u)
        else:
            # degenerate (collinear) face: nearest point of the three edges
            best = float(wp.inf)
            for k in range(3):
                e0 = a
                e1 = b
                if k == 1:
                    e0 = b
                    e1 = c
                elif k == 2:
                    e0 = c
                    e1 = a
                ed = e1 - e0
                l2 = wp.dot(ed, ed)
                t = float(0.0)
                if l2 > 0.0:
                    t = wp.clamp(wp.dot(p - e0, ed) / l2, 0.0, 1.0)
                dd = wp.length(p - (e0 + t * ed))
                if dd < best:
                    best = dd
                    if k == 0:
                        w = wp.vec3(1.0 - t, t, 0.0)
                    elif k == 1:
                        w = wp.vec3(0.0, 1.0 - t, t)
                    else:
                        w = wp.vec3(t, 0.0, 1.0 - t)
    q = w[0] * a + w[1] * b + w[2] * c
    return q, w


@wp.kernel
def capsule_band_kernel(
    geometry: Capsules,
    band: Band,
    # In: points (thread i answers point order[base + i] when use_order, else base + i) and frame
    points: wp.array(dtype=wp.vec3),
    order: wp.array(dtype=wp.int32),
    use_order: int,
    base: int,
    frame: Frame,
    tol: float,
    # Out (written only for the points answered here)
    answers: Answers,
    # Out: points left to the BVH kernel, appended at pend_list[pend_base + atomic_add(pend_count[chunk])]
    pend_list: wp.array(dtype=wp.int32),
    pend_base: int,
    pend_count: wp.array(dtype=wp.int32),
    chunk: int,
):
    """Capsule union through the band's candidate lists. Answers a point when it lies in a band
    cell and either outside the union (nearest primitive, exact) or inside with the deepest
    primitive's wall point uncovered (exact); the rest (inside on a crease, off the band, NaN,
    far) are appended to ``pend_list`` for :func:`capsule_query_kernel`. The list of a cell
    with centre c holds every k with f_k(c) <= |d(c)| + 2 * half-diagonal, a superset of the
    primitives that can be nearest, or cover the nearest wall point, of any point of the cell."""
    prim_a = geometry.prim_a
    prim_b = geometry.prim_b
    prim_c = geometry.prim_c
    prim_p0 = geometry.prim_p0
    prim_w = geometry.prim_w
    prim_s = geometry.prim_s
    prim_branch = geometry.prim_branch
    prim_segment = geometry.prim_segment
    cell_rest = band.cell_rest
    cand_idx = band.cand_idx
    cand_key = band.cand_key
    cand_grad = band.cand_grad
    in_scale = frame.in_scale
    in_shift = frame.in_shift
    out_scale = frame.out_scale
    out_shift = frame.out_shift
    distance = answers.distance
    closest = answers.closest
    normal = answers.normal
    branch = answers.branch
    segment = answers.segment
    primitive = answers.index
    arclength = answers.arclength
    status = answers.status
    i = wp.tid() + base
    tid = i
    if use_order != 0:
        tid = order[i]
    p_in = points[tid]
    p = p_in * in_scale - in_shift
    start = int(0)
    count = int(0)
    slot = int(-1)
    centre = wp.vec3(0.0)
    if is_finite3(p_in):
        start, count, centre, slot = band_lookup(p, band)
    done = bool(False)
    fmin = float(wp.inf)
    jmin = int(-1)
    nmin = wp.vec3(0.0)
    qs = wp.vec3(0.0)
    if count > 0:
        r = wp.length(p - centre)
        slack = r + 4.0 * tol
        cut = bool(False)
        dp = p - centre
        for m in range(start, start + count):
            key = cand_key[m]
            if key - slack > fmin:
                cut = True
                break
            # f_k is convex (a convex body's signed distance): f_k(p) >= key + grad_k . (p - c)
            if key + wp.dot(cand_grad[m], dp) - 4.0 * tol > fmin:
                continue
            j = cand_idx[m]
            f, n = rc_eval(p, prim_a[j], prim_b[j], prim_c[j])
            if f < fmin or (f == fmin and j < jmin):
                fmin = f
                jmin = j
                nmin = n
        rest = float(wp.inf)
        if not cut:
            rest = cell_rest[slot]
        qs = p - fmin * nmin
        if cut or rest - slack > fmin:
            if fmin >= 0.0:
                done = True
            else:
                # covered: some other primitive holds qs deeper than tol (f_k(qs) >= key_k - |qs - c|)
                rq = wp.length(qs - centre) + 4.0 * tol
                cov = bool(False)
                cut2 = bool(False)
                dq = qs - centre
                for m in range(start, start + count):
                    key = cand_key[m]
                    if key - rq > -tol:
                        cut2 = True
                        break
                    if key + wp.dot(cand_grad[m], dq) - 4.0 * tol >= -tol:
                        continue
                    k = cand_idx[m]
                    if k != jmin:
                        if rc_sdf(qs, k, prim_a, prim_b, prim_c) < -tol:
                            cov = True
                            break
                if not cov and not cut2:
                    cov = cell_rest[slot] - rq <= -tol  # a left-out primitive might cover qs
                done = not cov
    if done:
        distance[tid] = fmin * out_scale
        closest[tid] = (qs + out_shift) * out_scale
        normal[tid] = nmin
        primitive[tid] = jmin
        status[tid] = STATUS_EXACT
        branch[tid] = prim_branch[jmin]
        segment[tid] = prim_segment[jmin]
        arclength[tid] = prim_arclength(qs, jmin, prim_p0, prim_w, prim_s) * out_scale
    else:
        slot = wp.atomic_add(pend_count, chunk, 1)
        pend_list[pend_base + slot] = tid


@wp.kernel
def mesh_band_kernel(
    geometry: Surface,
    band: Band,
    # In: points and frame (as capsule_band_kernel)
    points: wp.array(dtype=wp.vec3),
    order: wp.array(dtype=wp.int32),
    use_order: int,
    base: int,
    frame: Frame,
    tol: float,
    # Out
    answers: Answers,
    # Out: points left to mesh_query_kernel
    pend_list: wp.array(dtype=wp.int32),
    pend_base: int,
    pend_count: wp.array(dtype=wp.int32),
    chunk: int,
):
    """Closest face through the band's candidate lists (every face within |d(c)| + 2 *
    half-diagonal of the cell centre c, a superset of the nearest faces of the cell's points);
    ties go to the lower face index. Sign from the angle-weighted pseudo-normal of the closest
    feature, as :func:`mesh_closest`. Points off the band, NaN or far go to ``pend_list``."""
    tri_a = geometry.tri_a
    tri_b = geometry.tri_b
    tri_c = geometry.tri_c
    mesh_indices = geometry.mesh_indices
    vert_normal = geometry.vert_normal
    edge_normal = geometry.edge_normal
    face_branch = geometry.face_branch
    face_prim = geometry.face_prim
    prim_p0 = geometry.prim_p0
    prim_w = geometry.prim_w
    prim_s = geometry.prim_s
    prim_segment = geometry.prim_segment
    cell_rest = band.cell_rest
    cand_idx = band.cand_idx
    cand_key = band.cand_key
    cand_grad = band.cand_grad
    in_scale = frame.in_scale
    in_shift = frame.in_shift
    out_scale = frame.out_scale
    out_shift = frame.out_shift
    distance = answers.distance
    closest = answers.closest
    normal = answers.normal
    branch = answers.branch
    segment = answers.segment
    face = answers.index
    arclength = answers.arclength
    status = answers.status
    i = wp.tid() + base
    tid = i
    if use_order != 0:
        tid = order[i]
    p_in = points[tid]
    p = p_in * in_scale - in_shift
    start = int(0)
    count = int(0)
    slot = int(-1)
    centre = wp.vec3(0.0)
    if is_finite3(p_in):
        start, count, centre, slot = band_lookup(p, band)
    if count == 0:
        slot = wp.atomic_add(pend_count, chunk, 1)
        pend_list[pend_base + slot] = tid
        return
    slack = wp.length(p - centre) + 4.0 * tol
    best = float(wp.inf)
    bf = int(-1)
    bq = wp.vec3(0.0)
    bw = wp.vec3(0.0)
    cut = bool(False)
    dp = p - centre
    for m in range(start, start + count):
        key = cand_key[m]
        if key - slack > best:
            cut = True
            break
        # the distance to a triangle is convex: d_t(p) >= key + grad_t . (p - c)
        if key + wp.dot(cand_grad[m], dp) - 4.0 * tol > best:
            continue
        fi = cand_idx[m]
        qq, ww = tri_closest(p, tri_a[fi], tri_b[fi], tri_c[fi])
        dd = wp.length(p - qq)
        if dd < best or (dd == best and fi < bf):
            best = dd
            bf = fi
            bq = qq
            bw = ww
    if not cut:
        if cell_rest[slot] - slack <= best:  # a face left out of the list might be nearer
            slot2 = wp.atomic_add(pend_count, chunk, 1)
            pend_list[pend_base + slot2] = tid
            return
    a = tri_a[bf]
    fn = wp.normalize(wp.cross(tri_b[bf] - a, tri_c[bf] - a))
    nrm = fn
    eps = float(1.0e-4)
    for k in range(3):
        if bw[k] >= 1.0 - eps:
            nrm = vert_normal[mesh_indices[3 * bf + k]]
    if bw[0] < 1.0 - eps and bw[1] < 1.0 - eps and bw[2] < 1.0 - eps:
        for k in range(3):
            if bw[k] <= eps:
                nrm = edge_normal[3 * bf + k]
    dv = p - bq
    sign = float(1.0)
    if wp.dot(dv, nrm) < 0.0:
        sign = -1.0
    d = best * sign
    n = fn
    if best > tol:
        n = dv / d
    write_mesh_answer(tid, d, bq, n, bf, out_scale, out_shift, face_branch, face_prim, prim_p0, prim_w, prim_s, prim_segment,
                      distance, closest, normal, branch, segment, face, arclength, status)


@wp.func
def topk_insert(cand_idx: wp.array(dtype=wp.int32), cand_key: wp.array(dtype=wp.float32),
                cand_grad: wp.array(dtype=wp.vec3), s: int, n: int, kmax: int, k: int, key: float, grad: wp.vec3):
    """Insert (key, k) into the sorted entries s..s+n-1 (n <= kmax, ordered by (key, index)),
    keeping the kmax smallest; returns (new n, the key dropped or +inf)."""
    dropped = float(wp.inf)
    m = n
    insert = bool(True)
    if n == kmax:
        kl = cand_key[s + kmax - 1]
        il = cand_idx[s + kmax - 1]
        if key > kl or (key == kl and k > il):
            insert = False
            dropped = key
        else:
            dropped = kl
            m = kmax - 1
    else:
        n = n + 1
    if insert:
        while m > 0:
            kb = cand_key[s + m - 1]
            ib = cand_idx[s + m - 1]
            if kb > key or (kb == key and ib > k):
                cand_key[s + m] = kb
                cand_idx[s + m] = ib
                cand_grad[s + m] = cand_grad[s + m - 1]
                m -= 1
            else:
                break
        cand_key[s + m] = key
        cand_idx[s + m] = k
        cand_grad[s + m] = grad
    return n, dropped


@wp.kernel
def band_capsule_lists_kernel(
    # In
    bvh_id: wp.uint64,
    prim_a: wp.array(dtype=wp.vec4),
    prim_b: wp.array(dtype=wp.vec4),
    prim_c: wp.array(dtype=wp.vec4),
    centres: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=wp.float32),
    kmax: int,
    # Out: per cell i, the kmax primitives with the smallest f_k(centre) <= radius, sorted, at
    # i * kmax; their number; the smallest key left out (+inf: none)
    counts: wp.array(dtype=wp.int32),
    rest: wp.array(dtype=wp.float32),
    cand_idx: wp.array(dtype=wp.int32),
    cand_key: wp.array(dtype=wp.float32),
    cand_grad: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    c = centres[i]
    rr = radius[i]
    q = wp.bvh_query_aabb(bvh_id, c - wp.vec3(rr), c + wp.vec3(rr))
    k = int(0)
    n = int(0)
    s = i * kmax
    lost = float(wp.inf)
    while wp.bvh_query_next(q, k):
        f, g = rc_eval(c, prim_a[k], prim_b[k], prim_c[k])
        if f <= rr:
            n, dr = topk_insert(cand_idx, cand_key, cand_grad, s, n, kmax, k, f, g)
            lost = wp.min(lost, dr)
    counts[i] = n
    rest[i] = lost


@wp.kernel
def band_mesh_lists_kernel(
    # In
    mesh_id: wp.uint64,
    tri_a: wp.array(dtype=wp.vec3),
    tri_b: wp.array(dtype=wp.vec3),
    tri_c: wp.array(dtype=wp.vec3),
    centres: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=wp.float32),
    kmax: int,
    # Out: as band_capsule_lists_kernel, faces by their distance to the centre
    counts: wp.array(dtype=wp.int32),
    rest: wp.array(dtype=wp.float32),
    cand_idx: wp.array(dtype=wp.int32),
    cand_key: wp.array(dtype=wp.float32),
    cand_grad: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    c = centres[i]
    rr = radius[i]
    q = wp.mesh_query_aabb(mesh_id, c - wp.vec3(rr), c + wp.vec3(rr))
    fi = int(0)
    n = int(0)
    s = i * kmax
    lost = float(wp.inf)
    while wp.mesh_query_aabb_next(q, fi):
        qq, ww = tri_closest(c, tri_a[fi], tri_b[fi], tri_c[fi])
        dd = wp.length(c - qq)
        if dd <= rr:
            g = wp.vec3(0.0)
            if dd > 0.0:
                g = (c - qq) / dd
            n, dr = topk_insert(cand_idx, cand_key, cand_grad, s, n, kmax, fi, dd, g)
            lost = wp.min(lost, dr)
    counts[i] = n
    rest[i] = lost
