"""Checkpoint -> one self-contained ONNX file with a fixed number of depth hypotheses, verified.

The exported graph is the whole inference network (features, variance cost volume, 3D U-Net,
softmax, soft-argmin, confidence, normal-depth refinement).  Its contract
(:mod:`m3vsnet.runtime.engine.model` reads it):

* inputs ``images`` (1, N, 3, H, W) float32 ImageNet-normalised RGB, H and W multiples of 32;
  ``proj_matrices`` (1, N-1, 4, 4) = ``P_src @ inv(P_ref)`` at the 1/4 depth-map scale;
  ``depth_values`` (1, D) the hypotheses (D fixed at export); ``inv_intrinsics`` (1, 3, 3) the
  inverse of the reference's 1/4 K;
* outputs ``depth`` (refined), ``depth_initial`` and ``confidence``, each (1, H/4, W/4);
* H and W dynamic, N dynamic (the network folds the sources into the batch), D fixed;
* string metadata: ``m3vsnet_version``, ``depth_num``, ``num_views``, ``image_mean``, ``image_std``,
  ``size_multiple``, ``depth_scale``, ``feature``, ``normal_depth``, ``alpha1``, ``checkpoint``
  (file name and sha256), ``inputs``/``outputs`` (docs), ``exporter``, ``opset``, ``verification``;
* the runtime's stages, the same weights cut around the cost volume and before the refinement
  (:data:`m3vsnet.runtime.engine.model.STAGES`: features of all views; a variance-volume window to the
  initial depth and confidence, in the fast form of :mod:`m3vsnet.export.fast_head`; the normal-depth
  refinement of the whole map), as ONNX graphs in the metadata entries ``stage_features``,
  ``stage_head`` and ``stage_refine`` (base64), so that the one file still carries everything;
* ``stage_head_int8`` (unless ``--no-int8``): the head quantised to int8, calibrated on synthetic
  scenes (:mod:`m3vsnet.export.precision`), with its recipe in ``int8_recipe``;
* ``precision_errors``: for each precision other than fp32 that this machine can run (bf16 through
  OpenVINO on a CPU with AMX/AVX512-BF16, int8 on a CPU with VNNI or AMX-INT8), its depth against the
  fp32 staged path on the verification views (:func:`~m3vsnet.export.precision.measure_precisions`),
  which ``m3vsnet infer`` prints when it runs it.

Before the file is written, the model runs in onnxruntime on a synthetic scene's views at two
sizes (and two numbers of views) and is compared with PyTorch: the whole graph, the staged path
and the staged path in tiles; a relative depth error above :data:`DEPTH_TOLERANCE` anywhere refuses
the export (nothing is written).
"""

from __future__ import annotations

import base64
import json
import logging
import os
import shutil
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from m3vsnet.export.fast_head import FastHead, RefineStage
from m3vsnet.export.precision import VERIFY_CASES, add_int8_head, measure_precisions, replace_metadata
from m3vsnet.runtime.engine.model import INPUT_NAMES, OUTPUT_NAMES, STAGES
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_path
from m3vsnet.runtime.runs.fingerprint import file_sha256
from m3vsnet.runtime.synthetic import synthetic_views  # the verification views (also imported from here)

log = logging.getLogger("m3vsnet")

#: Largest accepted relative error of the exported depth map against PyTorch (any pixel).
DEPTH_TOLERANCE = 1e-4
SIZE_MULTIPLE = 32
OPSET = 18
#: Tile side (depth-map pixels) of the tiled parity case: several tiles even at the smallest size.
VERIFY_TILE = 16
#: The size the graph is traced at (different from the verification sizes on purpose).
TRACE_SIZE = (128, 96)

INPUT_DOCS = {
    "images": "(1, N, 3, H, W) float32: the reference (index 0) and N-1 source images, RGB in [0, 1] "
              "normalised as (x - image_mean) / image_std; H and W multiples of 32",
    "proj_matrices": "(1, N-1, 4, 4) float32: P_src @ inv(P_ref), P = [K R | K t; 0 0 0 1] with K of the "
                     "1/4 depth map (first two rows of the input K divided by 4); maps reference (u z, v z, z, 1) "
                     "to the source's",
    "depth_values": "(1, D) float32: the D depth hypotheses, increasing (camera z of the reference)",
    "inv_intrinsics": "(1, 3, 3) float32: inverse of the reference's 1/4 K (used by the normal-depth refinement)",
}
OUTPUT_DOCS = {
    "depth": "(1, H/4, W/4) float32: depth refined by normal-depth consistency (equals depth_initial when "
             "the model was trained without it)",
    "depth_initial": "(1, H/4, W/4) float32: soft-argmin depth of the probability volume",
    "confidence": "(1, H/4, W/4) float32: probability summed over the 4 hypotheses around the expected index",
}


