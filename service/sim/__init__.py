"""The simulator: synthetic hovering-camera clips with exact ground truth.

Used by the publisher (synthetic sources), the evaluation, the benchmarks and the tests;
it knows nothing of the engine. ``SyntheticClip(SceneConfig.windy(...))`` renders frame i
and its true homography (frame i -> reference px, docs/CONVENTIONS.md).
"""

from service.sim.synthetic import SceneConfig, SyntheticClip

__all__ = ["SceneConfig", "SyntheticClip"]
