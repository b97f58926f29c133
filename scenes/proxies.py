"""Collision proxies from the skeleton: lumen round cones and wall capsule rings, in millimetres.

Two kinds of proxy come out of the cross-sections of each branch (``s``, ``centers``,
``tangents``, ``ups``, ``radii``; see :class:`recon.sections` or :func:`centerline_sections`):

* **Lumen proxies** (:func:`lumen_proxies`): one round cone per pair of consecutive
  cross-sections (sphere of radius ``r_i`` at ``c_i`` hulled with the sphere at ``c_{i+1}``;
  equal radii make a capsule), tagged with branch, segment and arc length. Their union
  approximates the lumen; :func:`lumen_deviation` measures it against the smooth surface.
  Optionally, runs of nearly straight, nearly constant-radius sections are merged when every
  dropped cross-section stays within ``merge_tol_mm`` of the merged cone (centre offset plus
  radius error, an upper bound on how far the proxy surface moves there).

* **Wall proxies** (:func:`wall_proxies`): around every lumen segment, a ring of ``K`` capsules
  of radius ``w`` whose axes run at ``r + w`` from the centreline, so each capsule touches the
  lumen from outside at both cross-sections; consecutive segments share their ring points, so
  every ring angle is one continuous chain of capsules. ``K`` is the smallest count that keeps
  the *inner envelope* (how far a point can get past the lumen wall between two neighbouring
  capsules) under ``envelope_frac * r``, and that keeps the axis of the thinnest instrument
  resting in the seam between two capsules within ``instrument_excursion_frac`` of its own
  radius past the lumen wall (in wide vessels a thin wire sinks deeper into the seams than
  ``envelope_frac * r`` says: a 0.014" wire in a 7.6 mm aorta needs 21 capsules, not 14); such a
  ring is closed (neighbours overlap). Where a
  branch ends at a node shared with other branches, a dome of meridian capsules closes it. Then
  every wall capsule is cut (sampled along its axis every ``trim_spacing_frac * w``) wherever it
  reaches more than ``entrance_tol_frac * r_other`` into another branch's lumen: this opens the
  entrances of daughter branches (no wall proxy blocks them) while the pieces that stay tangent
  to both lumens seal the crease between them.

  Gaps: a ring's gap is analytic; at junctions the wall's mid-surface (the points at distance
  ``w`` outside the lumen union, where capsule axes live) is sampled and the largest ball there
  that touches no wall capsule is the gap (its diameter is reported and compared with the
  thinnest instrument the scene declares). Vessel ends of degree 1 (inlet, outlets) stay open.
  Where that ball's clearance (its radius) exceeds ``patch_clearance_frac`` of the instrument's
  radius, *patch spheres* close it (:func:`_patch_gaps`): greedily, at the widest sample, a sphere of the
  sample's distance to the lumen union (so it reaches into no lumen and blocks no entrance),
  until every sample is within the target. At a large vessel's junction with a small one (an
  aortic arch and its supra-aortic branches) the cut parent capsules, fat as the parent, leave
  holes of several mm that the small branch's rings do not cover.

Modules: ``_proxy_types`` (parameters, kinds, the two proxy sets), ``_sections`` (cross-sections
from the graph, refined, densified), ``_lumen_proxies`` (round cones, joints' sections, surface
deviation) and ``_walls`` (capsule rings, cuts, joint gaps and patches); their public names are
re-exported here.
"""

from ._lumen_proxies import junction_sections, lumen_deviation, lumen_proxies
from ._proxy_types import DOME_SOURCE, DOME_TARGET, PATCH, RING, LumenProxies, ProxyParams, WallProxies  # noqa: F401
from ._sections import centerline_sections, densify_sections, refine_sections
from ._walls import (_junction_gaps, _junction_samples, base_wall_radius, closed_ring_radius,  # noqa: F401
                     ring_metrics, ring_points, wall_proxies, wall_radius)

__all__ = ["ProxyParams", "LumenProxies", "WallProxies", "centerline_sections",
           "lumen_proxies", "wall_proxies", "lumen_deviation", "ring_metrics", "ring_points",
           "refine_sections", "densify_sections", "junction_sections", "closed_ring_radius",
           "base_wall_radius", "wall_radius"]
