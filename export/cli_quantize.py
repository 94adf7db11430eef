"""``m3vsnet quantize MODEL.onnx``: add (or replace) the model's int8 head, in place (needs onnx, not torch)."""

from __future__ import annotations

import argparse
import json
import logging

from m3vsnet.export.precision import add_int8_head
from m3vsnet.runtime.cli.argtypes import existing_file, int_range
from m3vsnet.runtime.engine.model import describe_precision_error


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", type=existing_file("model file"),
                        help="an ONNX model exported by m3vsnet (rewritten atomically with the int8 head added)")
    parser.add_argument("--threads", type=int_range(1), default=None, help="threads (default: the physical cores)")


def run(args: argparse.Namespace) -> int:
    errors = add_int8_head(args.model, threads=args.threads)
    for key, measured in sorted(errors.items()):
        if "@" in key:
            logging.getLogger("m3vsnet").info("%s", describe_precision_error(key.replace("@", " on "), measured))
    print(json.dumps({"model": str(args.model), "precision_errors": errors}))
    return 0
