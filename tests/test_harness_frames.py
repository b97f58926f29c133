"""The harness run's PNG frames are framed on the vessel and the wire's inserted part.

Truth: the wire is 300 mm long and only tens of millimetres of it are past the inlet of the Y
phantom; a view fitted to the whole wire shows the vessel as a speck. The framing box holds the
planned route and every wire point past the inlet plane (less one inlet radius), and leaves out
the wire still in the introducer sheath; the rendered vessel fills most of a tile.
"""

from __future__ import annotations

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("warp")

from recon.examples import y_junction  # noqa: E402
from vascsim.navigation import DriveParams  # noqa: E402
from vascsim.scenario import _render_matplotlib, frame_points, load_scene, run_scenario  # noqa: E402


@pytest.fixture(scope="module")
def yrun(tmp_path_factory):
    from scenes.build import build_scene

    d = tmp_path_factory.mktemp("frames") / "y"
    d.mkdir()
    build_scene(y_junction(), None, d, formats=("mjcf",), wire="0.035")
    scene = load_scene(d)
    return run_scenario(scene, target=2, mode="query", steps=1500, drive=DriveParams(push_speed_m_s=0.045),
                        frame_every=50)


def test_frame_points_hold_the_route_and_the_inserted_wire_only(yrun):
    path = yrun.path
    fp = np.asarray(yrun.arrays["frame_points_mm"], float)
    X = frame_points(yrun)
    p0 = path.points[0]
    t0 = path.at(2.0 * path.radius[0]) - p0
    t0 /= np.linalg.norm(t0)
    inserted = fp.reshape(-1, 3)[(fp.reshape(-1, 3) - p0) @ t0 >= -path.radius[0]]
    outside = fp.reshape(-1, 3)[(fp.reshape(-1, 3) - p0) @ t0 < -path.radius[0]]
    assert len(outside) > len(inserted) > 0       # most of the wire is still in the sheath
    np.testing.assert_array_equal(X, np.vstack([path.points, inserted]))
    lo, hi = X.min(axis=0), X.max(axis=0)
    # every frame's tip is in the box; the far end of the wire is not
    assert np.all((fp[:, -1] >= lo - 1e-9) & (fp[:, -1] <= hi + 1e-9))
    assert not np.all((fp[:, 0] >= lo) & (fp[:, 0] <= hi))
    whole = np.linalg.norm(fp.reshape(-1, 3).max(axis=0) - fp.reshape(-1, 3).min(axis=0))
    assert np.linalg.norm(hi - lo) < 0.5 * whole


def test_rendered_vessel_fills_the_tile(yrun):
    pick = np.array([0, len(yrun.frames_qpos) // 2, len(yrun.frames_qpos) - 1])
    w, h = 240, 180
    img = _render_matplotlib(yrun, pick, (w, h)).astype(int)
    tile_w = img.shape[1] // len(pick)
    for k in range(len(pick)):
        tile = img[:, k * tile_w:(k + 1) * tile_w]
        vessel = (tile[..., 0] - tile[..., 1] > 12) & (tile[..., 0] > 150)   # the reddish surface points
        ys, xs = np.nonzero(vessel)
        assert len(xs) > 100
        # the vessel spans most of the tile in one direction at least (a fit to the whole 300 mm
        # wire leaves it a few pixels wide)
        assert max((xs.max() - xs.min()) / tile.shape[1], (ys.max() - ys.min()) / tile.shape[0]) > 0.5
