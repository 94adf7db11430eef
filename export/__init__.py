"""Checkpoint to ONNX export with a fixed number of depth hypotheses, verified against PyTorch."""
