"""``m3vsnet quantize MODEL.onnx``: add (or replace) the model's int8 head, in place (needs onnx, not torch)."""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3vsnet.runtime.cli_types import existing_file, int_range

    parser.add_argument("model", type=existing_file("model file"),
                        help="an ONNX model exported by m3vsnet (rewritten atomically with the int8 head added)")
    parser.add_argument("--threads", type=int_range(1), default=None, help="threads (default: the physical cores)")


def run(args: argparse.Namespace) -> int:
    import logging

    from m3vsnet.export.precision import add_int8_head

    errors = add_int8_head(args.model, threads=args.threads)
    log = logging.getLogger("m3vsnet")
    for key, measured in sorted(errors.items()):
        if "@" in key:
            log.info("%s vs fp32: depth within 0.1 %% on %.2f %% of pixels, mean abs %.3g, max relative %.2e",
                     key, measured["within_0.1pct"] * 100, measured["mean_abs"], measured["max_rel"])
    print(json.dumps({"model": str(args.model), "precision_errors": errors}))
    return 0
