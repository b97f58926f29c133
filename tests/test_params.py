"""One parameter convention: every ``*Params`` from a dict (a TOML table), nested tables for
nested parameter sets, unknown keys and wrong types refused in one line naming them."""

import pytest

from recon._params import params_from_dict
from recon.errors import InputError
from recon.mesh import MeshParams
from scenes.build import SceneParams


def test_nested_tables_and_defaults():
    p = SceneParams.from_dict({"push_steps": 300, "proxies": {"merge_tol_mm": 0.2},
                               "options": {"wall_friction": 0.0}})
    assert p.push_steps == 300 and p.proxies.merge_tol_mm == 0.2 and p.options.wall_friction == 0.0
    d = SceneParams()
    assert p.proxies.ring_min == d.proxies.ring_min and p.options.timestep_s == d.options.timestep_s
    assert SceneParams.from_dict({}) == d and params_from_dict(SceneParams, None, "scene") == d
    assert SceneParams.from_dict(p) is p                               # an instance passes through
    m = MeshParams.from_dict({"fit": {"weight": 2}, "tiling": {}})
    assert m.fit.weight == 2.0 and isinstance(m.fit.weight, float)    # integers read as floats


@pytest.mark.parametrize("d, words", [
    ({"push_step": 3}, "[scene] parameters: unknown keys ['push_step']"),
    ({"proxies": {"merge_tol": 1}}, "[scene.proxies] parameters: unknown keys ['merge_tol']"),
    ({"push_steps": True}, "[scene] push_steps = True: expected an integer"),
    ({"options": {"wall_friction": "high"}}, "[scene.options] wall_friction = 'high': expected a finite number"),
    ({"proxies": 3}, "[scene.proxies] parameters: expected a table"),
])
def test_bad_values_are_one_line_naming_the_key(d, words):
    with pytest.raises(InputError) as e:
        SceneParams.from_dict(d)
    assert words in str(e.value) and "\n" not in str(e.value)
