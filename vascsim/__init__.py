"""vascsim: a patient's scan or skeleton to a simulation scene, Warp distance queries, a guidewire
harness and the CLI.

The pipeline in memory (see :mod:`vascsim.pipeline`)::

    import vascsim
    scene = vascsim.scene_from_scan("scan.nii.gz", seeds=[(x, y, z)], wire="0.014")
    scene = vascsim.scene_from_graph("tree.swc", wire="0.014")
    scene.model, scene.spec, scene.graph, scene.mesh, scene.query
    scene.save("out/scene", formats=("mjcf", "usd"))
    run = vascsim.navigate(scene, target="end_12", steps=4000)
    vascsim.save_run(run, "out/run")

Names are imported on first use, so ``import vascsim`` stays fast (no Warp, MuJoCo or USD).
"""

__version__ = "0.1.0"

_LAZY = {
    "scene_from_scan": "pipeline", "scene_from_graph": "pipeline", "scene_from_built": "pipeline",
    "navigate": "pipeline", "save_run": "pipeline", "SimScene": "pipeline",
    "load_scene": "scenario", "run_scenario": "scenario", "RunResult": "scenario", "Scene": "scenario",
    "VesselQuery": "query",
}
__all__ = ["__version__", *_LAZY]


def __getattr__(name):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'vascsim' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
