"""``m3vsnet export CHECKPOINT --depth-num 192 --out model.onnx``: a verified ONNX model (needs torch)."""

from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
from pathlib import Path

from m3vsnet.export.precision import carry_precision_errors
from m3vsnet.runtime.cli.argtypes import existing_file, float_range, multiple_of, output_file

log = logging.getLogger("m3vsnet")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=existing_file("checkpoint file"), help="training checkpoint (m3vsnet train's .pt)")
    parser.add_argument("--depth-num", type=multiple_of(8, 8), default=192, metavar="D",
                        help="number of depth hypotheses fixed in the model (a multiple of 8; default 192)")
    parser.add_argument("--confidence-threshold", type=float_range(0.0, 1.0), metavar="T",
                        help="the fusion confidence threshold measured for this model (bench/calibrate_confidence.py), "
                             "stored in its metadata: fusion's default for its runs")
    parser.add_argument("--out", required=True, type=output_file,
                        help="ONNX file to write (only if it passes the parity check)")
    parser.add_argument("--int8", action=argparse.BooleanOptionalAction, default=True,
                        help="also store the head quantised to int8, calibrated on synthetic scenes, for "
                             "--precision int8 (default on; about 20 s more)")
    parser.add_argument("--precision-errors-from", type=existing_file("model file"), metavar="EARLIER.onnx",
                        help="keep the bf16/int8 depth errors that this machine cannot measure from an earlier "
                             "export of the same checkpoint, D and head (refused otherwise)")
    parser.add_argument("--exporter", choices=("auto", "dynamo", "torchscript"), default="auto",
                        help="torch.onnx exporter (auto: dynamo, falling back to TorchScript)")


def run(args: argparse.Namespace) -> int:
    import torch

    from m3vsnet.export.onnx_export import export_checkpoint

    with tempfile.TemporaryDirectory(prefix="m3vsnet-export-") as tmp:
        earlier = None
        if args.precision_errors_from:  # read before the export, which may replace that very file
            earlier = Path(tmp) / Path(args.precision_errors_from).name
            shutil.copyfile(args.precision_errors_from, earlier)
        with torch.no_grad():  # not set_grad_enabled(False): an in-process caller (the tests) keeps its autograd
            export_checkpoint(args.checkpoint, args.out, args.depth_num, args.exporter,  # logs its report
                              confidence_threshold=args.confidence_threshold, int8=args.int8)
        if earlier is not None:
            carried = carry_precision_errors(args.out, earlier)
            log.info("precision errors kept from %s: %s", args.precision_errors_from, ", ".join(carried) or "none")
    return 0
