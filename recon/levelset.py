"""Level-set segmentation of vessels (paper §2.1.2) and its zero-level surface S0.

The contour starts from an intensity threshold and evolves under three forces:

``d phi / dt = - w_b P(I) |grad phi| - w_a V . grad phi + w_c kappa_min |grad phi|``

* balloon, eq. (1): ``P(I) = exp(-(I - m)^2 / sigma^2) - tau`` (``tau`` = 0.2), > 0 where
  the intensity is likely a vessel's, so the contour grows there and shrinks elsewhere;
* advection toward edges: ``V = L grad E`` with ``E = |grad (G * I)| / E_ref`` the
  normalised edge map, ``|V| <= 1``, ``L`` the smallest voxel size (``E`` is computed
  on the blocks around the initial contour, where the front can go);
* smoothing proportional to the minimal principal curvature ``kappa_min`` of the level
  surface (Lorigo et al.), which smooths without pinching thin tubes (``kappa_min = 0``
  on a cylinder).

``phi < 0`` is inside; ``phi`` is a signed distance in mm kept only in a narrow band of
``band_voxels`` voxels around the zero level (the paper's "4 pixel distance search")
and re-initialised every few iterations. The evolution stops after ``iterations``
steps or when, over ``stop_window`` steps, fewer than ``stop_fraction`` of the
surface voxels changed side.

When not given, ``m`` and ``sigma`` come from the volume (see
:func:`estimate_vessel_statistics`), so that CTA and MRA both work untuned.

Thin vessels: a tube whose radius is near or below one voxel is not resolved by the
contour (after the scan's blur its intensity peaks below the vessels' ``m``, so eq. (1)
shrinks it, and a one-voxel-wide ``phi`` cannot carry a front: advection and curvature
difference it away). With ``thin_vessel_sd`` set (the default), the voxels that lie on
a bright tubular ridge of the image (Hessian: two strongly negative curvatures, a weak
third) and exceed the background intensity by ``thin_vessel_sd`` noise SDs are added
to the final segmentation as one-voxel-wide tubes (see :func:`thin_vessel_ridges`).

The update runs as Warp kernels (CPU threads or CUDA) over the 8^3 blocks that the
band touches; :func:`levelset_step_numpy` is the dense NumPy reference of one step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError, VolumeError

__all__ = ["LevelSetParams", "LevelSetResult", "estimate_vessel_statistics", "estimate_background",
           "thin_vessel_ridges", "segment_levelset", "seeded_components", "zero_level_surface", "levelset_step_numpy", "edge_map"]


@dataclass(frozen=True)
class LevelSetParams:
    """Parameters of the level set (defaults: paper §3.1 where it gives them).

    Attributes
    ----------
    iterations : int
        Maximum number of evolution steps (paper: 1000).
    vessel_mean : float or None
        ``m`` of eq. (1), intensity units; None estimates it from the volume.
    vessel_sd : float or None
        ``sigma`` of eq. (1), intensity units; None estimates it.
    init_threshold : float or None
        Intensity above which the initial contour is inside; None uses the intensity
        where eq. (1) changes sign below ``m`` (``m - sigma sqrt(ln 1/tau)``).
    balloon_tau : float
        ``tau`` of eq. (1) (paper: 0.2).
    balloon_weight, advection_weight : float
        ``w_b``, ``w_a`` (speeds in mm per unit time).
    curvature_weight_mm : float
        ``w_c`` (mm^2 per unit time): speed of the minimal-curvature term per 1/mm of curvature.
    edge_sd_mm : float
        Gaussian SD of the edge map ``E`` (mm).
    band_voxels : float
        Half width of the narrow band, voxels of the smallest spacing (paper: 4).
    reinit_every : int
        Re-initialise ``phi`` to a signed distance every this many steps.
    cfl : float
        Courant number of the explicit step (<= 0.5).
    stop_window : int
        Steps over which convergence is judged.
    stop_fraction : float
        Converged when fewer than this fraction of surface voxels changed side over ``stop_window``.
    freeze_voxels : float
        A block whose front (the signed distance next to the zero level, compared between
        re-initialisations) moved less than this (voxels), and whose neighbours' fronts did
        too, is left out of the next steps until a neighbour moves: the front there has stopped.
    thin_vessel_sd : float or None
        Thin-vessel completion: voxels on a bright tubular ridge whose intensity exceeds the
        background's median by this many of its (robust) noise SDs join the segmentation
        (see :func:`thin_vessel_ridges`); None or 0 turns it off (the contour alone).
    thin_vessel_min_voxels : int
        Ridge components (26-connected) of fewer voxels are dropped (noise passes the
        ridge test at isolated voxels; a vessel is a chain).
    keep_topology : bool
        The contour may not split a component of its initial region nor open one of its
        loops: after the evolution, the initial voxels it left are put back and taken out
        again one at a time, most outside first, only where that changes no topology
        (simple points, as the thinning's test), so what stays is the one-voxel bridges
        that hold the initial topology (Han, Xu & Prince's topology-preserving level set,
        applied to the removals only: a front may still merge regions). A thin vessel whose
        blurred intensity sits near the threshold (a communicating artery, a vessel along
        the scan's border) is otherwise cut by the evolution, and a loop of the anatomy
        that a plain threshold keeps is lost. Components that vanish entirely still go. The
        thin-vessel ridges joined afterwards may still close loops (a thin communicating
        vessel does; refusing them lost the phantom's thin tubes between thick ones).
    keep_loops_mm : float
        With ``keep_topology``, a loop of the initial region is given back only when the way
        round it, without the bridge, is at least this long (mm): a threshold of noisy bright
        tissue has many loops a few voxels round that the evolution rightly opens (a Vascular
        Model Repository MRA: 10 more graph cycles without this), while a circle of Willis is
        several centimetres round. Bridges that hold a component together always stay.
    device : str
        ``"auto"``, ``"cpu"`` or ``"cuda[:N]"`` (Warp device).
    """

    iterations: int = 1000
    vessel_mean: float | None = None
    vessel_sd: float | None = None
    init_threshold: float | None = None
    balloon_tau: float = 0.2
    balloon_weight: float = 1.0
    advection_weight: float = 1.0
    curvature_weight_mm: float = 0.1
    edge_sd_mm: float = 0.5
    band_voxels: float = 4.0
    reinit_every: int = 6
    cfl: float = 0.45
    stop_window: int = 20
    stop_fraction: float = 1e-3
    freeze_voxels: float = 0.05
    thin_vessel_sd: float | None = 6.0
    thin_vessel_min_voxels: int = 5
    keep_topology: bool = True
    keep_loops_mm: float = 15.0
    device: str = "auto"

    def __post_init__(self):
        if int(self.iterations) < 0:
            raise InputError(f"levelset.iterations={self.iterations}: expected >= 0")
        if not 0 < self.balloon_tau < 1:
            raise InputError(f"levelset.balloon_tau={self.balloon_tau}: expected 0 < tau < 1")
        if self.vessel_sd is not None and not self.vessel_sd > 0:
            raise InputError(f"levelset.vessel_sd={self.vessel_sd}: expected > 0 (intensity units) or None")
        if not self.band_voxels >= 2:
            raise InputError(f"levelset.band_voxels={self.band_voxels}: expected >= 2 voxels")
        if not 0 < self.cfl <= 0.5:
            raise InputError(f"levelset.cfl={self.cfl}: expected 0 < cfl <= 0.5")
        if int(self.reinit_every) < 1:
            raise InputError(f"levelset.reinit_every={self.reinit_every}: expected >= 1")
        if self.thin_vessel_sd is not None and not self.thin_vessel_sd >= 0:
            raise InputError(f"levelset.thin_vessel_sd={self.thin_vessel_sd}: expected >= 0 (noise SDs) or None")
        if not self.keep_loops_mm >= 0:
            raise InputError(f"levelset.keep_loops_mm={self.keep_loops_mm}: expected >= 0 (mm)")
        if int(self.thin_vessel_min_voxels) < 1:
            raise InputError(f"levelset.thin_vessel_min_voxels={self.thin_vessel_min_voxels}: expected >= 1")
        for name in ("balloon_weight", "advection_weight", "curvature_weight_mm", "edge_sd_mm"):
            if getattr(self, name) < 0:
                raise InputError(f"levelset.{name}={getattr(self, name)}: expected >= 0")


@dataclass
class LevelSetResult:
    """Outcome of :func:`segment_levelset`.

    Attributes
    ----------
    phi : (nz, ny, nx) float32, mm
        Signed distance to the contour in the band (negative inside), clamped to
        ``+-band`` elsewhere.
    vessel_mean, vessel_sd, init_threshold : float
        The eq. (1) statistics used (given or estimated).
    iterations : int
        Steps run.
    converged : bool
        True when the contour stopped moving before ``iterations``.
    report : dict
        Counts and timings.
    """

    phi: np.ndarray
    vessel_mean: float
    vessel_sd: float
    init_threshold: float
    iterations: int
    converged: bool
    report: dict = field(default_factory=dict)

    @property
    def mask(self) -> np.ndarray:
        """``(nz, ny, nx) bool``: inside the contour."""
        return self.phi < 0


# --------------------------------------------------------------------------- statistics
def _otsu(values: np.ndarray) -> float:
    from skimage.filters import threshold_otsu

    return float(threshold_otsu(values, nbins=512))


def _intensity_sample(image: np.ndarray, sample: int) -> np.ndarray:
    a = np.asarray(image).reshape(-1)
    if a.size > sample:
        a = a[:: a.size // sample + 1]
    return a.astype(np.float64)


def _padding_value(image: np.ndarray, a: np.ndarray, *, fill_fraction: float = 0.05,
                   min_box_fraction: float = 0.3) -> float | None:
    """The constant that pads a scan outside its field of view, or None.

    Zero padding, a resampling's or a reformat's empty border and CT's out-of-field value
    (-2048, -3024 HU) make a value that many voxels hold *exactly*, below all the measured
    ones. It is taken for padding when it is the minimum of the sample ``a`` (of ``image``),
    more than ``fill_fraction`` of the sample holds it, and the other voxels are a compact
    field of view (at least ``min_box_fraction`` of their bounding box, as a box, a cylinder or
    an ellipsoid are) rather than sparse structures on a noise-free background, whose zeros
    are a measurement (a synthetic tree such as VascuSynth's original image, a binary mask);
    and the padding is a region (most of it survives an erosion by a voxel), not noise clipped
    at the data type's minimum.
    """
    if image.ndim != 3 or a.size == 0:
        return None
    v = float(a.min())
    if np.count_nonzero(a == v) <= fill_fraction * a.size:
        return None
    rest = a[a != v]
    if rest.size < 64 or not rest.max() > rest.min():
        return None
    from scipy import ndimage as ndi

    fill = np.asarray(image[::2, ::2, ::2]) == v
    sub = ~fill
    if not sub.any():
        return None
    box = 1
    for ax in range(3):
        hit = np.nonzero(sub.any(axis=tuple(k for k in range(3) if k != ax)))[0]
        box *= int(hit[-1] - hit[0] + 1)
    if np.count_nonzero(sub) < min_box_fraction * box:
        return None
    # a region, not scattered voxels (noise clipped at the data type's minimum is not padding):
    # most of it survives an erosion by one voxel
    kept = ndi.binary_erosion(fill, structure=np.ones((3, 3, 3), bool), border_value=1)
    return v if np.count_nonzero(kept) >= 0.5 * np.count_nonzero(fill) else None


def _statistics_sample(image: np.ndarray, sample: int = 4_000_000) -> tuple[np.ndarray, float | None, float]:
    """The intensity sample of :func:`_intensity_sample` without the padding value
    (:func:`_padding_value`), that value (None: no padding) and its share of the sample."""
    a = _intensity_sample(image, sample)
    pad = _padding_value(np.asarray(image), a)
    if pad is None:
        return a, None, 0.0
    kept = a[a != pad]
    return kept, pad, 1.0 - kept.size / a.size


def _separation(lower: np.ndarray, upper: np.ndarray) -> float:
    """How far apart two classes are: the gap between their medians over the sum of their
    robust SDs (1.4826 MAD). Otsu's split of one unimodal class gives 1.0-1.35 (Gaussian 1.14,
    uniform 1.35, Laplace 0.98); vessel against tissue measures 1.7 (the vmtk MRA) to 28 (CT)."""
    def rsd(x):
        return 1.4826 * float(np.median(np.abs(x - np.median(x))))

    gap = float(np.median(upper) - np.median(lower))
    den = rsd(lower) + rsd(upper)
    return gap / den if den > 0 else (math.inf if gap > 0 else 0.0)


# a split whose classes are this far apart (see _separation) is between two tissues, not within one
MIN_SEPARATION = 1.7


def _otsu_chain(a: np.ndarray, max_fraction: float):
    """Otsu's threshold, again above it while the bright part is over ``max_fraction`` of ``a``.

    Returns ``(t_below, t, bright)``: the last threshold, the one before it (``a.min()``
    when there was one split) and the intensities above the last.
    """
    lo, hi = float(a.min()), float(a.max())
    if hi <= lo:
        raise VolumeError(f"the volume is constant (every voxel = {lo:g}); nothing to segment")
    sel = a
    t_below, t = lo, lo
    for _ in range(6):
        if sel.size < 64 or sel.max() <= sel.min():
            break
        t_new = _otsu(sel)
        above = sel[sel > t_new]
        if above.size == 0:
            break
        t_below, t = t, t_new
        sel = above
        if sel.size <= max_fraction * a.size:
            break
    return t_below, t, sel


def estimate_vessel_statistics(image: np.ndarray, *, tau: float = 0.2, max_fraction: float = 0.15,
                               upper_percentile: float = 99.5, sample: int = 4_000_000
                               ) -> tuple[float, float, float]:
    """Estimate ``(m, sigma, threshold)`` of eq. (1) from the intensities.

    Vessels are taken to be the bright class: Otsu's threshold is applied, and again
    to the voxels above it while they make up more than ``max_fraction`` of the
    volume (so soft tissue is split off before vessels; bone, if present, should be
    removed by the cleaning stage). With ``t`` the final threshold and ``u`` the
    ``upper_percentile`` of the intensities above it, ``m = (t + u) / 2`` and
    ``sigma = (u - t) / (2 sqrt(ln(1/tau)))``: the balloon force of eq. (1) is positive
    exactly on the vessel range ``t < I < u`` (it changes sign at both ends), so the
    contour grows through every vessel intensity, stops where the intensity falls to
    halfway between vessel and background, and still shrinks from anything brighter
    than the vessels.

    Returns
    -------
    m, sigma, threshold : float
        Intensity units of ``image``.
    """
    return _vessel_statistics(_statistics_sample(image, sample)[0], tau, max_fraction, upper_percentile)[:3]


# CT in Hounsfield units: air at -1000; contrast-enhanced blood 150-600 HU; cortical bone and
# metal above BONE_HU
AIR_HU = (-1100.0, -850.0)
BONE_HU = 700.0


def _looks_like_hu(a: np.ndarray) -> bool:
    """A CT in Hounsfield units: at least 5 % of the (padding-free) sample is air."""
    return bool(np.count_nonzero((a >= AIR_HU[0]) & (a <= AIR_HU[1])) >= 0.05 * a.size)


def _apart_from_bone(image: np.ndarray, low: float, bone: float = BONE_HU) -> bool:
    """Whether the voxels in ``(low, bone]`` lie mostly away from those above ``bone``: fewer
    than half of them within two voxels of one (every second voxel looked at). Enhanced
    vessels beside a spine are; a bone's own blurred edges and marrow, or a dense contrast's
    partial volume, are not."""
    from scipy import ndimage as ndi

    sub = np.asarray(image[::2, ::2, ::2])
    cls = (sub > low) & (sub <= bone)
    n = np.count_nonzero(cls)
    if n == 0:
        return False
    near = ndi.binary_dilation(sub > bone, structure=np.ones((3, 3, 3), bool))
    return bool(np.count_nonzero(cls & near) < 0.5 * n)


def _vessel_statistics(a: np.ndarray, tau: float, max_fraction: float = 0.15, upper_percentile: float = 99.5,
                       notes: list | None = None, *, image: np.ndarray | None = None, hu: bool = False,
                       info: dict | None = None):
    """:func:`estimate_vessel_statistics` on a sample; also returns the Otsu chain's ``t_below``.

    In a CT in Hounsfield units (:func:`_looks_like_hu`, or ``hu``: e.g. its air was written as
    a padding value of -1000 or below) whose bright class is bone (its median above
    ``BONE_HU``: a spine or a skull is brighter than the contrast), with a class of enhanced
    blood below it (150-700 HU, well apart from the tissue and, with ``image`` (3-D), lying
    away from the bone: :func:`_apart_from_bone`), the statistics are taken again without the
    voxels above ``BONE_HU``; ``notes`` (a list) receives a line saying so and ``info`` (a
    dict) ``upper_cut = BONE_HU``, which the level set's initial region leaves out.
    """
    t_below, t, sel = _otsu_chain(a, max_fraction)
    if sel.size and float(np.median(sel)) > BONE_HU and (hu or _looks_like_hu(a)):
        soft = a[a <= BONE_HU]
        if soft.size >= 64 and soft.max() > soft.min():
            bone = float(np.median(sel))
            sb, st, ss = _otsu_chain(soft, max_fraction)
            below = soft[(soft > sb) & (soft <= st)]
            # below the bone, a class of contrast-enhanced blood, well apart from the tissue
            if (ss.size and below.size and 150.0 < float(np.median(ss)) <= BONE_HU
                    and _separation(below, ss) >= MIN_SEPARATION
                    and (image is None or np.ndim(image) != 3 or _apart_from_bone(image, st))):
                t_below, t, sel = sb, st, ss
                if info is not None:
                    info["upper_cut"] = BONE_HU
                if notes is not None:
                    notes.append(f"the brightest class (median {bone:.0f} HU) looks like bone in a CT, with "
                                 f"contrast-enhanced blood below it (median {float(np.median(ss)):.0f} HU): the "
                                 f"vessel statistics and the initial region leave out the voxels above "
                                 f"{BONE_HU:.0f} HU (set levelset.vessel_mean and init_threshold to override)")
    u = float(np.percentile(sel, upper_percentile)) if sel.size else float(a.max())
    if not u > t:
        raise VolumeError("the volume has no bright structure to segment (intensity statistics are degenerate)")
    k = math.sqrt(math.log(1.0 / tau))
    return 0.5 * (t + u), float((u - t) / (2.0 * k)), float(t), float(t_below)


def estimate_background(image: np.ndarray, *, threshold: float | None = None, below: float | None = None,
                        max_fraction: float = 0.15, fill_fraction: float = 0.05, sample: int = 4_000_000
                        ) -> tuple[float, float]:
    """Median and robust noise SD of the intensity class just below the vessels.

    The class is the voxels between the last two thresholds of the Otsu chain of
    :func:`estimate_vessel_statistics` (soft tissue in a CTA, where the first split is
    air against anatomy; everything below the vessels when there is one split); with
    ``threshold`` given, up to it instead; with ``below`` as well, from ``below`` to it.
    The SD is ``1.4826`` times the median absolute deviation, so the vessels'
    partial-volume tails barely move it. A value that more than ``fill_fraction`` of the
    class holds exactly (the constant that a cleaning or a cropping step wrote outside its
    mask) is left out: it would make the noise look nil.

    Returns
    -------
    median, noise_sd : float
        Intensity units of ``image``.
    """
    a = _statistics_sample(image, sample)[0]
    if threshold is not None and below is not None:
        t_below, t = float(below), float(threshold)
    else:
        t_below, t, _sel = _otsu_chain(a, max_fraction)
        if threshold is not None:
            t = float(threshold)
            t_below = t_below if t_below < t else float(a.min())
    bg = a[(a >= t_below) & (a < t)]
    if bg.size < 16:
        bg = a[a < t] if np.count_nonzero(a < t) >= 16 else a
    # a value that many voxels hold exactly is a fill (a masked-out region), not a measurement
    vals, counts = np.unique(bg, return_counts=True)
    fills = vals[counts > fill_fraction * bg.size]
    if fills.size:
        rest = bg[~np.isin(bg, fills)]
        bg = rest if rest.size >= 16 else bg
    med = float(np.median(bg))
    return med, float(1.4826 * np.median(np.abs(bg - med)))


def thin_vessel_ridges(image: np.ndarray, spacing_zyx, *, floor: float, background: float,
                       exclude: np.ndarray | None = None, line_ratio: float = 0.5, min_sharpness: float = 0.3,
                       max_shift_voxels: float = 0.75, chunk: int = 1_000_000) -> np.ndarray:
    """Voxels on a bright tubular ridge of ``image`` brighter than ``floor``.

    A voxel qualifies when its intensity exceeds ``floor`` and the eigenvalues
    ``l1 <= l2 <= l3`` of the Hessian there (central differences in mm, so anisotropic
    voxels are handled) describe a line: a negative trace, ``l2 < 0`` (a maximum across two directions)
    and ``l3 > line_ratio * l2`` (the third curvature weaker: a line, not a blob), ``l2``
    sharp (``-l2 e^2 > min_sharpness (I - background)``, ``e`` the voxel's extent along
    the eigenvector, and the same for ``l1``: a blurred tube of radius about a voxel curves
    that much across; along a thick vessel's wall only noise curves), and the
    intensity's maximum across the line (along the eigenvectors of ``l1`` and ``l2``, from
    the gradient and curvature) lies within ``max_shift_voxels`` of the voxel's centre
    (its half width is 0.5; 0.75 lets both voxels of a line that runs between two
    voxel centres qualify). At the
    scale of one voxel this holds on the centre voxels of a bright tube of radius up to
    about a voxel, not on the wall of a thick vessel (there the maximum lies inwards)
    nor, once ``floor`` is several noise SDs above the background, on noise.

    Parameters
    ----------
    image : (nz, ny, nx) float32
        Enhanced intensities.
    spacing_zyx : (3,) float, mm
    floor : float
        Intensity a ridge voxel must exceed.
    background : float
        Background intensity (the reference of ``min_sharpness``).
    exclude : (nz, ny, nx) bool, optional
        Voxels not examined (already segmented).

    Returns
    -------
    (nz, ny, nx) bool
    """
    img = np.asarray(image, dtype=np.float32)
    h = np.asarray(spacing_zyx, dtype=np.float64).reshape(3)
    cand = img > np.float32(floor)
    if exclude is not None:
        cand &= ~exclude
    # the border voxels have no central differences
    cand[[0, -1], :, :] = False
    cand[:, [0, -1], :] = False
    cand[:, :, [0, -1]] = False
    out = np.zeros(img.shape, bool)
    inv_h = (1.0 / h).astype(np.float32)
    flat = np.flatnonzero(cand)
    del cand
    ny, nx = img.shape[1], img.shape[2]
    sz, sy = ny * nx, nx
    f = img.reshape(-1)
    inv = [np.float32(1.0 / (a * b)) for a, b in ((h[0], h[0]), (h[1], h[1]), (h[2], h[2]), (h[0], h[1]),
                                                  (h[0], h[2]), (h[1], h[2]))]
    for i in range(0, flat.size, chunk):
        v = flat[i:i + chunk]
        c2 = 2.0 * f[v]
        H = np.empty((v.size, 3, 3), np.float32)
        H[:, 0, 0] = (f[v + sz] + f[v - sz] - c2) * inv[0]
        H[:, 1, 1] = (f[v + sy] + f[v - sy] - c2) * inv[1]
        H[:, 2, 2] = (f[v + 1] + f[v - 1] - c2) * inv[2]
        H[:, 0, 1] = H[:, 1, 0] = (f[v + sz + sy] - f[v + sz - sy] - f[v - sz + sy] + f[v - sz - sy]) * (0.25 * inv[3])
        H[:, 0, 2] = H[:, 2, 0] = (f[v + sz + 1] - f[v + sz - 1] - f[v - sz + 1] + f[v - sz - 1]) * (0.25 * inv[4])
        H[:, 1, 2] = H[:, 2, 1] = (f[v + sy + 1] - f[v + sy - 1] - f[v - sy + 1] + f[v - sy - 1]) * (0.25 * inv[5])
        # a line has l1 + l2 < 0 and l3 ~ 0: a non-negative trace cannot qualify (saves most eigh)
        neg = (H[:, 0, 0] + H[:, 1, 1] + H[:, 2, 2]) < 0
        v, H = v[neg], H[neg]
        w, vec = np.linalg.eigh(H)
        ok = (w[:, 1] < 0) & (w[:, 2] > line_ratio * w[:, 1])
        v, w, vec = v[ok], w[ok], vec[ok]
        g = np.stack([(f[v + sz] - f[v - sz]) * np.float32(0.5 / h[0]),
                      (f[v + sy] - f[v - sy]) * np.float32(0.5 / h[1]),
                      (f[v + 1] - f[v - 1]) * np.float32(0.5 / h[2])], axis=1)
        height = f[v] - np.float32(background)
        for j in (0, 1):
            e = vec[:, :, j]
            ext = 1.0 / np.max(np.abs(e) * inv_h[None, :], axis=1)  # mm of one voxel along e (its box)
            # sharp across: a blurred tube of radius ~ one voxel curves by about its height
            # over the background per voxel^2; along a thick vessel's wall only noise curves
            keep = -w[:, j] * ext * ext > min_sharpness * height
            # a ridge, not the shoulder of a thicker object: the maximum along e (from the
            # gradient and the curvature) lies within max_shift_voxels of the centre
            shift = np.einsum("ij,ij->i", g, e) / w[:, j]
            keep &= np.abs(shift) <= max_shift_voxels * ext
            v, w, vec, g, height = v[keep], w[keep], vec[keep], g[keep], height[keep]
        out.reshape(-1)[v] = True
    return out


def _resolve_statistics(image, p: LevelSetParams, notes: list | None = None, *, volume=None,
                        info: dict | None = None):
    """``(m, sigma, threshold, t_below)``; ``t_below`` (see :func:`_otsu_chain`) is None unless estimated.

    ``image`` gives the statistics (the voxels of a statistics mask, or the volume); ``volume``
    (3-D) the spatial tests of the bone rule (:func:`_vessel_statistics`)."""
    m, sd, t = p.vessel_mean, p.vessel_sd, p.init_threshold
    k = math.sqrt(math.log(1.0 / p.balloon_tau))
    t_below = None
    if m is None or (sd is None and t is None):
        a, pad, share = _statistics_sample(image, 4_000_000)
        if pad is not None and notes is not None:
            notes.append(f"{share:.0%} of the voxels hold the padding value {pad:g}: left out of the intensity "
                         f"statistics")
        em, esd, et, t_below = _vessel_statistics(a, p.balloon_tau, notes=notes, info=info,
                                                  image=volume if volume is not None else image,
                                                  hu=pad is not None and pad <= AIR_HU[0] + 100.0)
        if m is None:
            m = em
            if t is None and sd is None:
                sd, t = esd, et
    if sd is None:
        sd = (m - t) / k if t is not None and m > t else None
        if sd is None:
            raise InputError(f"levelset.init_threshold={t} must be below vessel_mean={m} to estimate vessel_sd")
    if t is None:
        t = m - sd * k
    return float(m), float(sd), float(t), t_below


# --------------------------------------------------------------------------- edge map
def edge_map(image: np.ndarray, spacing_zyx, *, sd_mm: float, init_mask: np.ndarray | None = None):
    """Normalised edge map ``E = |grad (G_sd * I)| / E_ref``, ``(nz, ny, nx) float32``.

    ``E_ref`` is the 90th percentile of ``|grad|`` on the boundary of ``init_mask``
    (or over the whole volume when it is None), so ``E`` is ~1 on vessel walls.
    Returns ``(E, E_ref)``.
    """
    from ._filters import gaussian_mm, gradient_magnitude_mm

    sm = gaussian_mm(image, sd_mm, spacing_zyx)
    g = gradient_magnitude_mm(sm, spacing_zyx)
    del sm
    if init_mask is not None and init_mask.any():
        from scipy import ndimage as ndi

        boundary = init_mask & ~ndi.binary_erosion(init_mask)
        vals = g[boundary]
    else:
        vals = g.reshape(-1)[:: max(1, g.size // 2_000_000)]
    ref = float(np.percentile(vals, 90)) if vals.size else 0.0
    if not ref > 0:
        ref = float(g.max()) or 1.0
    g *= np.float32(1.0 / ref)
    return g, ref


# --------------------------------------------------------------------------- reference step
def levelset_step_numpy(phi, image, edge, spacing_zyx, *, mean, sd, tau, w_balloon, w_advect, w_curv,
                        adv_len, dt, clamp_mm):
    """One explicit step on the whole array (NumPy reference of the Warp kernel).

    All arrays ``(nz, ny, nx)``; returns the new ``phi`` (float64) and the number of
    voxels that changed side.
    """
    f = np.asarray(phi, dtype=np.float64)
    h = np.asarray(spacing_zyx, dtype=np.float64)
    pad = np.pad(f, 1, mode="edge")

    def sh(dz, dy, dx):
        nz, ny, nx = f.shape
        return pad[1 + dz:1 + dz + nz, 1 + dy:1 + dy + ny, 1 + dx:1 + dx + nx]

    c = f
    dm = [(c - sh(-1, 0, 0)) / h[0], (c - sh(0, -1, 0)) / h[1], (c - sh(0, 0, -1)) / h[2]]
    dp = [(sh(1, 0, 0) - c) / h[0], (sh(0, 1, 0) - c) / h[1], (sh(0, 0, 1) - c) / h[2]]
    g = [0.5 * (a + b) for a, b in zip(dm, dp)]
    pzz, pyy, pxx = [(dp[i] - dm[i]) / h[i] for i in range(3)]
    pzy = (sh(1, 1, 0) - sh(1, -1, 0) - sh(-1, 1, 0) + sh(-1, -1, 0)) / (4 * h[0] * h[1])
    pzx = (sh(1, 0, 1) - sh(1, 0, -1) - sh(-1, 0, 1) + sh(-1, 0, -1)) / (4 * h[0] * h[2])
    pyx = (sh(0, 1, 1) - sh(0, 1, -1) - sh(0, -1, 1) + sh(0, -1, -1)) / (4 * h[1] * h[2])
    gz, gy, gx = g
    g2 = gz * gz + gy * gy + gx * gx
    gn = np.sqrt(g2)
    with np.errstate(divide="ignore", invalid="ignore"):
        hnum = (pyy + pxx) * gz ** 2 + (pzz + pxx) * gy ** 2 + (pzz + pyy) * gx ** 2 \
            - 2 * (gz * gy * pzy + gz * gx * pzx + gy * gx * pyx)
        hmean = 0.5 * hnum / (g2 * gn)
        knum = gz ** 2 * (pyy * pxx - pyx ** 2) + gy ** 2 * (pzz * pxx - pzx ** 2) + gx ** 2 * (pzz * pyy - pzy ** 2) \
            + 2 * gz * gy * (pzx * pyx - pzy * pxx) + 2 * gy * gx * (pzy * pzx - pyx * pzz) \
            + 2 * gz * gx * (pzy * pyx - pzx * pyy)
        kg = knum / (g2 * g2)
        kmin = hmean - np.sqrt(np.maximum(hmean ** 2 - kg, 0))
    kmin = np.where(gn > 1e-6, kmin, 0.0)
    img = np.asarray(image, dtype=np.float64)
    p = w_balloon * (np.exp(-((img - mean) ** 2) / sd ** 2) - tau)
    grow = sum(np.maximum(a, 0) ** 2 + np.minimum(b, 0) ** 2 for a, b in zip(dm, dp))
    shrink = sum(np.minimum(a, 0) ** 2 + np.maximum(b, 0) ** 2 for a, b in zip(dm, dp))
    gu = np.where(p > 0, grow, shrink)
    e = np.pad(np.asarray(edge, dtype=np.float64), 1, mode="edge")
    nz, ny, nx = f.shape
    v = [adv_len * (e[2:, 1:-1, 1:-1] - e[:-2, 1:-1, 1:-1]) / (2 * h[0]),
         adv_len * (e[1:-1, 2:, 1:-1] - e[1:-1, :-2, 1:-1]) / (2 * h[1]),
         adv_len * (e[1:-1, 1:-1, 2:] - e[1:-1, 1:-1, :-2]) / (2 * h[2])]
    vn = np.sqrt(sum(a * a for a in v))
    scale = np.where(vn > 1, 1 / np.maximum(vn, 1e-30), 1.0)
    v = [a * scale for a in v]
    adv = sum(np.where(v[i] > 0, v[i] * dm[i], v[i] * dp[i]) for i in range(3))
    dphi = -p * np.sqrt(gu) - w_advect * adv + w_curv * kmin * gn
    new = np.clip(c + dt * dphi, -clamp_mm, clamp_mm)
    flips = int(np.count_nonzero((new < 0) != (c < 0)))
    return new, flips


# --------------------------------------------------------------------------- driver
def _time_step(p: LevelSetParams, h_min: float) -> float:
    speed = p.balloon_weight * max(1.0 - p.balloon_tau, p.balloon_tau) + p.advection_weight * math.sqrt(3.0)
    dt = p.cfl * h_min / max(speed, 1e-6)
    if p.curvature_weight_mm > 0:
        dt = min(dt, 0.9 * h_min * h_min / (6.0 * p.curvature_weight_mm))
    return dt


def segment_levelset(image: np.ndarray, spacing_zyx, params: LevelSetParams = LevelSetParams(), *,
                     init_mask: np.ndarray | None = None, statistics_mask: np.ndarray | None = None,
                     noise_region: np.ndarray | None = None, seeds_zyx=None, seed_reach_mm: float | None = None,
                     seed_names=None, progress=None) -> LevelSetResult:
    """Segment vessels by the level set of §2.1.2.

    Parameters
    ----------
    image : (nz, ny, nx) array
        Enhanced intensities (not modified).
    spacing_zyx : (3,) float, mm
        Voxel size in array-axis order.
    params : LevelSetParams
    init_mask : (nz, ny, nx) bool, optional
        Initial inside region; default ``image >= init_threshold``.
    statistics_mask : (nz, ny, nx) bool, optional
        Voxels the intensity statistics (``m``, ``sigma``, threshold, background) are
        estimated from; default all. The cleaning stage's ``keep``: what it filled in is
        not data.
    noise_region : (nz, ny, nx) bool, optional
        Voxels whose noise differs from the rest's: the ones the enhancement changed (it
        diffuses only near vessel-bright voxels). The thin-vessel completion estimates the
        background noise in each part separately. Default: one part.
    seeds_zyx : (k, 3) float, array index units (z, y, x), optional
        Seed points: the contour starts from the initial regions that hold a seed (or lie
        within ``seed_reach_mm`` of one), and only the segmented components that hold one are
        kept (:func:`seeded_components`). Default: everything.
    seed_reach_mm : float, optional
        How far from a seed its vessel may be (mm); default ``max(5 mm, 3 voxels)``.
    seed_names : list of str, optional
        How errors name the seeds (default: their array indices).
    progress : callable(n_done, n_total), optional
        Called after each batch of steps.

    Returns
    -------
    LevelSetResult
    """
    from . import _levelset_kernels as K
    from ._warp import get_warp, launch, resolve_device

    t0 = time.perf_counter()
    img = np.ascontiguousarray(image, dtype=np.float32)
    if img.ndim != 3:
        raise VolumeError(f"image has shape {img.shape}; expected a 3-D array (z, y, x)")
    h = np.asarray(spacing_zyx, dtype=np.float64).reshape(3)
    h_min = float(h.min())
    stats_img = img
    if statistics_mask is not None:
        sm = np.asarray(statistics_mask, dtype=bool)
        if sm.shape != img.shape or not sm.any():
            raise InputError(f"statistics_mask: expected a non-empty bool array of shape {img.shape}")
        stats_img = img[sm]
    notes, stat_info = [], {}
    m, sd, thr, t_below = _resolve_statistics(stats_img, params, notes, volume=img, info=stat_info)
    if init_mask is None:
        init_mask = img >= thr
        if "upper_cut" in stat_info:        # bone: not a seed of the contour
            init_mask &= img <= np.float32(stat_info["upper_cut"])
    else:
        init_mask = np.asarray(init_mask, dtype=bool)
    seed_info = {}
    if seeds_zyx is not None and len(seeds_zyx):
        reach = float(seed_reach_mm) if seed_reach_mm is not None else max(5.0, 3.0 * float(h.max()))
        init_mask, seed_info = seeded_components(init_mask, seeds_zyx, h, reach_mm=reach, what="initial region",
                                                  names=seed_names)
    n_init = int(np.count_nonzero(init_mask))
    if n_init == 0:
        raise VolumeError(f"no voxel reaches the level-set initial threshold {thr:g} "
                          f"(intensities {float(img.min()):g}..{float(img.max()):g}); nothing is segmented")
    wp = get_warp()
    device = resolve_device(params.device)
    clamp = float(params.band_voxels) * h_min
    dt = _time_step(params, h_min)
    shape = img.shape
    nb = tuple((s + K.BS - 1) // K.BS for s in shape)

    with wp.ScopedDevice(device):
        w_img = wp.array(img, dtype=wp.float32)
        w_edge, edge_ref = _edge_map_warp(w_img, h, params.edge_sd_mm, init_mask, device)
        t_prep = time.perf_counter() - t0
        w_side = wp.array(np.ascontiguousarray(init_mask, dtype=np.uint8), dtype=wp.uint8)
        w_phi = wp.empty(shape, dtype=wp.float32)
        launch(K.fill_from_mask, shape[0] * shape[1], [K.BS, w_side, clamp, w_phi], device, align=1)
        w_phi2 = wp.clone(w_phi)
        w_dist = wp.full(shape, clamp * 4.0, dtype=wp.float32)
        w_prev = wp.full(shape, clamp * 4.0, dtype=wp.float32)  # phi of the previous re-initialisation
        hv = wp.vec3(*[float(v) for v in h])
        h_max = float(h.max())
        steps_len = [math.sqrt((c >> 2 & 1) * h[0] ** 2 + (c >> 1 & 1) * h[1] ** 2 + (c & 1) * h[2] ** 2)
                     for c in range(8)]
        w_steps = wp.array(np.array(steps_len, np.float32), dtype=wp.float32)
        # in-place passes propagate the distance at least one voxel each: enough to rebuild
        # the band out to its half width less one voxel; between re-initialisations the front
        # moves at most reinit_every * dt * (w_b (1 - tau) + w_a) (< 2 voxels with the
        # defaults: 6 steps of at most 0.32 voxel), the rest is clamped
        n_chamfer = max(2, int(math.ceil(clamp / h_min)) - 1)

        # blocks touching the initial boundary
        mb = np.zeros(tuple(n * K.BS for n in nb), bool)
        mb[:shape[0], :shape[1], :shape[2]] = init_mask
        b_any = mb.reshape(nb[0], K.BS, nb[1], K.BS, nb[2], K.BS).any(axis=(1, 3, 5))
        mb[:shape[0], :shape[1], :shape[2]] = ~init_mask
        b_any_out = mb.reshape(nb[0], K.BS, nb[1], K.BS, nb[2], K.BS).any(axis=(1, 3, 5))
        del mb
        active = _dilate_blocks(b_any & b_any_out)

        state = {"blocks": None, "n": 0, "near": 0, "work": 0}
        band_all = np.zeros(nb, bool)  # blocks holding band voxels (as of their last re-initialisation)
        near_all = np.zeros(nb, np.int64)  # voxels next to the zero level per block
        eps = float(params.freeze_voxels) * h_min

        def set_blocks(flags):
            coords = np.argwhere(flags).astype(np.int32)
            state["n"] = len(coords)
            state["blocks"] = wp.array(coords, dtype=wp.vec3i) if len(coords) else None

        def reinit(track=True, near_mm=None):
            """Re-initialise the current blocks; the next ones are the band blocks next to a moving one."""
            n = state["n"]
            if n == 0:
                return
            bl = state["blocks"]
            launch(K.interface_distance, n * 64, [K.BS, bl, w_phi, hv, clamp * 4.0,
                                                  2.0 * h_max if near_mm is None else near_mm, w_dist], device)
            for _ in range(n_chamfer):
                launch(K.chamfer_relax, n * 64, [K.BS, bl, w_steps, clamp, w_dist], device)
            flag = wp.zeros(n, dtype=wp.int32)
            near = wp.zeros(n, dtype=wp.int32)
            moved = wp.zeros(n, dtype=wp.float32)
            launch(K.apply_distance, n * 64, [K.BS, bl, w_dist, clamp, clamp * 0.999, hv, w_phi, w_prev, w_phi2,
                                              flag, near, moved], device)
            fl = flag.numpy().astype(bool)
            moving = moved.numpy() > eps if track else np.ones(n, bool)
            c = bl.numpy()
            band_all[c[:, 0], c[:, 1], c[:, 2]] = fl
            near_all[c[:, 0], c[:, 1], c[:, 2]] = near.numpy()
            state["near"] = int(near_all.sum())
            grid = np.zeros(nb, bool)
            mv = moving & fl
            grid[c[mv, 0], c[mv, 1], c[mv, 2]] = True
            # a block whose front moved, with its neighbours (the front may enter them) as far
            # as the band reaches; blocks where nothing moves are left as they are
            set_blocks(_dilate_blocks(grid) & _dilate_blocks(band_all))

        set_blocks(active)
        reinit(track=False, near_mm=2.0 * clamp)  # phi is +-clamp from the mask: look at every voxel
        history: list[int] = []  # voxels that changed side per window
        it = 0
        window = max(1, int(params.stop_window))
        since = 0
        converged = False
        n_iter = int(params.iterations)
        inv_sd2 = 1.0 / (sd * sd)
        while it < n_iter:
            if state["n"] == 0:
                converged = True  # nothing moves any more
                break
            n = state["n"]
            bl = state["blocks"]
            flips = wp.zeros(n, dtype=wp.int32)  # side flips per step (oscillations included)
            steps = min(int(params.reinit_every), n_iter - it)
            for _ in range(steps):
                launch(K.levelset_step, n * 64,
                       [K.BS, bl, w_phi, w_img, w_edge, hv, m, inv_sd2, params.balloon_tau, params.balloon_weight,
                        params.advection_weight, params.curvature_weight_mm, h_min / edge_ref, dt, clamp, w_phi2,
                        flips],
                       device)
                w_phi, w_phi2 = w_phi2, w_phi
                it += 1
                state["work"] += n
            since += steps
            if since >= window and it < n_iter:
                # net change of the segmentation over the window (same phase of the re-initialisation)
                changed = wp.zeros(n, dtype=wp.int32)
                launch(K.side_changes, n * 64, [K.BS, bl, w_phi, w_side, changed], device)
                history.append(int(changed.numpy().sum()))
                since = 0
            reinit()
            if progress is not None:
                progress(it, n_iter)
            if since == 0 and history and history[-1] <= params.stop_fraction * state["near"]:
                converged = True
                break
        phi = w_phi.numpy()
    topo = {}
    if params.keep_topology:
        topo = _keep_initial_topology(phi, init_mask, h, min_loop_mm=float(params.keep_loops_mm))
    thin = {}
    if params.thin_vessel_sd:
        upper = m + sd * math.sqrt(math.log(1.0 / params.balloon_tau))  # eq. (1) is negative above it
        thin = _add_thin_vessels(phi, img, h, thr, upper, float(params.thin_vessel_sd),
                                 int(params.thin_vessel_min_voxels), statistics_mask, noise_region, t_below)
    if seed_info:
        keep, kept = seeded_components(phi < 0, seeds_zyx, h, reach_mm=reach, what="segmentation", names=seed_names)
        dropped = (phi < 0) & ~keep
        phi[dropped] = np.float32(clamp)
        seed_info.update({"dropped_voxels": int(np.count_nonzero(dropped)),
                          "segmentation_components": kept["of_components"],
                          "kept_components": len(kept["components"])})
        del keep, dropped
    if progress is not None:
        progress(n_iter, n_iter)
    report = {
        "vessel_mean": m, "vessel_sd": sd, "init_threshold": thr, "edge_ref": edge_ref,
        "time_step": dt, "band_mm": clamp, "iterations": it, "converged": converged,
        "init_voxels": n_init, "side_changes_per_window": history, "inside_voxels": int(np.count_nonzero(phi < 0)),
        "active_blocks_final": int(state["n"]), "block_steps": int(state["work"]), "device": device,
        "seconds_prepare": round(t_prep, 3), "seconds_total": round(time.perf_counter() - t0, 3),
        "statistics_notes": notes, **topo, **thin, **({"seeds": seed_info} if seed_info else {}),
    }
    return LevelSetResult(phi, m, sd, thr, it, converged, report)


def _simple_tables():
    from .skeleton import simple_point_tables

    adj26, adj6, n18, face6 = simple_point_tables()
    return [int(v) for v in adj26], [int(v) for v in adj6], n18, face6


def _flood(start: int, allowed: int, adj) -> int:
    """Bits of ``allowed`` reachable from bit set ``start`` through ``adj``."""
    reached = start
    frontier = start
    while frontier:
        grow = 0
        f = frontier
        while f:
            b = f & -f
            grow |= adj[b.bit_length() - 1]
            f ^= b
        grow &= allowed & ~reached
        reached |= grow
        frontier = grow
    return reached


def _is_simple(cube_bits: int, tables) -> bool:
    """Simple-point test of the centre of a 3x3x3 cube given as 27 bits (bit 13 the centre):
    one 26-component of object among the 26 neighbours, one 6-component of background in N18
    that touches a face neighbour (Malandain & Bertrand's topological numbers)."""
    adj26, adj6, n18, face6 = tables
    obj = cube_bits & ~(1 << 13) & ((1 << 27) - 1)
    if not obj:
        return False
    low = obj & -obj
    if _flood(low, obj, adj26) != obj:
        return False
    bg = ~cube_bits & n18
    faces = bg & face6
    if not faces:
        return False
    low = faces & -faces
    comp = _flood(low, bg, adj6)
    return (faces & ~comp) == 0


def _cell_masks():
    """Bit masks (27-bit cube, bit ``9 (dz+1) + 3 (dy+1) + (dx+1)``) of the neighbours that share
    each vertex (7 voxels), edge (3) and face (1) of the centre voxel's closed cube."""
    def bit(dz, dy, dx):
        return 1 << ((dz + 1) * 9 + (dy + 1) * 3 + (dx + 1))

    offs = [(dz, dy, dx) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dz, dy, dx) != (0, 0, 0)]
    verts, edges, faces = [], [], []
    for cz in (-1, 1):
        for cy in (-1, 1):
            for cx in (-1, 1):   # a corner: the neighbours whose offsets lie between 0 and it
                verts.append(sum(bit(*o) for o in offs if all(v in (0, c) for v, c in zip(o, (cz, cy, cx)))))
    for axis in range(3):        # an edge along `axis`: offsets 0 on that axis, a corner on the others
        others = [a for a in range(3) if a != axis]
        for c0 in (-1, 1):
            for c1 in (-1, 1):
                m = 0
                for o in offs:
                    if o[axis] == 0 and o[others[0]] in (0, c0) and o[others[1]] in (0, c1):
                        m |= bit(*o)
                edges.append(m)
    for o in offs:
        if sum(abs(v) for v in o) == 1:
            faces.append(bit(*o))
    return verts, edges, faces


def _euler_gain(cube_bits: int, cells) -> int:
    """Change of the Euler characteristic (26-connected object of closed unit cubes) when the
    centre voxel joins the object: ``1 - chi(its cube's boundary shared with the object)``."""
    verts, edges, faces = cells
    shared = (sum(1 for m in verts if cube_bits & m) - sum(1 for m in edges if cube_bits & m)
              + sum(1 for m in faces if cube_bits & m))
    return 1 - shared


def _keep_initial_topology(phi: np.ndarray, init_mask: np.ndarray, h, *, min_loop_mm: float = 0.0) -> dict:
    """Give ``phi`` (in place) back the loops and components of the initial region that the
    evolution broke, and take out the loops it closed.

    Removals: the initial voxels now outside (in components that still hold an inside voxel)
    are added back and removed again one at a time in decreasing ``phi`` (farthest outside
    first), each only when simple in the current object; a removal re-queues its neighbours.
    The ones left are bridges of the initial topology: ``phi = -h_min / 2`` there and at most
    ``+h_min / 2`` at their outside neighbours (a tube one voxel wide).

    Additions: the voxels the evolution added to the initial region are added again, in
    increasing ``phi`` (deepest first, so the growth runs outward from the front), each only
    when it closes no loop (the first Betti number, from the local change of the Euler
    characteristic and the global components it joins, does not grow); merging components
    is allowed. A refused voxel gets ``phi = +h_min / 2``; its neighbours are re-queued.
    """
    import heapq

    from scipy import ndimage as ndi

    t0 = time.perf_counter()
    h = np.asarray(h, float).reshape(3)
    h_min = float(h.min())
    inside = phi < 0
    lost = init_mask & ~inside
    gained = inside & ~init_mask
    if not inside.any() or not (lost.any() or gained.any()):
        return {}
    st = np.ones((3, 3, 3), bool)
    if lost.any():
        lab, n = ndi.label(init_mask, structure=st)
        alive = np.zeros(n + 1, bool)
        alive[np.unique(lab[inside])] = True
        alive[0] = False
        lost &= alive[lab]
        del lab
    if not (lost.any() or gained.any()):     # what was lost was whole components, now gone
        return {}
    box = _bbox_of(lost | gained, inside.shape, pad=2)
    obj = np.pad(inside[box] | lost[box], 1)
    ph = np.pad(phi[box], 1)
    tables = _simple_tables()
    weights = (1 << np.arange(27, dtype=np.int64)).reshape(3, 3, 3)
    # ---- removals: what holds the initial topology stays
    cand = np.pad(lost[box], 1)
    heap = [(-float(ph[tuple(v)]), int(v[0]), int(v[1]), int(v[2])) for v in np.argwhere(cand)]
    heapq.heapify(heap)
    while heap:
        _, z, y, x = heapq.heappop(heap)
        if not cand[z, y, x]:
            continue
        if not _is_simple(int(weights[obj[z - 1:z + 2, y - 1:y + 2, x - 1:x + 2]].sum()), tables):
            continue
        obj[z, y, x] = False
        cand[z, y, x] = False
        for v in np.argwhere(cand[z - 1:z + 2, y - 1:y + 2, x - 1:x + 2]) + (z - 1, y - 1, x - 1):
            heapq.heappush(heap, (-float(ph[tuple(v)]), int(v[0]), int(v[1]), int(v[2])))
    keep = cand[1:-1, 1:-1, 1:-1].copy()
    n_short = 0
    if keep.any() and min_loop_mm > 0:
        # a bridge that only closes a short loop (noise in bright tissue, a few voxels round)
        # goes; one that holds a component together, or a long loop, stays
        drop = _short_loop_bridges(obj[1:-1, 1:-1, 1:-1] & ~keep, keep, h, min_loop_mm)
        n_short = int(np.count_nonzero(drop))
        keep &= ~drop
        obj[1:-1, 1:-1, 1:-1] &= ~drop
    # ---- additions: no new loop
    add = np.pad(gained[box], 1)
    obj &= ~add
    _add_without_loops(obj, add, ph, allow_new=False)
    out = add[1:-1, 1:-1, 1:-1] & ~obj[1:-1, 1:-1, 1:-1]
    half = np.float32(0.5 * h_min)
    sub = phi[box]
    n_keep = int(np.count_nonzero(keep))
    if n_keep:
        ring = ndi.binary_dilation(keep, structure=st) & (sub >= 0) & ~keep
        sub[ring] = np.minimum(sub[ring], half)
        sub[keep] = -half
    n_out = int(np.count_nonzero(out))
    if n_out:
        sub[out] = np.maximum(sub[out], half)
    return {"topology_lost_voxels": int(np.count_nonzero(lost)), "topology_bridge_voxels": n_keep,
            "topology_short_loop_voxels": n_short,
            "topology_gained_voxels": int(np.count_nonzero(gained)), "topology_refused_voxels": n_out,
            "topology_seconds": round(time.perf_counter() - t0, 3)}


def _short_loop_bridges(obj: np.ndarray, bridges: np.ndarray, h, min_loop_mm: float) -> np.ndarray:
    """The bridge components (26-connected) whose object neighbours are joined, without them,
    by a path through ``obj`` shorter than ``min_loop_mm`` (geodesic, mm): they close a short
    loop only. Bridges between parts that are apart (another component, a long way round) are
    not returned."""
    from scipy import ndimage as ndi
    from skimage.graph import MCP_Geometric

    st = np.ones((3, 3, 3), bool)
    lab, n = ndi.label(bridges, structure=st)
    out = np.zeros_like(bridges)
    reach = np.ceil(min_loop_mm / h).astype(int) + 2
    for k, sl in enumerate(ndi.find_objects(lab), start=1):
        lo = np.maximum([s.start for s in sl] - reach, 0)
        hi = np.minimum([s.stop for s in sl] + reach, obj.shape)
        box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
        if np.prod(hi - lo) > 8_000_000:
            continue          # too far round to measure cheaply (a very fine grid): kept
        bk = lab[box] == k
        o = obj[box]
        touch = ndi.binary_dilation(bk, structure=st) & o
        groups, ng = ndi.label(touch, structure=st)
        if ng < 2:
            continue
        costs = np.where(o, 1.0, np.inf)
        mcp = MCP_Geometric(costs, fully_connected=True, sampling=tuple(float(v) for v in h))
        cum, _ = mcp.find_costs([tuple(int(c) for c in v) for v in np.argwhere(groups == 1)])
        if all(float(cum[groups == j].min()) < min_loop_mm for j in range(2, ng + 1)):
            out[box] |= bk            # every part it touches is a short way round from the first
    return out


def _add_without_loops(obj: np.ndarray, add: np.ndarray, order: np.ndarray, *, allow_new: bool) -> None:
    """Add the voxels of ``add`` to ``obj`` (in place, bool, padded by one voxel of background),
    in increasing ``order``, each only when it closes no loop: the first Betti number's change,
    ``(1 - components joined) - (local change of the Euler characteristic)``, is not positive.
    A voxel touching no object voxel waits for a neighbour (re-queued when one is added), or
    with ``allow_new`` starts a component of its own."""
    import heapq

    from scipy import ndimage as ndi

    lab, n = ndi.label(obj, structure=np.ones((3, 3, 3), bool))
    parent = list(range(n + 1))

    def root(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    cells = _cell_masks()
    weights = (1 << np.arange(27, dtype=np.int64)).reshape(3, 3, 3)
    heap = [(float(order[tuple(v)]), int(v[0]), int(v[1]), int(v[2])) for v in np.argwhere(add & ~obj)]
    heapq.heapify(heap)
    while heap:
        _, z, y, x = heapq.heappop(heap)
        if obj[z, y, x]:
            continue
        nb = lab[z - 1:z + 2, y - 1:y + 2, x - 1:x + 2]
        roots = sorted({root(int(v)) for v in nb[nb > 0]})
        if not roots:
            if not allow_new:
                continue      # not touching the object yet: a neighbour's addition re-queues it
            parent.append(len(parent))
            roots = [len(parent) - 1]
        else:
            cube = int(weights[obj[z - 1:z + 2, y - 1:y + 2, x - 1:x + 2]].sum())
            if (1 - len(roots)) - _euler_gain(cube, cells) > 0:
                continue      # it would close a loop
        obj[z, y, x] = True
        for r in roots[1:]:
            parent[r] = roots[0]
        lab[z, y, x] = roots[0]
        for v in np.argwhere(add[z - 1:z + 2, y - 1:y + 2, x - 1:x + 2] & ~obj[z - 1:z + 2, y - 1:y + 2, x - 1:x + 2]) \
                + (z - 1, y - 1, x - 1):
            heapq.heappush(heap, (float(order[tuple(v)]), int(v[0]), int(v[1]), int(v[2])))


def _bbox_of(mask: np.ndarray, shape, pad: int):
    idx = np.argwhere(mask)
    lo = np.maximum(idx.min(axis=0) - pad, 0)
    hi = np.minimum(idx.max(axis=0) + pad + 1, shape)
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))


def seeded_components(mask: np.ndarray, seeds_zyx, spacing_zyx, *, reach_mm: float, what: str = "segmentation",
                      names=None):
    """The 26-connected components of ``mask`` that hold a seed, or lie within ``reach_mm`` of one.

    Parameters
    ----------
    mask : (nz, ny, nx) bool
    seeds_zyx : (k, 3) float, array index units (z, y, x)
    spacing_zyx : (3,) float, mm
    reach_mm : float
        A seed off its vessel (a click beside the lumen) takes the component nearest to it
        within this distance.
    what : str
        Named in the error.
    names : list of str, optional
        The seeds as the errors name them (default: their array indices).

    Returns
    -------
    keep : (nz, ny, nx) bool
    info : dict
        ``components`` (labels kept) and per seed its distance to the component (mm).

    Raises
    ------
    InputError
        A seed with no voxel of ``mask`` within ``reach_mm``.
    """
    from scipy import ndimage as ndi

    from .errors import InputError

    mask = np.asarray(mask, bool)
    h = np.asarray(spacing_zyx, float).reshape(3)
    seeds = np.asarray(seeds_zyx, float).reshape(-1, 3)
    lab, n = ndi.label(mask, structure=np.ones((3, 3, 3), bool))
    r = np.ceil(reach_mm / h).astype(int)
    keep_labels, dists = set(), []
    for k, s in enumerate(seeds):
        name = names[k] if names is not None else f"seed at index (z, y, x) {np.round(s, 1).tolist()}"
        c = np.rint(s).astype(int)
        lo = np.maximum(c - r, 0)
        hi = np.minimum(c + r + 1, mask.shape)
        if np.any(hi <= lo):
            raise InputError(f"{name}: outside the volume")
        sub = lab[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        idx = np.argwhere(sub > 0)
        if not len(idx):
            raise InputError(f"{name}: no voxel of the {what} within "
                             f"{reach_mm:g} mm (place the seed inside a vessel)")
        d = np.linalg.norm((idx + lo - s) * h, axis=1)
        j = int(np.argmin(d))
        if d[j] > reach_mm:
            raise InputError(f"{name}: the nearest voxel of the {what} is "
                             f"{d[j]:.3g} mm away (more than {reach_mm:g} mm; place the seed inside a vessel)")
        keep_labels.add(int(sub[tuple(idx[j])]))
        dists.append(round(float(d[j]), 3))
    sel = np.zeros(n + 1, bool)
    sel[list(keep_labels)] = True
    return sel[lab], {"components": sorted(keep_labels), "of_components": int(n), "seed_distance_mm": dists}


def _add_thin_vessels(phi: np.ndarray, img: np.ndarray, h, threshold: float, upper: float, k: float,
                      min_voxels: int, stats_mask: np.ndarray | None, noise_region: np.ndarray | None,
                      t_below: float | None) -> dict:
    """Join the thin-vessel ridges to ``phi`` in place (one-voxel tubes); returns report entries.

    The background noise is estimated separately inside and outside ``noise_region`` (the
    voxels the diffusion changed: its noise is lower than the data's), each part with its
    own floor; voxels brighter than ``upper`` (where eq. (1) shrinks the contour: brighter than
    any vessel, bone) are not examined. A ridge voxel gets ``phi = -h_min / 2`` and its outside neighbours at most
    ``+h_min / 2``, so the zero level passes halfway between them (S0 and the radius stage
    see a tube one voxel wide).
    """
    from scipy import ndimage as ndi

    t0 = time.perf_counter()
    inside = phi < 0
    step = max(1, img.size // 2_000_000)
    flat = img.reshape(-1)[::step]

    def sample(mask):  # a strided sample of the voxels of mask (None: all)
        return flat if mask is None else flat[np.asarray(mask, bool).reshape(-1)[::step]]

    if t_below is None:
        vals = sample(stats_mask).astype(np.float64)
        pad = _padding_value(img, vals) if stats_mask is None else None
        t_below, _t, _sel = _otsu_chain(vals[vals != pad] if pad is not None else vals, 0.15)
    t_below = t_below if t_below < threshold else float(img.min())
    too_bright = img > np.float32(upper)
    parts = [None] if noise_region is None else [np.asarray(noise_region, bool), ~np.asarray(noise_region, bool)]
    ridge = np.zeros(img.shape, bool)
    rep = {"thin_vessel_parts": []}
    for part in parts:
        sel = stats_mask if part is None else (part if stats_mask is None else part & stats_mask)
        values = sample(sel)
        if values.size < 64:
            continue
        bg, noise = estimate_background(values, threshold=threshold, below=t_below)
        floor = bg + k * noise
        rep["thin_vessel_parts"].append({"sampled_voxels": int(values.size), "background": bg,
                                         "noise_sd": noise, "floor": floor})
        if not (noise > 0 and floor < float(img.max())):
            continue  # a constant part (a fill) has nothing to find
        excl = inside | too_bright if part is None else inside | too_bright | ~part
        ridge |= thin_vessel_ridges(img, h, floor=floor, background=bg, exclude=excl)
        del excl
    del too_bright
    n_ridge = int(np.count_nonzero(ridge))
    n = 0
    if n_ridge:
        idx = np.argwhere(ridge)
        lo = np.maximum(idx.min(axis=0) - 1, 0)
        hi = np.minimum(idx.max(axis=0) + 2, phi.shape)
        del idx
        box = tuple(slice(a, b) for a, b in zip(lo, hi))
        r = ridge[box]
        if min_voxels > 1:
            # a vessel is a chain of ridge voxels; noise passes the test at isolated voxels
            lab, n_lab = ndi.label(r, structure=np.ones((3, 3, 3), bool))
            size = np.bincount(lab.reshape(-1), minlength=n_lab + 1)
            size[0] = 0
            r = size[lab] >= min_voxels
            del lab
        n = int(np.count_nonzero(r))
        half = np.float32(0.5 * float(np.min(h)))
        sub = phi[box]
        # the 26 neighbours of the ridge voxels (index arithmetic: the ridge is sparse)
        rz, ry, rx = np.nonzero(r)
        for dz in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    if dz == dy == dx == 0:
                        continue
                    z, y, x = rz + dz, ry + dy, rx + dx
                    ok = (z >= 0) & (z < r.shape[0]) & (y >= 0) & (y < r.shape[1]) & (x >= 0) & (x < r.shape[2])
                    z, y, x = z[ok], y[ok], x[ok]
                    out = sub[z, y, x] >= 0  # outside (not inside, not already a ridge voxel)
                    sub[z[out], y[out], x[out]] = np.minimum(sub[z[out], y[out], x[out]], half)
        sub[r] = -half
    rep.update({"thin_vessel_ridge_voxels": n_ridge, "thin_vessel_voxels": n,
                "thin_vessel_seconds": round(time.perf_counter() - t0, 3)})
    return rep


def _edge_map_warp(w_img, h, sd_mm: float, init_mask: np.ndarray, device: str):
    """``|grad (G_sd * I)|`` (per mm, not normalised) as a Warp array, and ``E_ref``.

    Computed on the blocks within two blocks of the initial contour's blocks (where the
    front can go before the band moves on; zero elsewhere, i.e. no advection there);
    ``E_ref`` as in :func:`edge_map`.
    """
    from scipy import ndimage as ndi

    from ._blocks import block_list, blocks_touching, dilate_blocks
    from ._warp import get_warp, launch
    from . import _filter_kernels as F
    from .enhance import gaussian_warp

    wp = get_warp()
    core = dilate_blocks(blocks_touching(init_mask), 2)
    b_edge = wp.array(block_list(core), dtype=wp.vec3i)
    b_gauss = wp.array(block_list(dilate_blocks(core, 1)), dtype=wp.vec3i)
    w_sm = wp.zeros(w_img.shape, dtype=wp.float32)
    w_tmp = wp.zeros(w_img.shape, dtype=wp.float32)
    gaussian_warp(w_img, sd_mm, h, out=w_sm, tmp=w_tmp, device=device, blocks=b_gauss)
    w_edge = w_tmp  # reuse: zero it, then fill the core blocks
    w_edge.zero_()
    launch(F.gradient_magnitude, b_edge.shape[0] * 64, [8, b_edge, w_sm, wp.vec3(*[float(v) for v in h]), 1.0, w_edge],
           device)
    del w_sm
    boundary = init_mask & ~ndi.binary_erosion(init_mask)
    e = w_edge.numpy()
    vals = e[boundary]
    ref = float(np.percentile(vals, 90)) if vals.size else 0.0
    if not ref > 0:
        ref = float(e.max()) or 1.0
    return w_edge, ref


def _dilate_blocks(flags: np.ndarray) -> np.ndarray:
    from scipy import ndimage as ndi

    if not flags.any():
        return flags
    return ndi.binary_dilation(flags, structure=np.ones((3, 3, 3), bool))


# --------------------------------------------------------------------------- S0
def zero_level_surface(phi: np.ndarray, volume, *, level: float = 0.0):
    """Marching-cubes surface of ``phi == level`` in physical millimetres (S0).

    Parameters
    ----------
    phi : (nz, ny, nx) float
        Level-set function on ``volume``'s grid (negative inside).
    volume : recon.volume.Volume
        Supplies spacing, origin and direction.

    Returns
    -------
    vertices : (n, 3) float64, mm (ITK/LPS)
    faces : (t, 3) int64, counter-clockwise seen from outside (outward normals)
    """
    from skimage.measure import marching_cubes

    f = np.asarray(phi, dtype=np.float32)
    inside = f < level
    if not inside.any():
        raise VolumeError("the segmentation is empty; there is no zero-level surface")
    # pad by one voxel of 'outside' so that the surface is closed at the volume border
    big = np.float32(max(abs(float(f.max())), abs(float(f.min())), 1.0))
    lo = np.argwhere(inside).min(axis=0)
    hi = np.argwhere(inside).max(axis=0) + 1
    lo = np.maximum(lo - 1, 0)
    hi = np.minimum(hi + 1, f.shape)
    sub = f[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    padded = np.pad(sub, 1, mode="constant", constant_values=big)
    # a corner on the level makes zero-area triangles (and cracks once they are dropped), and
    # one within float32 noise of it puts the vertices of its edges a few 1e-6 mm from the
    # corner and from each other, which merge in a float32 STL (edges with 4 faces): move
    # corners within 1e-3 voxel of the level to 1e-3 voxel from it, on their own side
    eps = np.float32(1e-3 * float(np.min(volume.spacing_zyx)))
    near = np.abs(padded - np.float32(level)) < eps
    padded[near] = np.where(padded[near] < level, np.float32(level) - eps, np.float32(level) + eps)
    # (skimage's ``mask`` argument leaves cracks here, so every cube of the box is visited)
    verts, faces, _n, _v = marching_cubes(padded, level=level, allow_degenerate=False)
    idx_zyx = verts + (lo - 1)[None, :]
    pts = volume.zyx_to_physical(idx_zyx)
    faces = faces.astype(np.int64)
    # orient outward: the enclosed signed volume must be positive
    tri = pts[faces]
    signed = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if signed < 0:
        faces = faces[:, ::-1].copy()
    return pts, faces
