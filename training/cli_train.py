"""``m3vsnet train``: unsupervised training on the DTU training layout, MVSNet-layout scenes or synthetic scenes.

Many GPUs or machines: start it with ``torchrun --nproc_per_node G -m m3vsnet train ...``
(DistributedDataParallel; rank 0 writes the logs and checkpoints).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from m3vsnet.runtime.cli.options import add_output_options


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from m3vsnet.runtime.cli.argtypes import existing_file, output_dir
    from m3vsnet.training.config import DATA_KINDS, add_config_arguments

    parser.add_argument("--data", required=False, metavar="PATH",
                        help="DTU training layout (mvs_training/dtu), an MVSNet-layout scene, or a folder of scenes")
    parser.add_argument("--data-kind", choices=DATA_KINDS, default=None,
                        help="what --data is (default: detected; 'synthetic' = scenes with gt/ from m3vsnet synth)")
    parser.add_argument("--val-data", default=None, metavar="PATH",
                        help="validation data (default: DTU's validation scans, else a spread of the training views)")
    parser.add_argument("--out", required=True, type=output_dir, metavar="RUN_DIR",
                        help="run folder: checkpoints, logs, config.json")
    parser.add_argument("--config", type=existing_file("config file"), metavar="CFG_JSON",
                        help="a TrainConfig JSON file (the command line overrides it)")
    parser.add_argument("--resume", action="store_true",
                        help="continue RUN_DIR/last.pt at its exact step (its config.json, then --config, then flags)")
    add_output_options(parser, "quiet")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from m3vsnet.runtime.errors import InputError
    from m3vsnet.training.config import TrainConfig, config_overrides, merge_config

    out = Path(args.out)
    config = TrainConfig()
    if args.resume and (out / "config.json").is_file():
        config = TrainConfig.load(out / "config.json")
    if args.config:
        config = merge_config(config, TrainConfig.load(args.config).to_dict())
    overrides = config_overrides(args)
    for name in ("data", "data_kind", "val_data"):
        value = getattr(args, name)
        if value is not None:
            overrides[name] = value
    config = merge_config(config, overrides)
    if not config.data:
        raise InputError("give the training data with --data PATH (or in --config)")
    if not Path(config.data).exists() and not (config.data_kind == "synthetic" and config.synthesize > 0):
        raise InputError("training data folder does not exist", config.data)
    if config.data_kind == "synthetic" and config.synthesize > 0:
        Path(config.data).mkdir(parents=True, exist_ok=True)

    from m3vsnet.training.train import train

    result = train(config, out, resume=args.resume, progress=not args.quiet)
    if result.checkpoint is not None:
        print(f"trained {result.step} steps; checkpoint {result.checkpoint}")
    return 0
