"""PyTorch room: the M3VSNet network, the unsupervised multi-metric loss, datasets and training."""