@dataclass
class ExportReport:
    """What an export did: where, how, and the parity it measured."""

    path: Path
    depth_num: int
    num_views: str
    exporter: str
    seconds: float
    parity: list[dict] = field(default_factory=list)

    @property
    def max_depth_error(self) -> float:
        return worst_error(self.parity) if self.parity else float("nan")

    def format(self) -> str:
        cases = ", ".join(f"{c['width']}x{c['height']} N={c['num_views']}: {c['depth_rel_error']:.2e}"
                          + (f" (staged {c['staged_depth_rel_error']:.2e}, tiled {c['tiled_depth_rel_error']:.2e})"
                             if "tiled_depth_rel_error" in c else "")
                          for c in self.parity)
        return (f"exported {self.path} (D={self.depth_num}, N={self.num_views}, {self.exporter} exporter, "
                f"{self.seconds:.1f} s); depth relative error vs PyTorch: {cases}")


class _FeatureStage(torch.nn.Module):
    """Stage 1 of the runtime's tiled path: views ``(V, 3, H, W)`` -> features, guides (see :data:`STAGES`)."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, images):
        return self.model.features_and_guides(images)


class _InferenceGraph(torch.nn.Module):
    """The network with tuple outputs in contract order (ONNX outputs are positional)."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, images, proj_matrices, depth_values, inv_intrinsics):
        out = self.model(images, proj_matrices, depth_values, inv_intrinsics)
        return out["depth"], out["depth_initial"], out["confidence"]


def load_network(checkpoint: str | os.PathLike) -> torch.nn.Module:
    """The M3VSNet of a checkpoint in eval mode (:class:`InputError` naming the file when it is not
    ours, truncated or of another architecture)."""
    from m3vsnet.training.checkpoint import build_model_from_checkpoint

    return build_model_from_checkpoint(checkpoint).eval()


# --- verification inputs ---------------------------------------------------------------------
def network_feeds(images, cams, depth_num: int, mean, std) -> dict[str, np.ndarray]:
    """NumPy inputs of the network for views (the runtime's own preprocessing, so it is checked too)."""
    from m3vsnet.runtime.engine.inputs import network_inputs

    return network_inputs(images, cams, cams[0].depth_hypotheses(depth_num), mean, std)


def relative_error(actual: np.ndarray, expected: np.ndarray) -> float:
    """Largest ``|actual - expected| / |expected|`` over all pixels (inf if any value is not finite)."""
    if not (np.all(np.isfinite(actual)) and np.all(np.isfinite(expected))):
        return float("inf")
    return float(np.max(np.abs(actual.astype(np.float64) - expected) / np.maximum(np.abs(expected), 1e-6)))


def verify_onnx(onnx_path: str | os.PathLike, model: torch.nn.Module, depth_num: int,
                cases=VERIFY_CASES, dynamic_views: bool = True, fixed_views: int | None = None,
                threads: int = 1) -> list[dict]:
    """Run the ONNX file and PyTorch on synthetic views for each ``(width, height, N)``; per case the
    relative depth error (and confidence difference) of the whole graph, and, when the file carries
    the runtime's stages, of the staged path untiled and in tiles of :data:`VERIFY_TILE` pixels."""
    from m3vsnet.runtime.engine.model import DepthModel
    from m3vsnet.training.geometry import IMAGE_MEAN, IMAGE_STD

    runtime = DepthModel(onnx_path, threads=threads, backend="onnxruntime", precision="fp32", cpu_only=True)
    results = []
    for width, height, views in cases:
        views = views if dynamic_views else fixed_views
        images, cams = synthetic_views(width, height, views)
        feeds = network_feeds(images, cams, depth_num, IMAGE_MEAN, IMAGE_STD)
        with torch.inference_mode():
            torch_out = model(*(torch.from_numpy(feeds[name]) for name in INPUT_NAMES))
        expected = {name: value.numpy() for name, value in torch_out.items()}
        onnx_out = runtime.run(**feeds, whole=True)
        case = {
            "width": width, "height": height, "num_views": views,
            "depth_rel_error": relative_error(onnx_out["depth"], expected["depth"]),
            "depth_initial_rel_error": relative_error(onnx_out["depth_initial"], expected["depth_initial"]),
            "confidence_abs_error_mean": float(np.mean(np.abs(onnx_out["confidence"] - expected["confidence"]))),
        }
        if runtime.has_stages:
            staged = runtime.run(**feeds)
            tiled = runtime.run(**feeds, tile=VERIFY_TILE)
            case["staged_depth_rel_error"] = relative_error(staged["depth"], expected["depth"])
            case["tiled_depth_rel_error"] = relative_error(tiled["depth"], expected["depth"])
        results.append(case)
    return results


