"""Torch-free runtime: scene I/O, cameras, preprocessing and onnxruntime inference.

Nothing in this package imports torch, directly or indirectly (a test proves it).

Deployment API::

    from m3vsnet.runtime import DepthEstimator, infer_scene, InferOptions
    est = DepthEstimator("model.onnx")
    result = est.estimate(images, cams)      # uint8 RGB arrays + Camera, reference first
    result.depth, result.confidence, result.camera
"""

from m3vsnet.runtime.engine.driver import InferOptions, InferSummary, infer_scene
from m3vsnet.runtime.engine.estimator import DepthEstimator, DepthResult
from m3vsnet.runtime.engine.model import DepthModel, ModelInfo, load_model
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.geometry.cameras import Camera

__all__ = ["Camera", "DepthEstimator", "DepthModel", "DepthResult", "InferOptions", "InferSummary", "InputError",
           "ModelInfo", "infer_scene", "load_model"]
