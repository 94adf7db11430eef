"""Torch-free runtime: scene I/O, cameras, preprocessing and onnxruntime inference.

Nothing in this package imports torch, directly or indirectly (a test proves it).
"""

from m3vsnet.runtime.errors import InputError

__all__ = ["InputError"]
