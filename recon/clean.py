"""Cleaning by morphology (paper §2.1.1): remove the skin, sinuses, box walls and bone.

Off by default (the paper needs it for head CTA, not for its phantom).

* Body mask: voxels above ``body_threshold`` (when None: the lower threshold of a
  three-class Otsu, air | tissue | bright, i.e. anatomy against air), less the small connected pieces
  (noise in the air: under 1% of the largest piece), are closed by
  ``dilation_steps`` dilations to fill the cavities of the anatomy, then shrunk by
  ``erosion_steps`` erosions, more than the dilations, which strips the skin, the
  sinuses and (for the paper's phantom) the box walls. Each step is
  ``sample_size`` voxels of the smallest spacing (paper: 19 dilations, 26 erosions,
  sample size 0.25).
* Bone: voxels above ``bone_threshold`` are bone; the region within
  ``bone_erosion_steps`` steps of them (the bone-to-brain transition, as bright as the
  vessels) is eroded away from the body mask as well.

Voxels outside the cleaned mask are set to the volume's 1st intensity percentile. Beyond the
field of view is air (the mask is padded with it), so a body that the dilations grow up to the
border is still eroded from there.

With the paper's values (19 dilations, 26 erosions, sample size 0.25) the net erosion is
7 x 0.25 = 1.75 voxels, 1.05 mm at the paper's 0.6 mm voxels: that strips a skin or a wall
up to about 1 mm thick. The built-in phantom's box walls are 3 mm thick
(:data:`recon.phantom.WALL_MM`); read as whole voxels (``sample_size = 1``, the steps of §3.1
"a 19 pixel dilation step followed by a 26 erosion step") the net erosion is 7 voxels,
4.2 mm, which strips them and keeps tubes 3 mm or more inside the gel.
Dilations and erosions are Euclidean (distance maps with the voxel spacing), so
anisotropic voxels are handled.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .errors import InputError, VolumeError

__all__ = ["CleanParams", "clean"]


@dataclass(frozen=True)
class CleanParams:
    """Parameters of the morphological cleaning (paper §3.1).

    Attributes
    ----------
    enabled : bool
        Run the stage (default False).
    sample_size : float
        Size of one dilation/erosion step, in voxels of the smallest spacing (paper: 0.25).
    dilation_steps, erosion_steps : int
        Steps of the body mask closing (paper: 19 and 26).
    body_threshold : float or None
        Intensity above which a voxel is anatomy; None = the air/anatomy split (the lower
        threshold of a three-class Otsu).
    bone_threshold : float or None
        Intensity above which a voxel is bone; None = no bone removal.
    bone_erosion_steps : int
        Steps of the transition removed around bone.
    """

    enabled: bool = False
    sample_size: float = 0.25
    dilation_steps: int = 19
    erosion_steps: int = 26
    body_threshold: float | None = None
    bone_threshold: float | None = None
    bone_erosion_steps: int = 8

    def __post_init__(self):
        if not self.sample_size > 0:
            raise InputError(f"clean.sample_size={self.sample_size}: expected > 0 (voxels)")
        for name in ("dilation_steps", "erosion_steps", "bone_erosion_steps"):
            if int(getattr(self, name)) < 0:
                raise InputError(f"clean.{name}={getattr(self, name)}: expected >= 0")


def _within(mask: np.ndarray, radius_mm: float, h) -> np.ndarray:
    """Voxels within ``radius_mm`` of ``mask`` (Euclidean dilation)."""
    from scipy import ndimage as ndi

    if radius_mm <= 0 or not mask.any():
        return mask.copy()
    return ndi.distance_transform_edt(~mask, sampling=h) <= radius_mm


def _large_components(mask: np.ndarray, fraction: float = 0.01) -> np.ndarray:
    """The 26-connected components of ``mask`` of at least ``fraction`` of the largest one's size.

    Noise in the air above the body threshold is scattered voxels; dilated, they would fill
    the air around the body and leave the erosions nothing to erode from.
    """
    from scipy import ndimage as ndi

    lab, n = ndi.label(mask, structure=np.ones((3, 3, 3), bool))
    if n <= 1:
        return mask
    size = np.bincount(lab.reshape(-1), minlength=n + 1)
    size[0] = 0
    return (size >= fraction * size.max())[lab]


def clean(image: np.ndarray, spacing_zyx, params: CleanParams = CleanParams()):
    """Mask out skin, sinuses, walls and bone.

    Parameters
    ----------
    image : (nz, ny, nx) array
    spacing_zyx : (3,) float, mm
    params : CleanParams

    Returns
    -------
    cleaned : (nz, ny, nx) float32
    keep : (nz, ny, nx) bool
        Voxels kept.
    report : dict
    """
    t0 = time.perf_counter()
    img = np.asarray(image, dtype=np.float32)
    h = np.asarray(spacing_zyx, dtype=np.float64)
    p = params
    if not p.enabled:
        return img, np.ones(img.shape, bool), {"enabled": False}
    step_mm = p.sample_size * float(h.min())
    if p.body_threshold is None:
        from skimage.filters import threshold_multiotsu

        # anatomy against air: the lower of the three-class Otsu thresholds (air | soft
        # tissue, gel | the bright vessels, walls and bone), which neither splits the air's
        # noise when air fills most of the field of view nor the soft tissue from the bright
        sub = img.reshape(-1)[:: max(1, img.size // 4_000_000)].astype(np.float64)
        try:
            body_t = float(threshold_multiotsu(sub, classes=3, nbins=256)[0])
        except ValueError:
            raise VolumeError("clean: the intensities do not split into air, tissue and bright classes; "
                              "give clean.body_threshold") from None
    else:
        body_t = float(p.body_threshold)
    body = img > body_t
    if not body.any():
        raise VolumeError(f"clean.body_threshold={body_t:g}: no voxel is above it; nothing to clean")
    body = _large_components(body)
    # beyond the field of view is air: pad so that the dilations cannot fill the air margin
    # up to the border and leave the erosions nothing to erode from there
    dil_mm, ero_mm = p.dilation_steps * step_mm, p.erosion_steps * step_mm
    pad = [int(np.ceil(dil_mm / a)) + 1 if dil_mm > 0 else 0 for a in h]
    inner = tuple(slice(q, q + n) for q, n in zip(pad, body.shape))
    if any(pad):
        body = np.pad(body, [(q, q) for q in pad], mode="constant", constant_values=False)
    closed = _within(body, dil_mm, h)
    keep = ~_within(~closed, ero_mm, h)
    del closed
    keep = np.ascontiguousarray(keep[inner])
    bone_voxels = 0
    if p.bone_threshold is not None:
        bone = img > float(p.bone_threshold)
        bone_voxels = int(np.count_nonzero(bone))
        keep &= ~_within(bone, p.bone_erosion_steps * step_mm, h)
    fill = np.float32(np.percentile(img.reshape(-1)[:: max(1, img.size // 4_000_000)], 1))
    out = np.where(keep, img, fill).astype(np.float32)
    report = {"enabled": True, "body_threshold": body_t, "step_mm": step_mm, "bone_voxels": bone_voxels,
              "kept_voxels": int(np.count_nonzero(keep)), "fill_value": float(fill),
              "seconds": round(time.perf_counter() - t0, 3)}
    return out, keep, report
