"""``m3vsnet export CHECKPOINT --depth-num 192 --out model.onnx``: a verified ONNX model (needs torch)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="training checkpoint (m3vsnet train's .pt)")
    parser.add_argument("--depth-num", type=int, default=192, metavar="D",
                        help="number of depth hypotheses fixed in the model (a multiple of 8; default 192)")
    parser.add_argument("--out", required=True, help="ONNX file to write (only if it passes the parity check)")
    parser.add_argument("--exporter", choices=("auto", "dynamo", "torchscript"), default="auto",
                        help="torch.onnx exporter (auto: dynamo, falling back to TorchScript)")


def run(args: argparse.Namespace) -> int:
    import torch

    from m3vsnet.export.onnx_export import export_checkpoint

    with torch.no_grad():  # not set_grad_enabled(False): an in-process caller (the tests) keeps its autograd
        export_checkpoint(args.checkpoint, args.out, args.depth_num, args.exporter)  # logs its report
    return 0
