"""Points typed on the command line: a negative first coordinate after an option (``--target
-12.3,4.5,6``) is a value, not an option, for every option that takes a point."""

import json

import numpy as np
import pytest

from recon.graph import VascularGraph
from vascsim.cli import _join_negative_values, main, parse_args


@pytest.mark.parametrize("token, joined", [
    ("-12.3,4.5,6", True), ("-1e-3,2,3", True), ("-2,-3,-4", True), ("-7", True),
    ("--force", False), ("-x", False), ("-1,a,3", False), ("12,3,4", False), ("-", False),
])
def test_only_negative_number_lists_are_joined(token, joined):
    out = _join_negative_values(["harness", "s", "--target", token])
    assert (out[-1] == f"--target={token}") is joined
    if not joined:
        assert out[-2:] == ["--target", token]


def test_joined_only_after_a_long_option_and_never_after_double_dash():
    assert _join_negative_values(["--root=-1,2,3"]) == ["--root=-1,2,3"]
    assert _join_negative_values(["a", "--", "--root", "-1,2,3"]) == ["a", "--", "--root", "-1,2,3"]


@pytest.mark.parametrize("argv, attr, value", [
    (["harness", "scene", "--out", "r", "--target", "-12.3,4.5,6"], "target", "-12.3,4.5,6"),
    (["harness", "scene", "--target", "-12.3,-4.5,-6", "--out", "r"], "target", "-12.3,-4.5,-6"),
    (["reconstruct", "v.nii", "--out", "o", "--root", "-85,-35,10"], "root", "-85,-35,10"),
])
def test_point_options_parse_as_typed(argv, attr, value):
    assert getattr(parse_args(argv), attr) == value


def test_seed_is_repeatable_with_negative_points():
    args = parse_args(["reconstruct", "v.nii", "--out", "o", "--seed", "-1.5,2,3", "--seed", "4,-5,6"])
    seeds = [np.asarray(str(s).split(",") if isinstance(s, str) else s, float) for s in args.seed]
    np.testing.assert_array_equal(seeds, [[-1.5, 2, 3], [4, -5, 6]])


def test_reconstruct_reads_a_negative_root_as_typed(tmp_path, capfd):
    """End to end: the root is read (and refused for lying outside the scanned box), not taken
    for an option."""
    from _vessel_volumes import y_shape

    from recon.volume import write_volume

    vol, _ = y_shape(noise_sd=8.0)
    src = tmp_path / "y.npz"
    write_volume(vol, src)
    rc = main(["reconstruct", str(src), "--out", str(tmp_path / "o"), "--root", "-1000,-2000,5"])
    err = capfd.readouterr().err.strip()
    assert rc == 2 and "\n" not in err
    assert "outside the scanned volume" in err and "expected one argument" not in err, err


def test_harness_reads_a_negative_target_as_typed(tmp_path, capfd):
    """End to end on a real scene: a tube along -x; the wire is sent to a point typed with a
    negative first coordinate, and the run names that point."""
    from scenes.build import build_scene

    g = VascularGraph()
    a, b = g.add_node([0.0, 0.0, 0.0]), g.add_node([-40.0, 0.0, 0.0])
    g.add_branch(a, b, np.linspace([0, 0, 0], [-40, 0, 0], 21), 2.0)
    scene = tmp_path / "tube"
    scene.mkdir()
    build_scene(g.validate(), None, scene, formats=("mjcf",), wire="0.035")
    out = tmp_path / "run"
    rc = main(["harness", str(scene), "--out", str(out), "--target", "-30,0,0", "--steps", "20"])
    assert rc == 0, capfd.readouterr().err
    s = json.loads((out / "summary.json").read_text())
    assert s["target"] == "point -30,0,0"
    # a point far from every vessel is refused naming the target, not the option parser
    rc = main(["harness", str(scene), "--out", str(tmp_path / "r2"), "--target", "-500,0,0"])
    err = capfd.readouterr().err.strip().splitlines()[-1]
    assert rc == 2 and "target" in err and "expected one argument" not in err, err
