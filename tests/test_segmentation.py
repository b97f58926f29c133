"""Enhancement, cleaning, level set and S0 (recon.enhance, recon.clean, recon.levelset)."""

import numpy as np
import pytest
from _vessel_volumes import distance_to_truth, straight_tube, torus, y_shape
from scipy import ndimage as ndi

from recon._filters import gaussian_mm
from recon.clean import CleanParams, clean
from recon.enhance import EnhanceParams, diffusion_step_numpy, enhance, gaussian_warp
from recon.errors import InputError, VolumeError
from recon.levelset import (LevelSetParams, estimate_vessel_statistics, levelset_step_numpy, segment_levelset,
                            zero_level_surface)
from recon.volume import Volume


# float32 kernels against float64 NumPy: relative rounding of the sums involved
KERNEL_RTOL = 1e-4


# ----------------------------------------------------------------------------- kernels vs NumPy
def test_levelset_kernel_matches_numpy(device):
    import warp as wp

    from recon import _levelset_kernels as K
    from recon._warp import launch

    rng = np.random.default_rng(0)
    shape = (19, 22, 27)
    h = np.array([0.6, 0.5, 0.7])
    z, y, x = np.indices(shape).astype(float)
    phi = np.sqrt(((z - 9) * h[0]) ** 2 + ((y - 11) * h[1]) ** 2 + ((x - 13) * h[2]) ** 2) - 4 + 0.3 * rng.normal(size=shape)
    phi = np.clip(phi, -2.0, 2.0).astype(np.float32)
    img = (rng.random(shape) * 200).astype(np.float32)
    edge = rng.random(shape).astype(np.float32)
    kw = dict(mean=120.0, sd=60.0, tau=0.2, w_balloon=1.0, w_advect=0.7, w_curv=0.3, adv_len=0.5, dt=0.1,
              clamp_mm=2.0)
    ref, ref_flips = levelset_step_numpy(phi, img, edge, h, **kw)
    nb = [(s + 7) // 8 for s in shape]
    blocks = np.argwhere(np.ones(nb, bool)).astype(np.int32)
    with wp.ScopedDevice(device):
        out = wp.zeros(shape, dtype=wp.float32)
        flips = wp.zeros(len(blocks), dtype=wp.int32)
        launch(K.levelset_step, len(blocks) * 64,
               [8, wp.array(blocks, dtype=wp.vec3i), wp.array(phi), wp.array(img), wp.array(edge), wp.vec3(*h),
                kw["mean"], 1 / kw["sd"] ** 2, kw["tau"], kw["w_balloon"], kw["w_advect"], kw["w_curv"],
                kw["adv_len"], kw["dt"], kw["clamp_mm"], out, flips], device)
        got = out.numpy()
        n_flips = int(flips.numpy().sum())
    # voxels at the clamp are left as they are by the kernel (beyond the band)
    band = np.abs(phi) < kw["clamp_mm"]
    np.testing.assert_allclose(got[band], ref[band], rtol=KERNEL_RTOL, atol=KERNEL_RTOL * 2.0)
    np.testing.assert_array_equal(got[~band], phi[~band])
    assert abs(n_flips - ref_flips) <= 1


@pytest.mark.parametrize("full", [True, False])
def test_diffusion_kernels_match_numpy(device, full):
    import warp as wp

    from recon import _diffusion_kernels as K
    from recon._warp import launch

    rng = np.random.default_rng(1)
    shape = (13, 17, 21)
    h = np.array([1.5, 1.0, 1.2])
    u, u0, s = (rng.random(shape).astype(np.float32) * 100 for _ in range(3))
    ref = diffusion_step_numpy(u, u0, s, h, dt=0.1, beta=0.05, inv_k2=1 / 400.0, full=full)
    from recon._blocks import all_blocks

    with wp.ScopedDevice(device):
        wu, w0, ws = (wp.array(a) for a in (u, u0, s))
        fz, fy, fx, out = (wp.empty_like(wu) for _ in range(4))
        bl = wp.array(all_blocks(shape), dtype=wp.vec3i)
        n = bl.shape[0] * 64
        launch(K.face_fluxes, n, [8, bl, wu, ws, wp.vec3(*h), 1 / 400.0, int(full), fz, fy, fx], device)
        launch(K.diffuse_update, n, [8, bl, wu, w0, fz, fy, fx, wp.vec3(*h), 0.1, 0.05, out], device)
        got = out.numpy()
    np.testing.assert_allclose(got, ref, rtol=KERNEL_RTOL, atol=KERNEL_RTOL * 100)


def test_warp_gaussian_matches_scipy(device):
    import warp as wp

    rng = np.random.default_rng(2)
    u = rng.random((15, 18, 23)).astype(np.float32) * 100
    h = np.array([1.2, 0.7, 0.9])
    ref = gaussian_mm(u, 0.8, h)
    with wp.ScopedDevice(device):
        wu = wp.array(u)
        out, tmp = wp.empty_like(wu), wp.empty_like(wu)
        gaussian_warp(wu, 0.8, h, out=out, tmp=tmp, device=device)
        got = out.numpy()
    np.testing.assert_allclose(got, ref, atol=1e-3)
    np.testing.assert_allclose(ref, ndi.gaussian_filter(u.astype(np.float64), 0.8 / h, mode="nearest", truncate=3.5),
                               atol=1e-3)


def test_radius_kernel_matches_numpy(device):
    import recon.radius as R

    vol, truth = y_shape(noise_sd=10.0)
    res = segment_levelset(vol.array, vol.spacing_zyx, LevelSetParams(device="cpu"))
    cov = R.coverage_from_phi(res.phi, vol.spacing_zyx)
    p = R.RadiusParams(device=device)
    pts = np.vstack([np.linspace(a, b, 40) for (line, _r) in truth for a, b in zip(line[:-1], line[1:])])
    tan = R.section_frames(pts)[0]
    rmax = np.full(len(pts), 8.0)
    sm, lo = R._smoothed_mask(cov, vol, p.gradient_sd_mm, pts, rmax, device=device)
    got, d1 = R._ray_radii(pts, tan, rmax, sm, lo, vol, p)
    ref, d2 = R._ray_radii_numpy(pts, tan, rmax, sm, lo, vol, p)
    np.testing.assert_allclose(d1, d2)
    assert np.array_equal(np.isfinite(got), np.isfinite(ref))
    ok = np.isfinite(ref)
    diff = np.abs(got[ok] - ref[ok])
    # float32 against float64: the same local maximum except at near-ties, and then within
    # the bisection bracket (two radial samples)
    assert np.mean(diff > 1e-3) < 0.01 and diff.max() < 2 * 8.0 / (p.samples - 1)


# ----------------------------------------------------------------------------- enhancement
def test_enhance_reduces_noise_and_keeps_the_wall():
    vol, truth = straight_tube(radius=2.5, noise_sd=25.0, seed=4)
    img = vol.array
    out, rep = enhance(img, vol.spacing_zyx, EnhanceParams(device="cpu"))
    assert out.dtype == np.float32 and out.shape == img.shape
    assert not np.shares_memory(out, img)
    pts = vol.zyx_to_physical(np.indices(img.shape).reshape(3, -1).T.astype(float))
    d, _ = distance_to_truth(pts, truth)
    d = d.reshape(img.shape)
    bg = d > 4.5
    inside = d < 1.0
    # noise: the 4 paper steps cut the background SD by more than a third
    assert out[bg].std() < 0.67 * img[bg].std()
    # contrast kept: the inside/outside means barely move
    assert abs(out[inside].mean() - img[inside].mean()) < 0.05 * (img[inside].mean() - img[bg].mean())
    # the wall (mid-level) stays where it was, within a tenth of a voxel on average
    mid = 0.5 * (img[inside].mean() + img[bg].mean())
    prof_in = [np.mean((a >= mid)[:, :, 5:-5]) for a in (ndi.gaussian_filter(img, 1.0), out)]
    assert abs(prof_in[0] - prof_in[1]) / prof_in[0] < 0.08
    # data attachment never lets values leave the data's range
    assert out.min() >= img.min() - 1e-3 and out.max() <= img.max() + 1e-3
    assert rep["steps"] == 4


def test_enhance_roi_matches_the_whole_volume_near_vessels():
    vol, truth = straight_tube(radius=2.0, noise_sd=10.0)
    big = np.full((vol.shape[0], vol.shape[1], vol.shape[2] + 64), 20.0, np.float32)
    big += np.random.default_rng(1).normal(0, 10.0, big.shape).astype(np.float32)
    big[:, :, :vol.shape[2]] = vol.array  # the tube, then 64 voxels of plain background
    h = vol.spacing_zyx
    full, rep_full = enhance(big, h, EnhanceParams(device="cpu", roi=False))
    part, rep = enhance(big, h, EnhanceParams(device="cpu"))
    assert rep_full["roi_fraction"] == 1.0 and rep["roi_fraction"] < 0.7
    near = np.zeros(big.shape, bool)
    near[:, :, :vol.shape[2] + 4] = True
    # where the level set looks (the vessel and a few voxels round it) the two agree
    np.testing.assert_allclose(part[near], full[near], atol=1e-3)
    # far from any vessel the data is kept
    np.testing.assert_array_equal(part[:, :, -8:], big[:, :, -8:])


def test_enhance_params_validation():
    with pytest.raises(InputError, match="neighbourhood"):
        EnhanceParams(neighbourhood=8)
    with pytest.raises(InputError, match="steps"):
        EnhanceParams(steps=-1)
    img = np.zeros((5, 5, 5), np.float32)
    img[2, 2, 2] = 1
    out, rep = enhance(img, (1, 1, 1), EnhanceParams(enabled=False))
    assert rep == {"enabled": False} and np.array_equal(out, img)


# ----------------------------------------------------------------------------- cleaning
def test_clean_removes_a_bright_shell_and_keeps_inner_vessels():
    vol, truth = torus(ring_mm=6.0, radius=1.5, noise_sd=0.0)
    img = vol.array.copy()
    shape = img.shape
    # a thin bright "skull" around everything, touching the border region of a tissue block
    pad = 6
    big = np.full((shape[0] + 2 * pad, shape[1] + 2 * pad, shape[2] + 2 * pad), 5.0, np.float32)
    big[pad:-pad, pad:-pad, pad:-pad] = 60.0  # tissue
    big[pad:-pad, pad:-pad, pad:-pad] = np.maximum(big[pad:-pad, pad:-pad, pad:-pad], img)
    for sl in (np.s_[pad:pad + 1], np.s_[-pad - 1:-pad]):
        big[sl, pad:-pad, pad:-pad] = 240.0
        big[pad:-pad, sl, pad:-pad] = 240.0
        big[pad:-pad, pad:-pad, sl] = 240.0
    h = vol.spacing_zyx
    out, keep, rep = clean(big, h, CleanParams(enabled=True, sample_size=0.5, dilation_steps=4, erosion_steps=8,
                                               body_threshold=30.0))
    shell = big >= 239.0
    ring = big > 150.0
    ring &= ~shell
    assert not keep[shell].any()
    assert keep[ring].all()
    assert out[shell].max() < 60
    off, k2, rep2 = clean(big, h, CleanParams())
    assert rep2 == {"enabled": False} and k2.all()


def test_clean_bone():
    img = np.full((20, 30, 30), 50.0, np.float32)
    img[:, 3:6, :] = 1500.0  # bone plate
    img[:, 7, 10:20] = 300.0  # vessel next to it (within the transition)
    img[:, 20, 10:20] = 300.0  # vessel far from it
    out, keep, rep = clean(img, (1.0, 1.0, 1.0), CleanParams(enabled=True, dilation_steps=0, erosion_steps=0,
                                                             body_threshold=10.0, bone_threshold=1000.0,
                                                             sample_size=1.0, bone_erosion_steps=2))
    assert not keep[:, 3:6, :].any()
    assert not keep[:, 7, 10:20].any()
    assert keep[:, 20, 10:20].all()
    assert rep["bone_voxels"] == 20 * 3 * 30


# ----------------------------------------------------------------------------- statistics
def test_vessel_statistics_bracket_the_vessel_range():
    rng = np.random.default_rng(0)
    img = rng.normal(100.0, 10.0, (40, 40, 40))
    img[10:14, 10:30, 18:22] = rng.normal(400.0, 15.0, (4, 20, 4))
    m, sd, t = estimate_vessel_statistics(img, tau=0.2)
    k = np.sqrt(np.log(5.0))
    # between the classes: (almost) no background voxel and every vessel voxel above it
    assert t < 360 and np.mean(img[:8] > t) < 1e-4 and np.all(img[10:14, 10:30, 18:22] > t)
    # eq. (1) is positive on (t, u) and u sits in the top of the vessel class
    u = m + sd * k
    assert abs((m - sd * k) - t) < 1e-6
    assert 400 < u < 460
    with pytest.raises(VolumeError, match="constant"):
        estimate_vessel_statistics(np.full((4, 4, 4), 3.0))


# ----------------------------------------------------------------------------- level set
def test_levelset_tube_radius_and_convergence():
    vol, truth = straight_tube(radius=2.0, noise_sd=10.0)
    res = segment_levelset(vol.array, vol.spacing_zyx, LevelSetParams(device="cpu"))
    assert res.converged and res.iterations < 1000
    m = res.mask
    h = vol.spacing
    area = m[:, :, 10:-10].sum(axis=(0, 1)).mean() * h[1] * h[2]
    r = np.sqrt(area / np.pi)
    # the segmented cross-section has the true area within 5% (radius within 2.5%)
    assert abs(r - 2.0) / 2.0 < 0.025
    # phi is a signed distance near the zero level: |grad phi| ~ 1 there
    g = np.gradient(res.phi.astype(np.float64), *vol.spacing_zyx)
    gn = np.sqrt(sum(a * a for a in g))
    near = np.abs(res.phi) < 0.8
    assert 0.85 < np.median(gn[near]) < 1.15


def test_levelset_given_statistics_and_errors():
    vol, _ = straight_tube(radius=2.0)
    p = LevelSetParams(vessel_mean=220.0, vessel_sd=80.0, device="cpu", iterations=40)
    res = segment_levelset(vol.array, vol.spacing_zyx, p)
    assert res.vessel_mean == 220.0 and res.vessel_sd == 80.0
    assert abs(res.init_threshold - (220 - 80 * np.sqrt(np.log(5)))) < 1e-9
    with pytest.raises(VolumeError, match="nothing is segmented"):
        segment_levelset(vol.array, vol.spacing_zyx, LevelSetParams(init_threshold=1e6, vessel_mean=2e6, device="cpu"))
    with pytest.raises(InputError, match="tau"):
        LevelSetParams(balloon_tau=1.5)
    with pytest.raises(InputError, match="band"):
        LevelSetParams(band_voxels=1)


def test_levelset_keeps_a_loop_and_a_joint():
    vol, _ = torus(noise_sd=8.0)
    res = segment_levelset(vol.array, vol.spacing_zyx, LevelSetParams(device="cpu"))
    from skimage.measure import euler_number, label

    m = res.mask
    assert label(m, connectivity=3).max() == 1
    assert euler_number(m, connectivity=3) == 0  # one component, one tunnel
    vy, _ = y_shape(noise_sd=8.0)
    ry = segment_levelset(vy.array, vy.spacing_zyx, LevelSetParams(device="cpu"))
    assert label(ry.mask, connectivity=3).max() == 1
    assert euler_number(ry.mask, connectivity=3) == 1


# ----------------------------------------------------------------------------- S0
@pytest.mark.parametrize("direction", [None, np.diag([-1.0, -1.0, 1.0]), np.diag([-1.0, 1.0, 1.0])])
def test_zero_level_surface_sphere_physical_and_outward(direction):
    shape = (40, 42, 44)
    h = np.array([0.5, 0.6, 0.7])  # z, y, x
    idx = np.indices(shape).astype(float)
    c = np.array([20.0, 21.0, 22.0])
    phi = np.sqrt(sum(((idx[a] - c[a]) * h[a]) ** 2 for a in range(3))) - 6.0
    vol = Volume(np.zeros(shape), spacing=h[::-1], origin=(3.0, -4.0, 5.0), direction=direction)
    v, f = zero_level_surface(phi.astype(np.float32), vol)
    center = vol.zyx_to_physical(c)
    r = np.linalg.norm(v - center, axis=1)
    assert np.all(np.abs(r - 6.0) < 0.05)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    outward = np.einsum("ij,ij->i", n, tri.mean(axis=1) - center)
    assert np.all(outward > 0)
    vol_enclosed = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    assert abs(vol_enclosed - 4 / 3 * np.pi * 216) / (4 / 3 * np.pi * 216) < 0.01


def test_zero_level_surface_closed_at_the_border():
    import trimesh

    phi = np.full((10, 10, 10), 1.0, np.float32)
    phi[:, 3:7, 3:7] = -1.0  # a bar through the whole volume
    v, f = zero_level_surface(phi, Volume(np.zeros((10, 10, 10))))
    assert trimesh.Trimesh(v, f, process=True).is_watertight
    with pytest.raises(VolumeError, match="empty"):
        zero_level_surface(np.ones((5, 5, 5), np.float32), Volume(np.zeros((5, 5, 5))))


# ----------------------------------------------------------------------------- thin vessels
def _thick_and_thin(noise_sd, seed=0, r_thin=0.35):
    from _vessel_volumes import render

    spacing = (0.5, 0.5, 0.5)
    shape = (24, 60, 80)
    thick = (np.array([[-5.0, 8.07, 6.11], [45.0, 8.07, 6.11]]), 2.0)
    # a thin vessel (radius 0.7 voxel) leaving the thick one, curving away from it
    t = np.linspace(0.0, 1.0, 40)[:, None]
    path = np.hstack([12.0 + 20.0 * t, 8.07 + 20.0 * t ** 0.8, 6.11 + 3.0 * np.sin(3 * t)])
    thin = (path, r_thin)
    return render(shape, spacing, [thick, thin], noise_sd=noise_sd, seed=seed), thick, thin


@pytest.mark.parametrize("noise_sd", [5.0, 10.0])
def test_thin_vessel_completion_keeps_a_subvoxel_tube(noise_sd):
    """A tube of radius 0.7 voxel: the contour alone loses it, the ridge completion keeps it, adds nothing else."""
    vol, thick, thin = _thick_and_thin(noise_sd)
    h = vol.spacing_zyx
    img, _ = enhance(vol.array, h, EnhanceParams(device="cpu"))
    diffused = img != vol.array  # the diffusion runs near vessel-bright voxels only
    path = thin[0][6:]  # away from the thick tube's wall
    pts = np.vstack([path[i] + (path[i + 1] - path[i]) * s for i in range(len(path) - 1)
                     for s in np.linspace(0, 1, 5, endpoint=False)])
    idx = np.clip(np.rint(vol.physical_to_zyx(pts)).astype(int), 0, np.array(vol.shape) - 1)

    def found(mask):
        near = ndi.binary_dilation(mask, structure=np.ones((3, 3, 3), bool))
        return float(near[idx[:, 0], idx[:, 1], idx[:, 2]].mean())

    off = segment_levelset(img, h, LevelSetParams(device="cpu", thin_vessel_sd=None))
    on = segment_levelset(img, h, LevelSetParams(device="cpu"), noise_region=diffused)
    assert found(off.mask) < 0.3, found(off.mask)
    assert found(on.mask) > 0.9, found(on.mask)
    assert on.report["thin_vessel_voxels"] > 0
    # every voxel the completion added lies on the thin tube (within 2 voxels of its axis: the
    # ridge is two voxels wide where the axis runs between voxel centres)
    added = np.argwhere(on.mask & ~off.mask)
    d, _ = distance_to_truth(vol.zyx_to_physical(added.astype(float)), [thick, thin])
    assert d.max() < 2 * 0.5, d.max()
    # the thick tube's contour is unchanged: the completion only adds voxels outside it
    assert np.all(on.mask[off.mask])


def test_thin_vessel_completion_adds_nothing_to_noise_around_a_thick_tube():
    vol, truth = straight_tube(radius=2.0, noise_sd=10.0)
    img, _ = enhance(vol.array, vol.spacing_zyx, EnhanceParams(device="cpu"))
    res = segment_levelset(img, vol.spacing_zyx, LevelSetParams(device="cpu"), noise_region=img != vol.array)
    assert res.report["thin_vessel_voxels"] == 0, res.report


def test_background_statistics_ignore_a_fill_value():
    from recon.levelset import estimate_background

    rng = np.random.default_rng(1)
    img = rng.normal(60.0, 20.0, (40, 40, 40)).astype(np.float32)
    img[:, :, :20] = 60.0  # half the volume filled with a constant (a cleaning step's fill)
    img[18:22, 18:22, :] = 500.0  # a bright vessel
    med, sd = estimate_background(img)
    assert abs(med - 60.0) < 2.0 and abs(sd - 20.0) < 2.0, (med, sd)


@pytest.mark.parametrize("pose", [0, 6])
def test_clean_strips_the_phantom_box_walls(pose):
    """The paper's phantom step: dilations then more erosions strip the box walls, keep the tubes.

    The phantom's walls are 3 mm thick. The net erosion is (26 - 19) steps of ``sample_size``
    voxels (0.6 mm): the paper's 0.25 gives 1.05 mm and leaves most of the walls; 1.25
    gives 5.25 mm (the tubes are 6 mm or more inside the box's outer surface).
    """
    from recon.phantom import WALL_MM, simulate_scan, truth_sdf

    scan = simulate_scan(pose, seed=0)
    vol = scan.to_volume()
    img = vol.array
    lumen = scan.lumen_fraction > 0.5
    far = truth_sdf(scan.voxel_centres().reshape(-1, 3), pose, band_mm=WALL_MM + 1).reshape(img.shape) > WALL_MM
    wall = (img > 1000.0) & far  # bright and more than 3 mm from every tube: the walls
    _out, keep, rep = clean(img, vol.spacing_zyx, CleanParams(enabled=True, sample_size=1.25))
    assert keep[lumen].all()
    assert np.count_nonzero(keep & wall) <= 0.005 * np.count_nonzero(wall), (np.count_nonzero(keep & wall), rep)
    _out, keep, _rep = clean(img, vol.spacing_zyx, CleanParams(enabled=True))  # the paper's sample size 0.25
    assert keep[lumen].all()
    assert np.count_nonzero(keep & wall) > 0.5 * np.count_nonzero(wall)
