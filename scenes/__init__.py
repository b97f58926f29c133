"""scenes: vessel graph and surface to MuJoCo (MJCF, metres) and USD scenes.

* :mod:`scenes.proxies` - lumen round cones and wall capsule rings from the cross-sections (mm);
* :mod:`scenes.guidewire` - guidewire presets and their MuJoCo capsule chain;
* :mod:`scenes.mjcf` - the MuJoCo scene through ``mujoco.MjSpec``;
* :mod:`scenes.usd` - the USD stage (usda/usdc/usdz) and its validation;
* :mod:`scenes.build` - :func:`assemble_scene`, a :class:`Scene` in memory (the MuJoCo model
  compiled from its ``MjSpec``, the proxies, the report), written only by :meth:`Scene.save`;
  :func:`build_scene`, the same written into a folder (the scene directory of ``vascsim scene``);
* :mod:`scenes.render` - headless PNG of a MuJoCo scene.

Heavy imports (mujoco, pxr) happen inside the functions that need them.
"""

from .build import Scene, SceneParams, assemble_scene, build_scene
from .guidewire import WIRE_PRESETS, WireParams, wire_preset
from .mjcf import SceneOptions
from .proxies import ProxyParams

__all__ = ["Scene", "assemble_scene", "build_scene", "SceneParams", "SceneOptions", "ProxyParams", "WireParams", "WIRE_PRESETS",
           "wire_preset"]
