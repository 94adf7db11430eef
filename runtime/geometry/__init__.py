"""Cameras, view preprocessing and the shared constants of the network's grid."""
