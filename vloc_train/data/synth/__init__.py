"""The synthetic aerial world and its dataset presets.

``generate(preset, out, seed=0, size="small") -> Path`` renders one of the presets
(pairs, markers, segmentation, flight, objects) into ``out``; see docs/synthetic_world.md.
Import the world and the renderer from their modules (``world``, ``render``, ``camera``).
"""

from vloc_train.data.synth.generate import PRESETS, SIZES, generate

__all__ = ["generate", "PRESETS", "SIZES"]
