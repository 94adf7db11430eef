"""m3vsnet: unsupervised multi-metric multi-view stereo (M3VSNet).

The code lives in four rooms, each its own subpackage:
``m3vsnet.training`` (PyTorch), ``m3vsnet.export`` (ONNX), ``m3vsnet.runtime``
(torch-free inference, scene I/O, cameras) and ``m3vsnet.fusion`` (torch-free
filtering, fusion, evaluation).  This top-level package holds the ``m3vsnet`` command
(``cli``) and ``reconstruct``, which composes the stages into the batch pipeline.
"""

__version__ = "0.1.0"
