"""Lit pictures of a guidewire run (VTK offscreen, :func:`recon.render_vtk.render_surfaces_png`):
the vessel around the wire, translucent, the wire and the planned route as tubes, the tip."""

from __future__ import annotations

import numpy as np

__all__ = ["tube_mesh", "render_frame_png"]


def tube_mesh(points, radius: float, *, sides: int = 10):
    """A closed-ended tube of ``radius`` (mm) around the polyline ``points (n, 3)`` mm:
    ``(vertices (m, 3), faces (t, 3))``, rings in rotation-minimising frames."""
    P = np.asarray(points, float).reshape(-1, 3)
    keep = np.r_[True, np.linalg.norm(np.diff(P, axis=0), axis=1) > 1e-9]
    P = P[keep]
    if len(P) < 2:
        P = np.vstack([P[:1], P[:1] + [1e-3, 0.0, 0.0]])
    T = np.gradient(P, axis=0)
    T /= np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-12)
    u = np.cross(T[0], [0.0, 0.0, 1.0] if abs(T[0][2]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    U = [u]
    for i in range(1, len(P)):           # double reflection would be finer; projection suffices here
        u = U[-1] - (U[-1] @ T[i]) * T[i]
        n = np.linalg.norm(u)
        U.append(u / n if n > 1e-12 else U[-1])
    U = np.asarray(U)
    W = np.cross(T, U)
    a = np.linspace(0.0, 2.0 * np.pi, sides, endpoint=False)
    ring = P[:, None, :] + radius * (np.cos(a)[None, :, None] * U[:, None, :] + np.sin(a)[None, :, None] * W[:, None, :])
    V = np.vstack([ring.reshape(-1, 3), P[0], P[-1]])
    n, k = len(P), sides
    faces = []
    for i in range(n - 1):
        for j in range(k):
            a0, a1 = i * k + j, i * k + (j + 1) % k
            b0, b1 = a0 + k, a1 + k
            faces += [(a0, b0, b1), (a0, b1, a1)]
    c0, c1 = n * k, n * k + 1
    for j in range(k):
        faces.append((c0, (j + 1) % k, j))
        faces.append((c1, (n - 1) * k + j, (n - 1) * k + (j + 1) % k))
    return V, np.asarray(faces, np.int64)


def render_frame_png(result, path, *, frame: int = -1, title: str = "") -> str:
    """The run's frame ``frame`` (default the last) as a lit PNG: the vessel surface within a few
    radii of the route and the inserted wire (translucent), the route (blue), the wire (dark) and
    its tip (orange), two views with scale bars. Returns the path."""
    from recon.render_vtk import render_surfaces_png

    from .scenario import frame_points

    fp = np.asarray(result.arrays["frame_points_mm"], float)
    i = int(np.arange(len(fp))[frame])
    X = frame_points(result, np.array([i]))
    rmax = float(np.max(result.path.radius)) if len(result.path.radius) else 2.0
    pad = 3.0 * rmax
    lo, hi = X.min(axis=0) - pad, X.max(axis=0) + pad
    wire_r = float(result.summary.get("wire", {}).get("radius_mm", 0.2))
    layers = []
    V = np.asarray(result.scene.surface.get("surface_vertices", np.zeros((0, 3))), float)
    F = np.asarray(result.scene.surface.get("surface_faces", np.zeros((0, 3), int)), np.int64)
    if len(V) and len(F):
        inside = np.all((V >= lo) & (V <= hi), axis=1)
        f = F[inside[F].all(axis=1)]
        if len(f):
            used, inv = np.unique(f, return_inverse=True)
            layers.append({"vertices": V[used], "faces": inv.reshape(-1, 3), "color": (0.85, 0.3, 0.28),
                           "opacity": 0.3})
    w = fp[i]
    w = w[np.all((w >= lo) & (w <= hi), axis=1)]
    if len(w) >= 2:
        layers.append(dict(zip(("vertices", "faces"), tube_mesh(w, max(wire_r, 0.1))), color=(0.1, 0.1, 0.12)))
        tv, tf = tube_mesh(np.vstack([w[-1], w[-1] + 1e-3]), 2.5 * max(wire_r, 0.1), sides=12)
        layers.append({"vertices": tv, "faces": tf, "color": (0.95, 0.55, 0.1)})
    route = np.asarray(result.path.points, float)
    if len(route) >= 2:
        layers.append(dict(zip(("vertices", "faces"), tube_mesh(route, 0.35 * max(wire_r, 0.1))),
                           color=(0.2, 0.4, 0.9), opacity=0.8))
    render_surfaces_png(layers, path, title=title, size_px=(1200, 600), views=((15.0, -30.0), (20.0, 60.0)))
    return str(path)
