"""The ``m3vsnet`` command.  Each subcommand's command line is a module of its own, ``cli_COMMAND.py`` in the
package that does its work (``m3vsnet/cli_reconstruct.py``, ``fusion/cli_fuse.py``, ``training/cli_train.py``;
runtime's in its ``cli`` room, ``runtime/cli/COMMAND.py``), holding only ``add_arguments(parser)`` (options
shared between commands come from the option groups, :mod:`m3vsnet.runtime.cli.options` and
:mod:`m3vsnet.fusion.cli_options`) and ``run(args) -> int`` (the arguments made into the stage's options
object, then one call); this file only lists and dispatches them.

Command modules import nothing heavy at module level (torch is imported inside ``run``), so
``m3vsnet --help`` and every torch-free command work on the base install.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
import threading

from m3vsnet import __version__

#: name -> (module, one-line help).  Order is the order shown by ``--help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "reconstruct": ("m3vsnet.cli_reconstruct", "depth maps and a fused point cloud from scenes or image folders "
                                           "(no input: the built-in demo)"),
    "infer": ("m3vsnet.runtime.cli.infer", "depth and confidence maps of a scene with an ONNX model"),
    "fuse": ("m3vsnet.fusion.cli_fuse", "filter and fuse a reconstruction's depth maps into a PLY point cloud"),
    "mesh": ("m3vsnet.fusion.cli_mesh", "a surface mesh from a fused cloud: screened Poisson, trimmed (needs the "
                                        "[mesh] extra)"),
    "evaluate": ("m3vsnet.fusion.cli_evaluate", "depth-map and point-cloud metrics against ground truth"),
    "export-colmap": ("m3vsnet.fusion.cli_export_colmap", "a reconstruction as a COLMAP dense workspace (images, "
                                                          "sparse model, depth and normal maps, fused cloud)"),
    "info": ("m3vsnet.runtime.cli.info", "describe a scene and list every problem found in it"),
    "convert": ("m3vsnet.runtime.cli.convert", "convert a COLMAP project into an MVSNet-layout scene"),
    "synth": ("m3vsnet.runtime.cli.synth", "render a synthetic scene with exact ground truth"),
    "train": ("m3vsnet.training.cli_train", "train M3VSNet without ground truth (needs the [train] extra)"),
    "adapt": ("m3vsnet.cli_adapt", "fine-tune the model on a scene's own views, without ground truth, "
                                            "and export it (needs the [train] extra)"),
    "pseudo-label": ("m3vsnet.cli_pseudo_label", "multi-view-consistent pseudo-labels of training scenes from a model's "
                                              "(or the plane sweep's) depth, for self-training (train --pseudo-labels)"),
    "fetch-weights": ("m3vsnet.training.cli_fetch_weights", "get ImageNet VGG16 weights for the feature loss"),
    "export": ("m3vsnet.export.cli_export", "export a checkpoint to ONNX with a fixed number of depth hypotheses"),
    "quantize": ("m3vsnet.export.cli_quantize", "add an int8 head (calibrated, its error measured) to an exported "
                                                "model, for --precision int8 (needs onnx: the [train] extra)"),
}

TORCH_HINT = ("this command needs PyTorch: pip install torch==2.13.0 (the CPU build) and then "
              "pip install 'm3vsnet[train]'")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command line's parser; ``only`` (a command's name): just that command's options are set up
    (the others' modules are not imported: ``m3vsnet fuse`` need not load the network's engine)."""
    from m3vsnet.runtime.cli.argtypes import OneLineParser, add_common_options

    parser = OneLineParser(prog="m3vsnet", description="Unsupervised multi-metric multi-view stereo "
                                     "(M3VSNet): training, ONNX export, torch-free inference and fusion.")
    parser.add_argument("--version", action="version", version=f"m3vsnet {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        command = sub.add_parser(name, help=help_text, description=help_text)
        if only in COMMANDS and name != only:
            continue
        module = importlib.import_module(module_name)
        module.add_arguments(command)
        add_common_options(command)  # -v and -q after the subcommand too
        command.set_defaults(func=module.run, parser=command)
    return parser


def parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse ``argv``; an option the subcommand does not know is reported by the subcommand's parser
    (``m3vsnet infer: error: unrecognized arguments: --bogus``), not by the top-level one."""
    args, extra = parser.parse_known_args(argv)
    if extra:
        (getattr(args, "parser", None) or parser).error(f"unrecognized arguments: {' '.join(extra)}")
    return args


class Terminated(BaseException):
    """SIGTERM arrived (a scheduler or ``kill``): the command stops as it would on Ctrl-C.  A
    ``BaseException``, like ``KeyboardInterrupt``, so that no handler of a scene's errors (a batch goes on past
    a failed scene) takes it for that scene's fault: the whole command stops, with exit status 143."""


def _on_sigterm(signum, frame):  # noqa: ARG001 - signal handler signature
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``m3vsnet`` console script; returns the exit status."""
    from m3vsnet.runtime.errors import InputError

    words = sys.argv[1:] if argv is None else argv
    parser = build_parser(next((w for w in words if not w.startswith("-")), None))
    try:
        args = parse(parser, argv)
    except SystemExit as stop:  # a bad option (one line printed, status 2), or --help / --version (0)
        return stop.code if isinstance(stop.code, int) else 0
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s: %(message)s" if args.verbose else "%(message)s")
    logging.getLogger("m3vsnet").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    if args.command is None:
        parser.print_help()
        return 0
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return int(args.func(args) or 0)
    except InputError as err:
        print(f"m3vsnet {args.command}: error: {err}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as err:
        if err.name == "torch" or (err.name or "").startswith("onnx"):
            print(f"m3vsnet {args.command}: error: {TORCH_HINT} (missing module {err.name!r})", file=sys.stderr)
            return 2
        raise
    except BrokenPipeError:  # output piped into e.g. `head`: not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as err:
        # A file system fault the checks up front could not foresee (disk full, a folder made read-only
        # mid-run): one line naming the file, not a traceback.
        if err.strerror is None:
            raise
        where = f"{err.filename}: " if err.filename is not None else ""
        print(f"m3vsnet {args.command}: error: {where}{err.strerror}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"m3vsnet {args.command}: error: out of memory (try --max-memory with a smaller budget, or "
              f"--max-side)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"m3vsnet {args.command}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print(f"m3vsnet {args.command}: terminated (SIGTERM); what was complete is kept (--resume goes on)",
              file=sys.stderr)
        return 143
    finally:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


if __name__ == "__main__":
    raise SystemExit(main())