def worst_error(parity: list[dict]) -> float:
    """The largest depth error of a verification, over the whole graph and the staged paths."""
    keys = ("depth_rel_error", "staged_depth_rel_error", "tiled_depth_rel_error")
    return max(case[key] for case in parity for key in keys if key in case)


# --- export ---------------------------------------------------------------------------------
def _example_inputs(depth_num: int, num_views: int = 3) -> tuple[torch.Tensor, ...]:
    width, height = TRACE_SIZE
    generator = torch.Generator().manual_seed(0)
    images = torch.randn(1, num_views, 3, height, width, generator=generator)
    proj = torch.eye(4).repeat(1, num_views - 1, 1, 1)
    proj[..., 0, 3] = -5.0
    depth_values = torch.linspace(400.0, 900.0, depth_num).unsqueeze(0)
    k = torch.tensor([[width / 4 * 1.2, 0.0, width / 8], [0.0, width / 4 * 1.2, height / 8], [0.0, 0.0, 1.0]])
    return images, proj, depth_values, torch.linalg.inv(k).unsqueeze(0)


@dataclass(frozen=True)
class GraphSpec:
    """One graph to export: its module, example inputs, names and dynamic axes (``{input: {axis: name}}``,
    outputs included for the TorchScript exporter)."""

    module: torch.nn.Module
    example: tuple
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    dynamic: dict


def graph_specs(model: torch.nn.Module, depth_num: int) -> dict[str, GraphSpec]:
    """The whole network and the runtime's stages (:data:`m3vsnet.runtime.engine.model.STAGES`; no refinement
    stage for a model trained without normal-depth consistency)."""
    example = _example_inputs(depth_num)
    images, proj, depth_values, inv_k = example
    with torch.inference_mode():
        features, guides = model.features_and_guides(images[0])
    variance = torch.rand(depth_num + 2, *features.shape[-2:], features.shape[1],
                          generator=torch.Generator().manual_seed(1))
    variance[[0, -1]] = 0.0
    map_axes = {1: "height_4", 2: "width_4"}
    specs = {
        "network": GraphSpec(_InferenceGraph(model).eval(), example, INPUT_NAMES, OUTPUT_NAMES,
                             {"images": {1: "num_views", 3: "height", 4: "width"}, "proj_matrices": {1: "num_sources"},
                              **{name: map_axes for name in OUTPUT_NAMES}}),
        "features": GraphSpec(_FeatureStage(model).eval(), (images[0],), STAGES["features"][0], STAGES["features"][1],
                              {"images": {0: "views", 2: "height", 3: "width"},
                               "features": {0: "views", 2: "height_4", 3: "width_4"},
                               "guides": {0: "views", 2: "height_4", 3: "width_4"}}),
        "head": GraphSpec(FastHead(model).eval(), (variance, depth_values), STAGES["head"][0], STAGES["head"][1],
                          {"variance": {1: "height_4", 2: "width_4"}, **{name: map_axes for name in STAGES["head"][1]}}),
    }
    if getattr(model, "normal_depth", True):
        depth_initial = torch.linspace(500.0, 700.0, guides.shape[-1]).expand(1, *guides.shape[-2:]).contiguous()
        specs["refine"] = GraphSpec(RefineStage(model).eval(), (depth_initial, inv_k, guides[:1]), STAGES["refine"][0],
                                    STAGES["refine"][1], {"depth_initial": map_axes, "guide": {2: "height_4", 3: "width_4"},
                                                          "depth": map_axes})
    return specs


