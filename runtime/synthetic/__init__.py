"""Synthetic scenes with exact ground truth, by concern: analytic surfaces (:mod:`.surfaces`), texture
and light (:mod:`.texture`), the camera rig (:mod:`.rig`), ray-cast rendering (:mod:`.rendering`) and
the writer of a scene folder (:mod:`.writing`).  The names below are the package's public face."""

from m3vsnet.runtime.synthetic.rendering import KINDS, SyntheticScene, to_uint8
from m3vsnet.runtime.synthetic.rig import DEPTH_INTERVAL, DEPTH_MAX, DEPTH_MIN, DEPTH_NUM
from m3vsnet.runtime.synthetic.writing import POINT_SPACING, SCENE_VERSION, make_synthetic_scene, synthetic_views

__all__ = ["DEPTH_INTERVAL", "DEPTH_MAX", "DEPTH_MIN", "DEPTH_NUM", "KINDS", "POINT_SPACING", "SCENE_VERSION",
           "SyntheticScene", "make_synthetic_scene", "synthetic_views", "to_uint8"]
