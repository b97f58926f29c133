"""The README says what the code does: its quick start is two commands, its parameter file is
one the reconstruction reads, its Python snippet names real functions."""

import re
import tomllib
from pathlib import Path

README = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")


def test_quick_start_is_two_commands():
    block = re.search(r"## Quick start\s+```sh\n(.*?)```", README, re.S).group(1)
    assert [ln for ln in block.splitlines() if ln.strip()] == ["make demo", "make test"]


def test_the_parameter_file_example_is_read_as_written():
    from recon.reconstruct import ReconstructParams

    text = re.search(r"```toml\n(.*?)```", README, re.S).group(1)
    p = ReconstructParams.from_dict(tomllib.loads(text))
    assert p.enhance.steps == 4 and p.clean.enabled is True and p.levelset.keep_topology is True
    assert p.centerline.min_leaf_mm == 5.0 and p.radius.gradient_sd_mm == 0.4


def test_the_python_snippet_names_real_functions():
    import vascsim

    block = re.search(r"## From Python.*?```python\n(.*?)```", README, re.S).group(1)
    for name in set(re.findall(r"vascsim\.([a-z_]+)\(", block)):
        assert callable(getattr(vascsim, name)), name
