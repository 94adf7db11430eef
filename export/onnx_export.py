"""Checkpoint -> one self-contained ONNX file with a fixed number of depth hypotheses, verified.

The exported graph is the whole inference network (features, variance cost volume, 3D U-Net,
softmax, soft-argmin, confidence, normal-depth refinement).  Its contract
(:mod:`m3vsnet.runtime.model` reads it):

* inputs ``images`` (1, N, 3, H, W) float32 ImageNet-normalised RGB, H and W multiples of 32;
  ``proj_matrices`` (1, N-1, 4, 4) = ``P_src @ inv(P_ref)`` at the 1/4 depth-map scale;
  ``depth_values`` (1, D) the hypotheses (D fixed at export); ``inv_intrinsics`` (1, 3, 3) the
  inverse of the reference's 1/4 K;
* outputs ``depth`` (refined), ``depth_initial`` and ``confidence``, each (1, H/4, W/4);
* H and W dynamic, N dynamic (the network folds the sources into the batch), D fixed;
* string metadata: ``m3vsnet_version``, ``depth_num``, ``num_views``, ``image_mean``, ``image_std``,
  ``size_multiple``, ``depth_scale``, ``feature``, ``normal_depth``, ``alpha1``, ``checkpoint``
  (file name and sha256), ``inputs``/``outputs`` (docs), ``exporter``, ``opset``, ``verification``.

Before the file is written, the model runs in onnxruntime on a synthetic scene's views at two
sizes (and two numbers of views) and is compared with PyTorch; a relative depth error above
:data:`DEPTH_TOLERANCE` anywhere refuses the export (nothing is written).
"""

from __future__ import annotations

import hashlib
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

from m3vsnet.runtime.atomic import atomic_path
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.model import INPUT_NAMES, OUTPUT_NAMES

log = logging.getLogger("m3vsnet")

#: Largest accepted relative error of the exported depth map against PyTorch (any pixel).
DEPTH_TOLERANCE = 1e-4
SIZE_MULTIPLE = 32
OPSET = 18
#: Input sizes (width, height) and numbers of views of the parity check.
VERIFY_CASES: tuple[tuple[int, int, int], ...] = ((160, 128, 3), (224, 160, 4))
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
        return max((case["depth_rel_error"] for case in self.parity), default=float("nan"))

    def format(self) -> str:
        cases = ", ".join(f"{c['width']}x{c['height']} N={c['num_views']}: {c['depth_rel_error']:.2e}"
                          for c in self.parity)
        return (f"exported {self.path} (D={self.depth_num}, N={self.num_views}, {self.exporter} exporter, "
                f"{self.seconds:.1f} s); depth relative error vs PyTorch: {cases}")


