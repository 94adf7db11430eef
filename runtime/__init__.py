"""Torch-free runtime: scene I/O, cameras, preprocessing and onnxruntime inference.

Nothing in this package imports torch, directly or indirectly (a test proves it).

Deployment API::

    from m3vsnet.runtime import DepthEstimator, infer_scene, InferOptions
    est = DepthEstimator("model.onnx")
    result = est.estimate(images, cams)      # uint8 RGB arrays + Camera, reference first
    result.depth, result.confidence, result.camera
"""

from __future__ import annotations

import importlib

#: the deployment API: name -> the module that defines it, imported on first use (PEP 562) so that a
#: command that needs none of it (``m3vsnet fuse``) does not pay for the engine's imports
_API = {"InferOptions": "engine.driver", "InferSummary": "engine.driver", "infer_scene": "engine.driver",
        "DepthEstimator": "engine.estimator", "DepthResult": "engine.estimator",
        "DepthModel": "engine.model", "ModelInfo": "engine.model", "load_model": "engine.model",
        "InputError": "errors", "Camera": "geometry.cameras"}

__all__ = sorted(_API, key=str.lower)


def __getattr__(name: str):
    if name not in _API:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_API[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