def _export_dynamo(spec: GraphSpec, path: Path) -> None:
    from torch.export import Dim

    dynamic = {name: ({axis: Dim.DYNAMIC for axis in spec.dynamic[name]} if name in spec.dynamic else None)
               for name in spec.inputs}
    quiet = [logging.getLogger(name) for name in ("onnx_ir", "onnxscript", "torch.onnx", "torch.export")]
    levels = [logger.level for logger in quiet]
    for logger in quiet:
        logger.setLevel(logging.ERROR)
    try:
        program = torch.onnx.export(spec.module, spec.example, dynamo=True, dynamic_shapes=dynamic,
                                    opset_version=OPSET, input_names=list(spec.inputs),
                                    output_names=list(spec.outputs), optimize=True, verify=False, verbose=False)
    finally:
        for logger, level in zip(quiet, levels):
            logger.setLevel(level)
    program.save(str(path), external_data=False)


def _export_torchscript(spec: GraphSpec, path: Path) -> None:
    torch.onnx.export(spec.module, spec.example, str(path), dynamo=False, opset_version=OPSET,
                      input_names=list(spec.inputs), output_names=list(spec.outputs), dynamic_axes=spec.dynamic,
                      do_constant_folding=True)


def _export_graph(spec: GraphSpec, path: Path, exporter: str, what: str) -> str:
    """Export one graph with ``exporter`` ("auto": dynamo, then TorchScript); the exporter used."""
    errors = []
    for name in (("dynamo", "torchscript") if exporter == "auto" else (exporter,)):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                (_export_dynamo if name == "dynamo" else _export_torchscript)(spec, path)
            return name
        except Exception as exc:  # an exporter's failure: try the next one, report all
            errors.append(f"{name}: {exc.__class__.__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}")
            log.warning("the %s exporter failed on the %s (%s)%s", name, what, errors[-1],
                        "; trying the TorchScript exporter" if name == "dynamo" and exporter == "auto" else "")
    raise InputError(f"the {what} could not be exported to ONNX: " + " | ".join(errors))


def _stage_blob(path: Path) -> str:
    """A stage graph as the text of a metadata entry (base64 of the checked ONNX file)."""
    import onnx

    proto = onnx.load(str(path))
    onnx.checker.check_model(proto)
    return base64.b64encode(proto.SerializeToString()).decode("ascii")


def _annotate(path: Path, metadata: dict[str, str]) -> None:
    """Add docs and metadata to the ONNX file at ``path`` (rewritten as one self-contained file)."""
    import onnx

    proto = onnx.load(str(path))
    proto.doc_string = ("M3VSNet (unsupervised multi-metric multi-view stereo) inference network: pyramid "
                        "features, variance cost volume over D fixed hypotheses, 3D U-Net, soft-argmin depth, "
                        "confidence and normal-depth refinement. Exported by m3vsnet.")
    proto.graph.doc_string = proto.doc_string
    for value in proto.graph.input:
        value.doc_string = INPUT_DOCS.get(value.name, "")
    for value in proto.graph.output:
        value.doc_string = OUTPUT_DOCS.get(value.name, "")
    replace_metadata(proto, metadata)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path), save_as_external_data=False)


def set_confidence_threshold(path: str | os.PathLike, threshold: float | None) -> None:
    """Store (or with ``None`` remove) the model's fusion confidence threshold in its metadata, in place
    (written to a temporary file and renamed); every other entry and the graphs stay as they are."""
    import onnx

    if threshold is not None and not 0.0 <= threshold <= 1.0:
        raise InputError(f"the confidence threshold must be in [0, 1], not {threshold}")
    path = Path(path)
    proto = onnx.load(str(path))
    kept = {entry.key: entry.value for entry in proto.metadata_props if entry.key != "confidence_threshold"}
    if threshold is not None:
        kept["confidence_threshold"] = f"{threshold:g}"
    replace_metadata(proto, kept)
    with atomic_path(path) as target:
        onnx.save(proto, str(target), save_as_external_data=False)