class _InferenceGraph(torch.nn.Module):
    """The network with tuple outputs in contract order (ONNX outputs are positional)."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, images, proj_matrices, depth_values, inv_intrinsics):
        out = self.model(images, proj_matrices, depth_values, inv_intrinsics)
        return out["depth"], out["depth_initial"], out["confidence"]


def file_sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_network(checkpoint: str | os.PathLike) -> torch.nn.Module:
    """The M3VSNet of a checkpoint in eval mode (:class:`InputError` naming the file when it is not
    ours, truncated or of another architecture)."""
    from m3vsnet.training.checkpoint import build_model_from_checkpoint

    return build_model_from_checkpoint(checkpoint).eval()


# --- verification inputs ---------------------------------------------------------------------
def synthetic_views(width: int, height: int, num_views: int, seed: int = 7):
    """A synthetic scene's first ``num_views`` views at ``width x height``: (uint8 images, Cameras).

    Rendered by :func:`m3vsnet.runtime.synthetic.make_synthetic_scene` (real surfaces, textures and
    a DTU-like rig), so the parity check sees realistic images, cameras and depth ranges.
    """
    from m3vsnet.runtime.images import read_image
    from m3vsnet.runtime.scene import load_scene
    from m3vsnet.runtime.synthetic import make_synthetic_scene

    with tempfile.TemporaryDirectory(prefix="m3vsnet-verify-") as tmp:
        root = make_synthetic_scene(Path(tmp) / "scene", seed=seed, width=width, height=height,
                                    num_views=max(num_views, 3))
        scene = load_scene(root)
        ref = scene.view_ids[0]
        ids = [ref] + scene.sources(ref, num_views - 1)
        return [read_image(scene.views[i].image_path) for i in ids], [scene.views[i].cam for i in ids]


def network_feeds(images, cams, depth_num: int, mean, std) -> dict[str, np.ndarray]:
    """NumPy inputs of the network for views (the runtime's own preprocessing, so it is checked too)."""
    from m3vsnet.runtime.inference import network_inputs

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
    relative depth error (and confidence difference)."""
    import onnxruntime as ort

    from m3vsnet.training.geometry import IMAGE_MEAN, IMAGE_STD

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.log_severity_level = 3
    session = ort.InferenceSession(str(onnx_path), sess_options=options, providers=["CPUExecutionProvider"])
    results = []
    for width, height, views in cases:
        views = views if dynamic_views else fixed_views
        images, cams = synthetic_views(width, height, views)
        feeds = network_feeds(images, cams, depth_num, IMAGE_MEAN, IMAGE_STD)
        known = {i.name for i in session.get_inputs()}  # inv_intrinsics is absent without the refinement
        onnx_out = dict(zip(OUTPUT_NAMES, session.run(list(OUTPUT_NAMES),
                                                      {k: v for k, v in feeds.items() if k in known})))
        with torch.inference_mode():
            torch_out = model(*(torch.from_numpy(feeds[name]) for name in INPUT_NAMES))
        results.append({
            "width": width, "height": height, "num_views": views,
            "depth_rel_error": relative_error(onnx_out["depth"], torch_out["depth"].numpy()),
            "depth_initial_rel_error": relative_error(onnx_out["depth_initial"], torch_out["depth_initial"].numpy()),
            "confidence_abs_error_mean": float(np.mean(np.abs(onnx_out["confidence"]
                                                              - torch_out["confidence"].numpy()))),
        })
    return results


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


def _export_dynamo(graph: torch.nn.Module, example, path: Path) -> None:
    from torch.export import Dim

    dynamic = {"images": {1: Dim.DYNAMIC, 3: Dim.DYNAMIC, 4: Dim.DYNAMIC}, "proj_matrices": {1: Dim.DYNAMIC},
               "depth_values": None, "inv_intrinsics": None}
    quiet = [logging.getLogger(name) for name in ("onnx_ir", "onnxscript", "torch.onnx", "torch.export")]
    levels = [logger.level for logger in quiet]
    for logger in quiet:
        logger.setLevel(logging.ERROR)
    try:
        program = torch.onnx.export(graph, example, dynamo=True, dynamic_shapes=dynamic, opset_version=OPSET,
                                    input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
                                    optimize=True, verify=False, verbose=False)
    finally:
        for logger, level in zip(quiet, levels):
            logger.setLevel(level)
    program.save(str(path), external_data=False)


def _export_torchscript(graph: torch.nn.Module, example, path: Path) -> None:
    dynamic = {"images": {1: "num_views", 3: "height", 4: "width"}, "proj_matrices": {1: "num_sources"},
               "depth": {1: "height_4", 2: "width_4"}, "depth_initial": {1: "height_4", 2: "width_4"},
               "confidence": {1: "height_4", 2: "width_4"}}
    torch.onnx.export(graph, example, str(path), dynamo=False, opset_version=OPSET, input_names=list(INPUT_NAMES),
                      output_names=list(OUTPUT_NAMES), dynamic_axes=dynamic, do_constant_folding=True)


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
    del proto.metadata_props[:]
    for key, text in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, str(text)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path), save_as_external_data=False)


def export_model(model: torch.nn.Module, out: str | os.PathLike, depth_num: int, checkpoint: str = "",
                 exporter: str = "auto", verify_cases=VERIFY_CASES, tolerance: float = DEPTH_TOLERANCE
                 ) -> ExportReport:
    """Export ``model`` (an :class:`M3VSNet`) to ``out`` with ``depth_num`` hypotheses, verified.

    ``exporter``: "dynamo" (torch.export), "torchscript", or "auto" (dynamo, falling back to the
    TorchScript exporter if it fails).  Raises :class:`InputError` (and writes nothing) when the
    exported graph does not match PyTorch within ``tolerance``.
    """
    from m3vsnet import __version__
    from m3vsnet.training.geometry import DEPTH_SCALE, IMAGE_MEAN, IMAGE_STD

    if depth_num < 2:
        raise InputError(f"--depth-num must be at least 2, not {depth_num}")
    if depth_num % 8:
        raise InputError(f"--depth-num must be a multiple of 8 (the 3D U-Net halves it three times), not {depth_num}")
    out = Path(out)
    start = time.perf_counter()
    model = model.eval()
    graph = _InferenceGraph(model).eval()
    example = _example_inputs(depth_num)
    with tempfile.TemporaryDirectory(prefix="m3vsnet-export-") as tmp:
        raw = Path(tmp) / "model.onnx"
        used = None
        errors = []
        for name in (("dynamo", "torchscript") if exporter == "auto" else (exporter,)):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    (_export_dynamo if name == "dynamo" else _export_torchscript)(graph, example, raw)
                used = name
                break
            except Exception as exc:  # an exporter's failure: try the next one, report all
                errors.append(f"{name}: {exc.__class__.__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}")
                log.warning("the %s exporter failed (%s)%s", name, errors[-1],
                            "; trying the TorchScript exporter" if name == "dynamo" and exporter == "auto" else "")
        if used is None:
            raise InputError("the model could not be exported to ONNX: " + " | ".join(errors), out)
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
        }
        _annotate(raw, metadata)
        parity = verify_onnx(raw, model, depth_num, verify_cases)
        worst = max(case["depth_rel_error"] for case in parity)
        if not worst <= tolerance:
            raise InputError(f"refusing to write the model: the exported depth differs from PyTorch by "
                             f"{worst:.2e} (relative) > {tolerance:.0e}; parity: {parity}", out)
        metadata["verification"] = json.dumps({"tolerance": tolerance, "cases": parity})
        _annotate(raw, metadata)
        with atomic_path(out) as target:
            shutil.copyfile(raw, target)
    report = ExportReport(out, depth_num, "dynamic", used, time.perf_counter() - start, parity)
    log.info("%s", report.format())
    return report


def export_checkpoint(checkpoint: str | os.PathLike, out: str | os.PathLike, depth_num: int = 192,
                      exporter: str = "auto", verify_cases=VERIFY_CASES) -> ExportReport:
    """``m3vsnet export``: a checkpoint to a verified ONNX model with ``depth_num`` hypotheses."""
    model = load_network(checkpoint)
    label = f"{Path(checkpoint).name} sha256:{file_sha256(checkpoint)}"
    return export_model(model, out, depth_num, label, exporter, verify_cases)
