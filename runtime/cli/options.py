"""Option groups shared by the commands: each option defined once here, with one ``dest`` and one type, and
added by every command that takes it (``infer``, ``reconstruct``, ``pseudo-label``, ...).

A command picks the options of a group it takes by name (``add_inference_options(parser, "model", "views")``)
and may word an option's help for itself (its default, say); the option's spelling, ``dest``, type and
default stay the group's.  Fusion's group is :mod:`m3vsnet.fusion.cli_options`.
"""

from __future__ import annotations

import argparse

from m3vsnet.runtime.cli.argtypes import add_alias, existing_file, int_range, positive_float, positive_int
from m3vsnet.runtime.engine.backends import BACKENDS, PRECISIONS
from m3vsnet.runtime.geometry.cameras import DEPTH_SAMPLINGS, INVERSE_DEPTH_RATIO

#: The inference options: name -> (option strings, ``add_argument`` keywords).
INFERENCE_OPTIONS: dict[str, tuple[tuple[str, ...], dict]] = {
    "model": (("--model",), dict(type=existing_file("model file"), default=None,
                                 help="exported ONNX model (default: the bundled model)")),
    "views": (("--views",), dict(type=int_range(2), dest="num_views", default=None, metavar="N",
                                 help="views per depth map, reference included (default: the model's, or 3)")),
    "max_side": (("--max-side",), dict(type=int_range(32), default=None, metavar="S",
                                       help="shrink images so that their longer side is at most S pixels (at least 32)")),
    "max_memory": (("--max-memory",), dict(type=positive_float, default=None, metavar="GIB",
                                           help="memory budget of a view in GiB (default: half of the available "
                                                "memory, at most 4 GiB); the cost volume is processed in tiles "
                                                "that fit it")),
    "tile": (("--tile",), dict(type=int_range(8), default=None, metavar="PIXELS",
                               help="tile side in depth-map pixels (1/4 of the input, at least 8; default: the "
                                    "largest that fits --max-memory, untiled when the whole view fits)")),
    "depth_sampling": (("--depth-sampling",), dict(
        choices=DEPTH_SAMPLINGS, default="auto",
        help="spacing of the depth hypotheses over each view's range: linear, uniform in inverse depth, or auto "
             f"(default): inverse where the view's DEPTH_MAX / DEPTH_MIN is above {INVERSE_DEPTH_RATIO:g} (open, "
             "deep scenes), else linear; linear also where the range is a NeRF box or IDR sphere the camera "
             "looks at from outside (an object's bound, not its depth)")),
    "no_masks": (("--no-masks",), dict(action="store_true",
                                       help="ignore the object masks a scene carries (IDR / NeuS mask/, MVSNet-layout "
                                            "masks/); by default depth, and so the cloud, is kept inside them")),
    "threads": (("--threads",), dict(type=positive_int, default=None,
                                     help="inference threads (default: physical cores)")),
    "backend": (("--backend",), dict(choices=BACKENDS, default="auto",
                                     help="engine of the network stages (default auto: onnxruntime's CUDA provider if "
                                          "installed, else OpenVINO if installed (the base install on x86-64), else "
                                          "onnxruntime on the CPU)")),
    "precision": (("--precision",), dict(choices=PRECISIONS, default="auto",
                                         help="precision of the head stage (the 3D U-Net), never the cost volume or "
                                              "the refinement (default auto: bf16 on OpenVINO where the CPU has "
                                              "AMX-BF16 or AVX512-BF16 and the model's bf16 depth was measured within "
                                              "0.1 %% of fp32 on 97 %% of real-view pixels there, else fp32; int8 only "
                                              "when asked: the model's calibrated int8 head, on a CPU with VNNI or "
                                              "AMX-INT8)")),
}
#: The output options a command that writes a run or a batch takes.
OUTPUT_OPTIONS: dict[str, tuple[tuple[str, ...], dict]] = {
    "resume": (("--resume",), dict(action="store_true",
                                   help="keep what is complete and was made with the same settings")),
    "quiet": (("-q", "--quiet"), dict(action="store_true", dest="quiet", help="no progress bars")),
}
#: Hidden older spellings of the groups' options (they still work).
ALIASES = {"--quiet": ("--no-progress",), "--sources": ("--num-sources",)}
#: Hidden older flags that stand for one value of a group's option: option -> (flag, the value it sets).
VALUE_FLAGS = {"--depth-sampling": ("--inverse-depth", "inverse")}
#: Every group, by name (what the option-names test checks the commands against); fusion's joins it when
#: :mod:`m3vsnet.fusion.cli_options` is imported.
GROUPS: dict[str, dict[str, tuple[tuple[str, ...], dict]]] = {"inference": INFERENCE_OPTIONS, "output": OUTPUT_OPTIONS}


def add_group_options(parser: argparse.ArgumentParser, group: str, names: tuple[str, ...],
                      helps: dict[str, str] | None = None) -> None:
    """The options ``names`` of the group :data:`GROUPS` ``[group]`` (all of them when none are named), each
    with its help reworded by ``helps`` where given, and marked as the group's (``action.option_group``)."""
    options = GROUPS[group]
    for name in names or tuple(options):
        flags, keywords = options[name]
        keywords = dict(keywords, help=(helps or {}).get(name, keywords["help"]))
        action = parser.add_argument(*flags, **keywords)
        action.option_group = group
        for flag in flags:
            if flag in ALIASES:
                add_alias(parser, flag, *ALIASES[flag])
            if flag in VALUE_FLAGS:
                older, value = VALUE_FLAGS[flag]
                parser.add_argument(older, dest=action.dest, action="store_const", const=value, help=argparse.SUPPRESS)


def add_inference_options(parser: argparse.ArgumentParser, *names: str, helps: dict[str, str] | None = None) -> None:
    """Inference options (:data:`INFERENCE_OPTIONS`): ``--model``, ``--views``, ``--max-side``, ``--max-memory``,
    ``--tile``, ``--depth-sampling``, ``--no-masks``, ``--threads``, ``--backend``, ``--precision``, or those named."""
    add_group_options(parser, "inference", names, helps)


def add_output_options(parser: argparse.ArgumentParser, *names: str, helps: dict[str, str] | None = None) -> None:
    """Output options (:data:`OUTPUT_OPTIONS`): ``--resume`` and ``-q/--quiet``, or those named."""
    add_group_options(parser, "output", names, helps)
