"""``m3vsnet reconstruct``: the command line of a batch of scenes (or the built-in demo), on this machine,
on a Ray cluster (``--ray``), or the merge of a sharded run's batches (``--merge``).

The parsed arguments become one :class:`~m3vsnet.batch.ReconstructOptions` (and, for ``--ray``, one
:class:`~m3vsnet.cluster.ClusterOptions`), made here once; the runners never see the parser.
"""

from __future__ import annotations

import argparse
from dataclasses import fields

from m3vsnet.fusion.cli_options import add_fusion_options
from m3vsnet.runtime.cli.argtypes import (existing_file, existing_path, int_range, nonnegative_float, nonnegative_int,
                                          output_dir, positive_int)
from m3vsnet.runtime.cli.infer import view_list
from m3vsnet.runtime.cli.options import add_inference_options, add_output_options
from m3vsnet.runtime.errors import InputError


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """``"I/N"`` to ``(I, N)`` with ``0 <= I < N``."""
    if text is None:
        return None
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard takes I/N, e.g. 0/4, not {text!r}") from None
    if not (count >= 1 and 0 <= index < count):
        raise argparse.ArgumentTypeError(f"--shard I/N needs 0 <= I < N, not {text!r}")
    return index, count


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="*", type=existing_path, metavar="INPUT",
                        help="scenes (MVSNet layout, IDR / NeuS, NeRF transforms.json), COLMAP projects, folders of "
                             "images, videos, or folders of these; none: the built-in demo")
    parser.add_argument("--out", type=output_dir,
                        help="output folder (default ./m3vsnet-out, or ./m3vsnet-demo for the demo)")
    add_inference_options(parser, helps={
        "views": "views per depth map, reference and sources together (default: the model's, or 3); --only "
                 "limits which of the scene's views are reference views"})
    parser.add_argument("--only", type=view_list, metavar="IDS",
                        help="comma-separated reference view ids to compute (default: every view)")
    add_fusion_options(parser, "preset", "photometric", "geo_views", "voxel", helps={
        "geo_views": "fusion: sources that must agree (default: the preset's, dtu 3)",
        "voxel": "thin the fused cloud to this voxel size (default: off)"})
    add_output_options(parser, helps={
        "resume": "keep what is complete and was made with the same settings; redo what the changed settings "
                  "change (fusion only, or inference too)"})
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a scene's folder in --out that holds the results of another input of the "
                             "same name (without it, such a run is refused)")
    parser.add_argument("--mesh", action="store_true",
                        help="also mesh each fused cloud (OUT/SCENE/mesh.ply, screened Poisson; needs the [mesh] extra)")
    parser.add_argument("--mesh-depth", type=int_range(4, 14), default=9, help="Poisson octree depth of --mesh (default 9)")
    parser.add_argument("--colmap", action="store_true",
                        help="also write each scene as a COLMAP dense workspace in OUT/SCENE/colmap (m3vsnet export-colmap)")
    parser.add_argument("--shard", type=parse_shard, metavar="I/N", help="run only scenes I, I+N, I+2N, ... of the batch")
    parser.add_argument("--adapt", type=nonnegative_int, metavar="STEPS", default=0,
                        help="first fine-tune the model on each scene's own views for this many steps, without "
                             "ground truth (m3vsnet adapt; needs the [train] extra)")
    parser.add_argument("--adapt-minutes", type=nonnegative_float, metavar="M", default=0.0,
                        help="fine-tune on each scene for this many minutes instead")
    parser.add_argument("--adapt-from", type=existing_file("checkpoint file"), metavar="CKPT",
                        help="checkpoint the adaptation starts from (default: the bundled model's)")
    from m3vsnet.runtime.cli.keyframe_options import add_keyframe_arguments

    add_keyframe_arguments(parser)
    add_cluster_arguments(parser)


def add_cluster_arguments(parser: argparse.ArgumentParser) -> None:
    """``reconstruct``'s cluster options (:class:`~m3vsnet.cluster.ClusterOptions`) and ``--merge``."""
    parser.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                        help="run the scenes and views as tasks on a Ray cluster (needs the [ray] extra): 'auto' "
                             "joins the cluster `ray start` made on this machine, HOST:PORT or ray://HOST:PORT "
                             "another; no ADDRESS starts one here. Inputs and --out must be on storage every node "
                             "sees at the same paths (docs/cluster.md)")
    parser.add_argument("--ray-cpus", type=positive_int, metavar="N",
                        help="with --ray and no ADDRESS: the CPUs of the cluster started here (default: all)")
    parser.add_argument("--views-per-task", type=nonnegative_int, default=8, metavar="N",
                        help="with --ray: a scene with more reference views than N runs as view tasks of N views "
                             "each, then a fusion task (default 8; 0: every scene is one task)")
    parser.add_argument("--task-retries", type=nonnegative_int, default=3, metavar="N",
                        help="with --ray: run a task again up to N times when its node or worker dies (default 3)")
    parser.add_argument("--merge", type=existing_path, metavar="OUT",
                        help="merge the batches of a sharded run (OUT/shard-I-of-N/, e.g. a Slurm array) into one "
                             "OUT/index.html, OUT/batch.json and summary table; does no other work")


def reconstruct_options(args: argparse.Namespace):
    """The command's :class:`~m3vsnet.batch.ReconstructOptions`, from the parsed arguments."""
    from m3vsnet.batch import ReconstructOptions

    values = {f.name: getattr(args, f.name) for f in fields(ReconstructOptions)}
    return ReconstructOptions(**dict(values, inputs=tuple(args.inputs)))


def run(args: argparse.Namespace) -> int:
    """``reconstruct``: here (:func:`m3vsnet.reconstruct.reconstruct`), on a cluster
    (:func:`m3vsnet.cluster.run_on_cluster`), or ``--merge``."""
    if args.merge is not None:
        from m3vsnet.cluster import merge_shards

        if args.inputs or args.ray is not None:
            raise InputError("--merge OUT only merges the shards' batches in OUT; give it alone")
        return merge_shards(args.merge)
    options = reconstruct_options(args)
    if args.ray is not None:
        from m3vsnet.cluster import ClusterOptions, run_on_cluster

        cluster = ClusterOptions(address=args.ray, cpus=args.ray_cpus, views_per_task=args.views_per_task,
                                 task_retries=args.task_retries, verbose=getattr(args, "verbose", False))
        return run_on_cluster(options, cluster)
    from m3vsnet.reconstruct import reconstruct

    return reconstruct(options)
