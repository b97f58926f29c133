"""Random vascular graphs for property-based tests (trees, loops, multi-parent joints,
monofurcations, branching angles 15-165 degrees, radius ratios up to 5:1, short branches)."""

from __future__ import annotations

import numpy as np

from recon.graph import VascularGraph


def _rot(axis, ang):
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def _perp(u, rng):
    v = rng.normal(size=3)
    v -= (v @ u) * u
    return v / np.linalg.norm(v)


def random_tree(rng, g=None, origin=(0, 0, 0), depth=3, r0=2.0, *, min_angle=15.0, max_angle=165.0,
                short=False):
    g = g if g is not None else VascularGraph()
    root = g.add_node(origin)
    u = np.array([1.0, 0, 0])
    first = g.add_node(np.asarray(origin, float) + u * 8 * r0)
    g.add_branch(root, first, np.linspace(g.nodes[root], g.nodes[first], 8), r0)
    stack = [(first, u, r0, 0)]
    while stack:
        node, u, r, d = stack.pop()
        if d >= depth:
            continue
        k = int(rng.integers(1, 4))  # 1 = monofurcation
        base = _perp(u, rng)
        for c in range(k):
            if k == 1:
                ang = np.radians(rng.uniform(0, 40))
            else:
                ang = np.radians(rng.uniform(min_angle, max_angle) if c else rng.uniform(0, 30))
            spin = 2 * np.pi * c / k + rng.uniform(-0.3, 0.3)
            axis = _rot(u, spin) @ base
            dirn = _rot(axis, ang) @ u
            rc = r * (1.0 if k == 1 else rng.uniform(0.2, 1.0))
            rc = max(rc, r / 5)
            length = rc * (rng.uniform(1.0, 3.0) if short else rng.uniform(4.0, 10.0)) + r
            end = g.nodes[node] + dirn * length
            n2 = g.add_node(end)
            mid = 0.5 * (g.nodes[node] + end) + _perp(dirn, rng) * rng.uniform(0, 0.15) * length
            t = np.linspace(0, 1, 10)[:, None]
            pts = (1 - t) ** 2 * g.nodes[node] + 2 * (1 - t) * t * mid + t ** 2 * end
            g.add_branch(node, n2, pts, np.linspace(r, rc, 10))
            stack.append((n2, dirn, rc, d + 1))
    return g


def random_graph(seed: int, *, loops=True, trees=1, short=False) -> VascularGraph:
    rng = np.random.default_rng(seed)
    g = VascularGraph()
    for t in range(trees):
        random_tree(rng, g, origin=(0, 200.0 * t, 0), depth=int(rng.integers(1, 4)), short=short)
    if loops:
        # a ring with outflows, far from the trees, joined through a two-parent node
        c = np.array([0.0, -150.0, 0.0])
        R = rng.uniform(10, 20)
        m = int(rng.integers(3, 6))
        th = np.sort(rng.uniform(0, 2 * np.pi, m)) if m > 3 else np.linspace(0, 2 * np.pi, m, endpoint=False)
        th = np.linspace(0, 2 * np.pi, m, endpoint=False) + rng.uniform(0, 0.5)
        ring = [g.add_node(c + R * np.array([np.cos(a), np.sin(a), 0])) for a in th]
        rv = rng.uniform(0.8, 2.0)
        for i in range(m):
            a0, a1 = th[i], th[i] + 2 * np.pi / m
            tt = np.linspace(a0, a1, 12)
            pts = c + np.stack([R * np.cos(tt), R * np.sin(tt), 0 * tt], 1)
            src, dst = ring[i], ring[(i + 1) % m]
            if rng.random() < 0.5:  # random flow direction: nodes with two parents appear
                g.add_branch(dst, src, pts[::-1], rv)
            else:
                g.add_branch(src, dst, pts, rv)
            out = g.add_node(c + 2.5 * R * np.array([np.cos(a0), np.sin(a0), 0]) + [0, 0, rng.uniform(-3, 3)])
            g.add_branch(ring[i], out, np.linspace(g.nodes[ring[i]], g.nodes[out], 8), rv * rng.uniform(0.3, 1.0))
    return g.validate()


