"""recon: from a CTA/MRA volume to a directed vascular graph and a smooth, watertight surface.

Implements Wu, Luboz & Krissian 2005, "Smooth Vasculature Reconstruction from
Patient Scan". Coordinates: volumes are numpy arrays indexed (z, y, x) with an
ITK/LPS affine; graphs and meshes are in physical millimetres.

    import recon
    vol = recon.read_volume("scan.nii.gz")
    res = recon.reconstruct(vol, recon.ReconstructParams.from_toml("params.toml"))
    recon.write_graph(res.graph, "graph.json")

The graph model, the errors, the volume and the pipeline's parameters and functions are
imported here (NumPy only: the stages import SciPy, scikit-image, SimpleITK and Warp inside
the functions that use them); the mesher is imported on first use (PEP 562).

``recon.reconstruct`` is the function, bound eagerly: a lazy binding would be replaced by the
module object of the same name as soon as anything imported it. ``from recon.reconstruct
import ...`` still reaches the module; ``import recon.reconstruct as m`` does not (it gives
the function). The stage functions ``clean`` and ``enhance`` are not exported here for the
same reason: ``recon.clean`` and ``recon.enhance`` stay the modules.
"""

from .errors import GraphError, InputError, MeshError, VascsimError, VolumeError
from .graph import Branch, VascularGraph
from .graph_io import read_graph, write_graph

from .centerline import CenterlineParams
from .clean import CleanParams
from .enhance import EnhanceParams
from .levelset import LevelSetParams, LevelSetResult, segment_levelset, zero_level_surface
from .orientation import orient_graph, reverse_branches
from .radius import RadiusParams, estimate_radii
from .reconstruct import ReconstructParams, ReconstructResult, reconstruct
from .skeleton import SkeletonParams, skeletonize
from .volume import Volume, read_volume, validate_volume, write_volume

# public name -> module that defines it, imported on first access
_LAZY = {"MeshParams": "mesh", "VesselSurface": "mesh", "mesh_graph": "mesh", "write_mesh_outputs": "mesh",
         "PolyMesh": "polymesh", "catmull_clark": "subdivision"}

__all__ = ["Branch", "VascularGraph", "read_graph", "write_graph", "VascsimError", "InputError",
           "GraphError", "VolumeError", "MeshError",
           "Volume", "read_volume", "write_volume", "validate_volume",
           "ReconstructParams", "ReconstructResult", "reconstruct",
           "CleanParams", "EnhanceParams", "LevelSetParams", "LevelSetResult",
           "segment_levelset", "zero_level_surface", "SkeletonParams", "skeletonize", "CenterlineParams",
           "RadiusParams", "estimate_radii", "orient_graph", "reverse_branches", *_LAZY]


def __getattr__(name):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'recon' has no attribute {name!r}")
    from importlib import import_module

    value = getattr(import_module(f".{mod}", __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
