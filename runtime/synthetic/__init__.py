"""Synthetic scenes with exact ground truth: analytic surfaces, procedural texture, a DTU-like rig,
ray-cast rendering and the writer of a scene folder (see :mod:`m3vsnet.runtime.synthetic.writing`)."""

from m3vsnet.runtime.synthetic.rendering import (DEPTH_INTERVAL, DEPTH_MAX, DEPTH_MIN, DEPTH_NUM, KINDS,
                                                 POINT_SPACING, SyntheticScene, make_synthetic_scene,
                                                 synthetic_views, to_uint8)

__all__ = ["DEPTH_INTERVAL", "DEPTH_MAX", "DEPTH_MIN", "DEPTH_NUM", "KINDS", "POINT_SPACING", "SyntheticScene",
           "make_synthetic_scene", "synthetic_views", "to_uint8"]