def export_model(model: torch.nn.Module, out: str | os.PathLike, depth_num: int, checkpoint: str = "",
                 exporter: str = "auto", verify_cases=VERIFY_CASES, tolerance: float = DEPTH_TOLERANCE,
                 confidence_threshold: float | None = None, int8: bool = True) -> ExportReport:
    """Export ``model`` (an :class:`M3VSNet`) to ``out`` with ``depth_num`` hypotheses, verified.

    ``exporter``: "dynamo" (torch.export), "torchscript", or "auto" (dynamo, falling back to the
    TorchScript exporter if it fails).  Raises :class:`InputError` (and writes nothing) when the
    exported graph does not match PyTorch within ``tolerance``.  ``confidence_threshold``: the fusion
    threshold measured for this model (``bench/calibrate_confidence.py``), stored in the metadata.
    ``int8``: add the quantised int8 head (:func:`~m3vsnet.export.precision.add_int8_head`; about 20 s).
    """
    from m3vsnet import __version__
    from m3vsnet.training.geometry import DEPTH_SCALE, IMAGE_MEAN, IMAGE_STD

    if confidence_threshold is not None and not 0.0 <= confidence_threshold <= 1.0:
        raise InputError(f"--confidence-threshold must be in [0, 1], not {confidence_threshold}")
    if depth_num < 2:
        raise InputError(f"--depth-num must be at least 2, not {depth_num}")
    if depth_num % 8:
        raise InputError(f"--depth-num must be a multiple of 8 (the 3D U-Net halves it three times), not {depth_num}")
    out = Path(out)
    start = time.perf_counter()
    model = model.eval()
    specs = graph_specs(model, depth_num)
    with tempfile.TemporaryDirectory(prefix="m3vsnet-export-") as tmp:
        raw = Path(tmp) / "model.onnx"
        try:
            used = _export_graph(specs["network"], raw, exporter, "network")
            stages = {name: Path(tmp) / f"{name}.onnx" for name in STAGES if name in specs}
            for name, path in stages.items():
                _export_graph(specs[name], path, used, f"{name} stage")
        except InputError as exc:
            raise InputError(exc.message, out) from None
        config = getattr(model, "config", {})
        metadata = {
            "m3vsnet_version": __version__,
            "depth_num": str(depth_num),
            "num_views": "dynamic",
            "image_mean": json.dumps(list(IMAGE_MEAN)),
            "image_std": json.dumps(list(IMAGE_STD)),
            "size_multiple": str(SIZE_MULTIPLE),
            "depth_scale": str(DEPTH_SCALE),
            "feature": str(config.get("feature", "unknown")),
            "normal_depth": str(bool(config.get("normal_depth", True))).lower(),
            "alpha1": str(config.get("alpha1", "")),
            "checkpoint": checkpoint,
            "inputs": json.dumps(INPUT_DOCS),
            "outputs": json.dumps(OUTPUT_DOCS),
            "exporter": used,
            "opset": str(OPSET),
            **({"confidence_threshold": f"{confidence_threshold:g}"} if confidence_threshold is not None else {}),
            **{f"stage_{name}": _stage_blob(path) for name, path in stages.items()},
        }
        _annotate(raw, metadata)
        parity = verify_onnx(raw, model, depth_num, verify_cases)
        worst = worst_error(parity)
        if not worst <= tolerance:
            raise InputError(f"refusing to write the model: the exported depth differs from PyTorch by "
                             f"{worst:.2e} (relative) > {tolerance:.0e}; parity: {parity}", out)
        metadata["verification"] = json.dumps({"tolerance": tolerance, "cases": parity})
        _annotate(raw, metadata)
        if int8:
            add_int8_head(raw, verify_cases=verify_cases)  # measures every precision here, int8 included
        else:
            precisions = measure_precisions(raw, depth_num, verify_cases)
            if precisions:
                metadata["precision_errors"] = json.dumps(precisions)
                _annotate(raw, metadata)
        with atomic_path(out) as target:
            shutil.copyfile(raw, target)
    report = ExportReport(out, depth_num, "dynamic", used, time.perf_counter() - start, parity)
    log.info("%s", report.format())
    return report


def export_checkpoint(checkpoint: str | os.PathLike, out: str | os.PathLike, depth_num: int = 192,
                      exporter: str = "auto", verify_cases=VERIFY_CASES,
                      confidence_threshold: float | None = None, int8: bool = True) -> ExportReport:
    """``m3vsnet export``: a checkpoint to a verified ONNX model with ``depth_num`` hypotheses."""
    model = load_network(checkpoint)
    label = f"{Path(checkpoint).name} sha256:{file_sha256(checkpoint)}"
    return export_model(model, out, depth_num, label, exporter, verify_cases,
                        confidence_threshold=confidence_threshold, int8=int8)
