"""Proxy parameters, the wall capsule kinds, and the two proxy sets' types."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from recon.errors import InputError

from ._geometry import (union_sdf)

# wall capsule kinds (``WallProxies.kind``)
RING, DOME_TARGET, DOME_SOURCE, PATCH = 0, 1, 2, 3


@dataclass(frozen=True)
class ProxyParams:
    """Parameters of the proxy builders (lengths in mm, fractions of the local lumen radius).

    Attributes
    ----------
    refine : int
        Cross-sections per mesher interval after :func:`refine_sections` (1: the mesher's own).
    densify_radii : float or None
        Fill gaps longer than this many radii between cross-sections with the graph's centreline
        points (:func:`densify_sections`; None: off).
    merge_tol_mm, merge_tol_frac : float or None
        Merge runs of lumen segments whose dropped cross-sections stay within this distance of
        the merged cone, absolute and/or as a fraction of the local radius (the smaller applies;
        both None: one proxy per pair of consecutive cross-sections).
    wall_merge_tol_frac : float or None
        The wall rings are built on the lumen segments merged with this relative tolerance
        (fewer, longer rings where the vessel is straight; MuJoCo's loading time grows with the
        square of the geom count). None: one ring per lumen segment.
    wall_radius_frac : float
        Wall capsule radius ``w`` as a fraction of the smaller lumen radius of its segment.
        Fatter capsules need fewer per ring for the same envelope (11 instead of 14 at 1.0
        against 0.5) and have fewer seams, where a wire touches two capsules at once (the vmtk
        aorta at 1.0: 26 % fewer wall capsules, ~30 % fewer contacts, ~12 % faster steps), but
        at 1.0 the BraVa whole brain's junctions open a 0.99 mm gap (> the 0.356 mm wire), so
        0.5 stays the default.
    wall_radius_min_mm : float
        Lower bound on ``w``.
    envelope_frac : float
        Largest inner-envelope error of a ring, as a fraction of the lumen radius; sets the ring
        count (0.1 gives 11 capsules per ring with ``wall_radius_frac`` 1.0, 14 with 0.5).
    instrument_excursion_frac : float
        Largest distance the axis of the thinnest instrument may get past the lumen wall when
        it rests in the seam between two ring capsules, as a fraction of its radius (the harness
        calls a wire whose axis is more than one radius outside the lumen escaped; the rest of the
        radius is left to MuJoCo's soft contacts). Raises the ring count where ``envelope_frac``
        alone would let a thin instrument sink deeper.
    ring_min, ring_max : int
        Bounds on the ring count.
    dome_segments : int
        Capsules per meridian of the dome that closes a branch end at a shared node.
    entrance_tol_frac : float
        A wall capsule may reach at most this fraction of another branch's radius into that
        branch's lumen; deeper parts are cut away.
    trim_spacing_frac : float
        Axis sampling step for the cut, as a fraction of ``w``.
    patch_clearance_frac : float or None
        Junction gaps wider than this fraction of the thinnest instrument's diameter (a sampled
        ball of clearance above ``patch_clearance_frac * radius``) get patch spheres until none is
        (None: no patches; the gap is only measured). Patches are placed with the gap measure
        (``wall_proxies(measure_gaps=True)``, the default) and keep out of the lumen the walls are
        built on (``scenes.build``: the lumen proxies merged by ``wall_merge_tol_frac``, with
        the junctions' sections kept).
    max_patches : int
        Upper bound on the patch spheres of a scene (the report says if the gaps were not all closed).
    """

    refine: int = 1
    densify_radii: float | None = 2.0
    merge_tol_mm: float | None = None
    merge_tol_frac: float | None = None
    wall_merge_tol_frac: float | None = 0.1
    wall_radius_frac: float = 0.5
    wall_radius_min_mm: float = 0.05
    envelope_frac: float = 0.10
    instrument_excursion_frac: float = 0.5
    ring_min: int = 8
    ring_max: int = 48
    dome_segments: int = 4
    entrance_tol_frac: float = 0.05
    trim_spacing_frac: float = 0.5
    patch_clearance_frac: float | None = 0.25
    max_patches: int = 20_000

    def __post_init__(self):
        if not (isinstance(self.refine, int) and self.refine >= 1):
            raise InputError(f"refine={self.refine!r}: expected an integer >= 1")
        if self.merge_tol_frac is not None and not self.merge_tol_frac > 0:
            raise InputError(f"merge_tol_frac={self.merge_tol_frac!r}: expected a positive fraction or None")
        if self.wall_merge_tol_frac is not None and not self.wall_merge_tol_frac > 0:
            raise InputError(f"wall_merge_tol_frac={self.wall_merge_tol_frac!r}: expected a positive fraction or None")
        if self.merge_tol_mm is not None and not self.merge_tol_mm > 0:
            raise InputError(f"merge_tol_mm={self.merge_tol_mm!r}: expected a positive length in mm or None")
        for name in ("wall_radius_frac", "envelope_frac", "instrument_excursion_frac", "trim_spacing_frac"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{name}={v!r}: expected a positive number")
        if not 3 <= self.ring_min <= self.ring_max:
            raise InputError(f"ring_min={self.ring_min}, ring_max={self.ring_max}: expected 3 <= ring_min <= ring_max")
        if self.dome_segments < 1:
            raise InputError(f"dome_segments={self.dome_segments}: expected >= 1")
        if not self.entrance_tol_frac >= 0:
            raise InputError(f"entrance_tol_frac={self.entrance_tol_frac!r}: expected >= 0")
        if self.patch_clearance_frac is not None and not (np.isfinite(self.patch_clearance_frac)
                                                          and 0 < self.patch_clearance_frac <= 1):
            raise InputError(f"patch_clearance_frac={self.patch_clearance_frac!r}: expected a fraction in (0, 1] or None")
        if not (isinstance(self.max_patches, int) and self.max_patches >= 0):
            raise InputError(f"max_patches={self.max_patches!r}: expected an integer >= 0")


@dataclass
class LumenProxies:
    """Round-cone lumen proxies, mm (row j is one proxy).

    Attributes
    ----------
    p0, p1 : (n, 3) float64     sphere centres (upstream, downstream)
    r0, r1 : (n,) float64       sphere radii
    branch, segment : (n,) int64
        Branch id and the segment's index within its branch (0 at the source).
    s0, s1 : (n,) float64       arc length of the two ends along the branch
    sec0, sec1 : (n,) int64     indices of the two cross-sections in the branch's sections
    merge_tol_mm : float or None
    """

    p0: np.ndarray
    p1: np.ndarray
    r0: np.ndarray
    r1: np.ndarray
    branch: np.ndarray
    segment: np.ndarray
    s0: np.ndarray
    s1: np.ndarray
    sec0: np.ndarray
    sec1: np.ndarray
    merge_tol_mm: float | None = None
    merge_tol_frac: float | None = None

    def __len__(self) -> int:
        return len(self.p0)

    def arrays(self) -> dict[str, np.ndarray]:
        """The ``lumen_*`` arrays of ``vessel.npz`` (see docs/architecture.md)."""
        return {"lumen_p0": self.p0, "lumen_p1": self.p1, "lumen_r0": self.r0, "lumen_r1": self.r1,
                "lumen_branch": self.branch, "lumen_segment": self.segment,
                "lumen_s0": self.s0, "lumen_s1": self.s1}

    def sdf(self, points, *, reach):
        """Signed distance to the union of the proxies (``+inf`` beyond ``reach``), mm."""
        return union_sdf(points, self.p0, self.p1, self.r0, self.r1, reach=reach)[0]


@dataclass
class WallProxies:
    """Wall capsules, mm (row j is one capsule; ``p0 == p1`` is a sphere).

    Attributes
    ----------
    p0, p1 : (n, 3) float64
    radius : (n,) float64
    branch : (n,) int64
    segment : (n,) int64        index of the cross-section where the capsule's lumen segment starts
                                (= the lumen segment index when no section was merged or dropped;
                                the end segment for domes)
    ring : (n,) int64           angular index within the ring
    piece : (n,) int64          index of the piece after cutting (0 if uncut)
    kind : (n,) int64           0 ring, 1 dome at the branch target, 2 dome at the branch source,
                                3 patch sphere closing a junction gap (``p0 == p1``)
    level : (n,) int64          meridian step for domes, 0 for rings
    ring_count : dict[int, int] branch id -> K
    report : dict               counts, gaps, envelope errors (see :func:`wall_proxies`)
    """

    p0: np.ndarray
    p1: np.ndarray
    radius: np.ndarray
    branch: np.ndarray
    segment: np.ndarray
    ring: np.ndarray
    piece: np.ndarray
    kind: np.ndarray
    level: np.ndarray
    ring_count: dict = field(default_factory=dict)
    report: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.p0)


def _check_sections(sections) -> None:
    if not sections:
        raise InputError("sections: expected at least one branch, got none")
    for bid, sec in sections.items():
        c = np.asarray(sec.centers)
        r = np.asarray(sec.radii)
        if c.ndim != 2 or c.shape[1] != 3 or len(c) < 2:
            raise InputError(f"sections[{bid}].centers: expected shape (m>=2, 3), got {c.shape}")
        if r.shape != (len(c),) or not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise InputError(f"sections[{bid}].radii: expected {len(c)} positive finite radii")
        if not np.all(np.isfinite(c)):
            raise InputError(f"sections[{bid}].centers: NaN or Inf")