def random_swc_text(seed: int, *, depth: int = 3, coincident: bool = True, kinks: bool = True,
                    close_siblings: bool = True) -> str:
    """An SWC tree (text, mm) with what hand-traced BraVa trees have: samples about one radius
    apart, a child sample on its parent's position at junctions (``coincident``: also a
    zero-length leaf there and a duplicate sample mid-branch), kinks of 90-150 degrees between
    two samples (``kinks``), and two sibling branches that run side by side with their lumens
    0.02-0.1 mm apart before they part (``close_siblings``)."""
    rng = np.random.default_rng(seed)
    rows: list[tuple] = []

    def add(p, r, parent):
        rows.append((len(rows) + 1, 3, *np.asarray(p, float), float(r), parent))
        return len(rows)

    def chain(start_id, p, u, r, n, *, kink):
        """n samples from p along u (one radius or so apart), maybe one sharp kink; returns
        (last id, last point, last direction)."""
        sid = start_id
        k_at = int(rng.integers(2, max(n - 1, 3))) if kink else -1
        for i in range(n):
            if i == k_at:
                ang = np.radians(rng.uniform(90, 150))
                u = _rot(_perp(u, rng), ang) @ u
            else:
                u = _rot(_perp(u, rng), np.radians(rng.uniform(0, 15))) @ u
            p = p + u * r * rng.uniform(0.8, 2.0)
            sid = add(p, r * rng.uniform(0.95, 1.05), sid)
            if coincident and rng.random() < 0.08:
                sid = add(p, r, sid)                      # a duplicate sample mid-branch
        return sid, p, u

    r0 = rng.uniform(1.0, 2.0)
    p = np.zeros(3)
    u = np.array([1.0, 0, 0])
    root = add(p, r0, -1)
    if coincident:
        add(p, r0, root)                                  # a zero-length leaf at the root
        root = add(p, r0 * 0.9, root)                     # the trunk starts on its parent
    sid, p, u = chain(root, p, u, r0, int(rng.integers(6, 12)), kink=False)
    stack = [(sid, p, u, r0, 0)]
    sibling_done = not close_siblings
    while stack:
        sid, p, u, r, d = stack.pop()
        if d >= depth:
            continue
        k = int(rng.integers(2, 4))
        if coincident and rng.random() < 0.5:
            sid = add(p, r, sid)                          # the junction sits on a duplicate sample
        if coincident and rng.random() < 0.3:
            add(p, r, sid)                                # a zero-length leaf at the junction
        if not sibling_done and k >= 2:
            # two daughters side by side, lumens gap apart, for a few samples, then apart
            sibling_done = True
            rc = max(r * rng.uniform(0.4, 0.7), 0.3)
            gap = rng.uniform(0.02, 0.1)
            side = _perp(u, rng)
            for sgn in (-1.0, 1.0):
                q = p + sgn * side * (rc + gap / 2)
                c = add(q, rc, sid)
                for i in range(int(rng.integers(3, 6))):
                    q = q + u * rc * 1.2
                    c = add(q, rc, c)
                v = _rot(np.cross(u, side), sgn * np.radians(35)) @ u
                c, q2, v = chain(c, q, v, rc, int(rng.integers(4, 8)), kink=False)
                stack.append((c, q2, v, rc, d + 1))
            continue
        base = _perp(u, rng)
        for c in range(k):
            ang = np.radians(rng.uniform(20, 80) if c else rng.uniform(0, 25))
            axis = _rot(u, 2 * np.pi * c / k) @ base
            v = _rot(axis, ang) @ u
            rc = max(r * (rng.uniform(0.5, 0.9) if c else rng.uniform(0.8, 1.0)), 0.3)
            start = add(p, rc, sid) if coincident and rng.random() < 0.5 else sid   # child on its parent
            cid, q, v = chain(start, p, v, rc, int(rng.integers(5, 12)), kink=kinks and rng.random() < 0.5)
            stack.append((cid, q, v, rc, d + 1))
    return "\n".join(f"{i} {t} {x:.6f} {y:.6f} {z:.6f} {r:.6f} {par}" for i, t, x, y, z, r, par in rows) + "\n"
