"""PyTorch room: the M3VSNet network, the unsupervised multi-metric loss, datasets, training and
self-supervised adaptation to a scene (:func:`adapt`)."""

from m3vsnet.training.adaptation import AdaptResult, adapt

__all__ = ["AdaptResult", "adapt"]
