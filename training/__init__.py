"""PyTorch room: the M3VSNet network, the unsupervised multi-metric loss, datasets and the training loop.
Adaptation to one scene (train, then export) is the app's :mod:`m3vsnet.adaptation`."""
