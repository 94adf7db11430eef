"""Torch-free depth filtering, fusion into a coloured point cloud, PLY output and evaluation metrics."""
