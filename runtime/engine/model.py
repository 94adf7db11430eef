"""Loading an exported M3VSNet ONNX model: metadata, threads, one onnxruntime session.

The model contract (written by :mod:`m3vsnet.export`, read here):

* inputs ``images`` (1, N, 3, H, W) float32 normalised, ``proj_matrices`` (1, N-1, 4, 4),
  ``depth_values`` (1, D), ``inv_intrinsics`` (1, 3, 3) (absent from a model without the normal-depth
  refinement, its only user); H and W multiples of ``size_multiple``;
* outputs ``depth``, ``depth_initial``, ``confidence`` (1, H/4, W/4);
* string metadata: ``m3vsnet_version``, ``depth_num``, ``num_views`` (``"dynamic"`` or an int),
  ``image_mean`` and ``image_std`` (JSON lists), ``size_multiple``, ``depth_scale``, ``feature``,
  ``normal_depth``, ``checkpoint`` and the input/output docs;
* the same network cut in two around the cost volume, as two more ONNX graphs carried in the
  metadata (``stage_features``, ``stage_head``: base64), see :data:`STAGES`.  The runtime runs
  these: the feature stage on all views, the variance volume in NumPy
  (:mod:`m3vsnet.runtime.engine.costvolume`, no GridSample), then the head on one window of the depth map
  at a time (:mod:`m3vsnet.runtime.engine.tiling`), which bounds the memory at any resolution.  A model
  without them, or with the head of an earlier export, runs whole, through the main graph.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from m3vsnet.runtime.engine import warpkernel
from m3vsnet.runtime.errors import InputError

log = logging.getLogger("m3vsnet")

#: The model bundled with the package (absent until a trained model is shipped).
BUNDLED_MODELS_DIR = Path(__file__).resolve().parents[1] / "models"  # runtime/models (package data)
#: The default model: the paper's D=192 hypotheses.
DEFAULT_MODEL_PATH = BUNDLED_MODELS_DIR / "m3vsnet_d192.onnx"
#: The recipe's first stage (whole views, D=48; ``training/configs/default_model_stage1.pt``) exported
#: with that D: the built-in demo uses it, since on the demo's object scene it is more accurate than the
#: second stage (2.3 vs 4.1 mm overall; the second stage carries a +3.8 mm depth bias there) and faster.
DEMO_MODEL_PATH = BUNDLED_MODELS_DIR / "m3vsnet_d48.onnx"

INPUT_NAMES = ("images", "proj_matrices", "depth_values", "inv_intrinsics")
#: ``inv_intrinsics`` feeds only the normal-depth refinement: a model without it has no such input.
REQUIRED_INPUTS = INPUT_NAMES[:3]
OUTPUT_NAMES = ("depth", "depth_initial", "confidence")
#: The whole graph's inputs and outputs as the contract states them: shape (N views, the reference
#: first; H, W the input size, multiples of ``size_multiple``; D fixed at export) and units.  What each
#: one means is in the model's own metadata (``inputs``, ``outputs``); ``m3vsnet info MODEL.onnx`` prints both.
GRAPH_IO: dict[str, tuple[str, str]] = {
    "images": ("(1, N, 3, H, W)", "none: RGB in [0, 1], then (x - image_mean) / image_std"),
    "proj_matrices": ("(1, N-1, 4, 4)", "depth-map pixels and scene units (those of the cams' translations)"),
    "depth_values": ("(1, D)", "scene units (those of the cams' translations: mm for DTU)"),
    "inv_intrinsics": ("(1, 3, 3)", "1 / depth-map pixel (K of the depth map, 1/4 of the input)"),
    "depth": ("(1, H/4, W/4)", "scene units (those of depth_values)"),
    "depth_initial": ("(1, H/4, W/4)", "scene units (those of depth_values)"),
    "confidence": ("(1, H/4, W/4)", "probability, 0 to 1"),
}
#: The runtime's stages: name -> (inputs, outputs).  ``features``: views ``(V, 3, H, W)``
#: normalised -> ``features`` ``(V, 32, H/4, W/4)`` and ``guides`` (each image in [0, 1] on the depth
#: map's grid, ``(V, 3, H/4, W/4)``).  ``head``: ``variance`` ``(D + 2, h, w, 32)``, a window of the
#: depth map's variance volume, depth-major and channels last, with one zero plane at each end (the
#: first 3D convolution's padding), and ``depth_values`` ``(1, D)`` -> ``depth_initial`` and
#: ``confidence`` over the window (h, w multiples of 8).  ``refine``: the normal-depth refinement of
#: the whole map, ``depth_initial`` ``(1, h, w)``, ``inv_intrinsics`` ``(1, 3, 3)`` of the depth map's
#: camera and the reference's ``guide`` ``(1, 3, h, w)`` -> ``depth``; absent from a model trained
#: without it (its depth is ``depth_initial``).  The refinement has its own stage so that it runs in
#: fp32 whatever the head's precision (:mod:`m3vsnet.runtime.engine.backends`).
STAGES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "features": (("images",), ("features", "guides")),
    "head": (("variance", "depth_values"), ("depth_initial", "confidence")),
    "refine": (("depth_initial", "inv_intrinsics", "guide"), ("depth",)),
}
#: Metadata entry of the head stage quantised to int8 (:mod:`m3vsnet.export.precision`), run for
#: ``--precision int8`` in place of ``stage_head``.
INT8_HEAD = "stage_head_int8"
#: The head of earlier exports, with the refinement inside (still run, in fp32 only).
HEAD_WITH_REFINEMENT = (("variance", "depth_values", "inv_intrinsics", "guide"), OUTPUT_NAMES)
#: Rank of the head's ``variance`` input in this layout (earlier exports took ``(1, 32, D, h, w)``).
HEAD_VARIANCE_RANK = 4
REQUIRED_METADATA = ("m3vsnet_version", "depth_num", "num_views", "image_mean", "image_std",
                     "size_multiple", "depth_scale")


@dataclass(frozen=True)
class ModelInfo:
    """What the runtime knows about an exported model (from its metadata)."""

    path: Path
    depth_num: int
    num_views: int | None  # None = dynamic
    image_mean: tuple[float, float, float]
    image_std: tuple[float, float, float]
    size_multiple: int
    depth_scale: int
    feature: str = "unknown"
    normal_depth: bool = True
    checkpoint: str = ""
    version: str = ""
    tile: str = "none"
    #: The fusion confidence threshold measured for this model on validation scenes (metadata
    #: ``confidence_threshold``); None for models exported without one (fusion then uses its preset).
    confidence_threshold: float | None = None
    metadata: dict = field(default_factory=dict, compare=False, repr=False)

    def describe(self) -> str:
        views = "dynamic" if self.num_views is None else str(self.num_views)
        threshold = "" if self.confidence_threshold is None else f", fusion threshold {self.confidence_threshold:g}"
        return (f"{self.path.name}: D={self.depth_num}, views={views}, feature={self.feature}, "
                f"normal_depth={self.normal_depth}{threshold}, from {self.checkpoint or 'unknown checkpoint'}")


def describe_precision_error(label: str, measured: dict) -> str:
    """One line of an entry of the metadata's ``precision_errors`` (``label``: what ran, e.g. "int8")."""
    return (f"{label} vs fp32 at export: depth within 0.1 % on {measured['within_0.1pct'] * 100:.2f} % of "
            f"pixels, mean abs {measured['mean_abs']:.3g}, max relative {measured['max_rel']:.2e}")


def physical_cores() -> int:
    """The number of physical CPU cores (logical cores share one FPU; more threads only contend)."""
    try:
        import psutil

        count = psutil.cpu_count(logical=False)
        if count:
            return int(count)
    except ImportError:  # pragma: no cover - psutil is a base dependency
        pass
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def parse_metadata(props: dict[str, str], path: Path) -> ModelInfo:
    """Check and decode the metadata of a model; :class:`InputError` naming ``path`` if it is not ours."""
    missing = [key for key in REQUIRED_METADATA if key not in props]
    if missing:
        raise InputError(f"not an M3VSNet model exported by m3vsnet: metadata {', '.join(missing)} missing", path)
    try:
        depth_num = int(props["depth_num"])
        views_text = props["num_views"]
        num_views = None if views_text == "dynamic" else int(views_text)
        mean = tuple(float(v) for v in json.loads(props["image_mean"]))
        std = tuple(float(v) for v in json.loads(props["image_std"]))
        size_multiple = int(props["size_multiple"])
        depth_scale = int(props["depth_scale"])
        threshold = float(props["confidence_threshold"]) if props.get("confidence_threshold") else None
    except (ValueError, TypeError, json.JSONDecodeError) as exc:
        raise InputError(f"model metadata is malformed ({exc})", path) from None
    if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
        raise InputError("model metadata image_mean/image_std must be 3 numbers (std > 0)", path)
    if depth_num < 2 or size_multiple < 1 or depth_scale < 1 or (num_views is not None and num_views < 2):
        raise InputError("model metadata has an impossible depth_num, num_views, size_multiple or depth_scale",
                         path)
    if threshold is not None and not 0.0 <= threshold <= 1.0:
        raise InputError(f"model metadata confidence_threshold must be in [0, 1], not {threshold:g}", path)
    return ModelInfo(path=path, depth_num=depth_num, num_views=num_views, image_mean=mean, image_std=std,
                     size_multiple=size_multiple, depth_scale=depth_scale,
                     feature=props.get("feature", "unknown"),
                     normal_depth=props.get("normal_depth", "true").lower() == "true",
                     checkpoint=props.get("checkpoint", ""), version=props.get("m3vsnet_version", ""),
                     tile=props.get("tile", "none"), confidence_threshold=threshold, metadata=dict(props))


def check_output_ranks(session, path: Path, what: str) -> None:
    """:class:`InputError` unless the depth, depth_initial and confidence outputs are maps ``(1, h, w)``.

    A graph of another kind with copied metadata is refused at load, before any view is written.
    """
    for output in session.get_outputs():
        if output.name not in OUTPUT_NAMES or output.shape is None:
            continue
        shape = list(output.shape)
        if shape and (len(shape) != 3 or (isinstance(shape[0], int) and shape[0] != 1)):
            raise InputError(f"the {what}'s {output.name} output has shape {shape}, not (1, H/4, W/4): "
                             f"not an M3VSNet depth model", path)


def resolve_model_path(path: str | os.PathLike | None) -> Path:
    """``path``, or the bundled default model; :class:`InputError` when the file is absent."""
    if path is None:
        if not DEFAULT_MODEL_PATH.is_file():
            raise InputError("no bundled model in this install; pass --model MODEL.onnx "
                             "(make one with `m3vsnet export CHECKPOINT --out MODEL.onnx`)", DEFAULT_MODEL_PATH)
        return DEFAULT_MODEL_PATH
    path = Path(path)
    if path.is_dir():
        raise InputError("is a folder, not an ONNX model file", path)
    if not path.is_file():
        raise InputError("model file is missing", path)
    return path


class DepthModel:
    """An exported model with its stages on the selected engine (:mod:`m3vsnet.runtime.engine.backends`),
    created once and reused for every view.

    ``backend`` (``auto``, ``onnxruntime``, ``openvino``) and ``precision`` (``auto``, ``fp32``,
    ``bf16``, ``int8``: the model's quantised head) choose the engine of the stages and the head's
    precision (the features and the refinement stay fp32; :func:`~m3vsnet.runtime.engine.backends.select`);
    ``selection`` says what was chosen and ``describe_run()`` what runs; ``cpu_only`` keeps it off the
    CUDA provider.
    """

    def __init__(self, path: str | os.PathLike | None = None, threads: int | None = None,
                 backend: str = "auto", precision: str = "auto", cpu_only: bool = False):
        from m3vsnet.runtime.engine.backends import OnnxRuntimeGraph, measured_bf16_agreement, select
        from m3vsnet.runtime.runs.fingerprint import file_sha256

        self.path = resolve_model_path(path)
        self.threads = threads or physical_cores()
        # auto's bf16 needs this model's bf16 depth measured on real views for this CPU's kind of bf16 unit
        agreement = measured_bf16_agreement(file_sha256(self.path)) if precision == "auto" else None
        self.selection = select(backend, precision, cpu_only=cpu_only, bf16_agreement=agreement)
        # The whole graph (always onnxruntime: OpenVINO's bf16 is wrong in the warp and variance) carries
        # the metadata, runs models without stages and, on the CUDA provider, every view.
        try:
            self.whole = OnnxRuntimeGraph(str(self.path), self.threads, self.selection.device,
                                          outputs=list(OUTPUT_NAMES))
        except Exception as exc:  # onnxruntime raises its own exception types for corrupt files
            first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
            raise InputError(f"not a loadable ONNX model ({first_line[:200]})", self.path) from None
        self.session = self.whole.session
        props = dict(self.session.get_modelmeta().custom_metadata_map)
        self.info = parse_metadata(props, self.path)
        self._check_signature()
        #: precision per stage as run ("fp32", "bf16" or "int8"), and notes on fallbacks (see describe_run)
        self.stage_precision: dict[str, str] = {}
        self.notes: list[str] = []
        self.stages = None if self.selection.device == "cuda" else self._load_stages(props)
        # the staged path's volume memory, reused from view to view: one per thread, so that threads
        # sharing the model never write one volume at once
        self._local = threading.local()

    def _load_stages(self, props: dict[str, str]) -> dict | None:
        """The stage graphs carried in the metadata on the selected engine (None for a model exported
        without them, or with the head of the earliest layout)."""
        import base64

        from m3vsnet.runtime.engine.backends import make_graph

        if not all(f"stage_{name}" in props for name in ("features", "head")):
            return None
        precision = self.selection.precision
        keys = {name: f"stage_{name}" for name in STAGES}
        if precision == "int8":
            if INT8_HEAD not in props:
                raise InputError("--precision int8: this model has no int8 head (it was exported without one, or "
                                 f"before int8 support); add one with `m3vsnet quantize {self.path}`, or use "
                                 "--precision fp32 or bf16", self.path)
            keys["head"] = INT8_HEAD
        warpkernel.warm_up()  # the cost volume's kernel loads while the stages compile
        blobs = {}
        for name, key in keys.items():
            if key in props:
                try:
                    blobs[name] = base64.b64decode(props[key], validate=True)
                except ValueError as exc:
                    raise InputError(f"the model's {name} stage cannot be loaded ({str(exc)[:200]})", self.path) from None
        stages = {}
        for name, graph in blobs.items():
            # bf16 in the head only: in the features it multiplies the depth error for little time saved
            # (docs/benchmarks.md, backends)
            stage_precision = precision if name == "head" else "fp32"
            try:
                stage = make_graph(graph, self.selection, self.threads, stage_precision, arena=name == "head",
                                   cache=4 if name == "features" else 2)
                head_refines = name == "head" and "depth" in stage.outputs
                if head_refines and stage_precision != "fp32":
                    stage_precision = "fp32"
                    stage = make_graph(graph, self.selection, self.threads, "fp32", arena=True)
                    self.notes.append(f"the head runs in fp32, not {precision}: this export has the refinement "
                                      "inside its head (export it again for a separate fp32 refinement stage)")
                    log.warning("%s: %s", self.path.name, self.notes[-1])
            except Exception as exc:  # a corrupt graph (onnxruntime's or OpenVINO's own types)
                raise InputError(f"the model's {name} stage cannot be loaded ({str(exc).splitlines()[0][:200]})",
                                 self.path) from None
            if name == "head" and stage.input_rank("variance") != HEAD_VARIANCE_RANK:
                log.warning("%s carries the stages of an earlier export; it runs as one graph (memory grows "
                            "with the resolution, no tiles): export it again for the staged, tiled path", self.path)
                self.notes.append("an earlier export's stages: the whole graph runs (fp32 onnxruntime)")
                return None
            inputs, outputs = HEAD_WITH_REFINEMENT if head_refines else STAGES[name]
            missing = [n for n in outputs if n not in stage.outputs] + [n for n in inputs[:2] if n not in stage.inputs]
            if missing:
                raise InputError(f"the model's {name} stage lacks {missing}", self.path)
            stage.outputs = list(outputs)
            stages[name] = stage
            self.stage_precision[name] = stage_precision
        if "depth" not in stages["head"].outputs and "refine" not in stages and self.info.normal_depth:
            raise InputError("the model's head stage leaves out the refinement but it has no refine stage", self.path)
        return stages

    @property
    def has_stages(self) -> bool:
        """Whether the model runs in stages (tiled, GridSample-free); False for a model without them and
        on the CUDA provider, which runs the whole graph."""
        return self.stages is not None

    def describe_run(self) -> str:
        """One line: the engine, device and each stage's precision, and any fallback."""
        from m3vsnet.runtime.engine.backends import engine_version

        sel = self.selection
        engine = f"{sel.backend} {engine_version(sel.backend)}"
        if not self.has_stages:
            where = "CUDA GPU" if sel.device == "cuda" else "CPU"
            text = f"network: whole graph, onnxruntime {engine_version('onnxruntime')} fp32 on the {where}"
        else:
            parts = [f"features {self.stage_precision['features']}", f"head {self.stage_precision['head']}"]
            if "refine" in self.stages:
                parts.append("refinement fp32")
            elif "depth" in self.stages["head"].outputs:
                parts[-1] += " (refinement inside)"
            volume = "fused kernel (Numba)" if warpkernel.available() else "NumPy"
            text = f"network: {engine} on the CPU, {self.threads} threads: {', '.join(parts)}; cost volume float32 {volume}"
        text += f" ({sel.reason})" if sel.reason else ""
        error = self.precision_error()
        if error:
            text += f"; {error}"
        return text + "".join(f"; {note}" for note in self.notes)

    def precision_error(self) -> str:
        """What the export measured of the head's non-fp32 precision in use (metadata ``precision_errors``:
        per precision, and per ``precision@backend`` where engines were measured apart)."""
        precision = self.stage_precision.get("head", "fp32")
        if precision == "fp32":
            return ""
        try:
            errors = json.loads(self.info.metadata.get("precision_errors", "{}"))
            measured = errors.get(f"{precision}@{self.selection.backend}") or errors.get(precision)
        except (json.JSONDecodeError, AttributeError):
            measured = None
        if not measured:
            return f"{precision} depth error not measured at export"
        return describe_precision_error(precision, measured)

    def run_features(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The feature stage on views ``(V, 3, H, W)``: ``(features, guides)``."""
        features, guides = self.stages["features"].run({"images": np.ascontiguousarray(images, dtype=np.float32)})
        return features, guides

    def run_head(self, variance: np.ndarray, depth_values: np.ndarray, inv_intrinsics: np.ndarray,
                 guide: np.ndarray) -> dict[str, np.ndarray]:
        """The head stage on one window's variance volume ``(D + 2, h, w, C)`` (zero end planes, see
        :data:`STAGES`): ``{"depth_initial", "confidence"}`` (and ``"depth"`` for a head of an earlier
        export, which refines inside; ``inv_intrinsics`` and ``guide`` of the window feed only that)."""
        head = self.stages["head"]
        feeds = {"variance": variance, "depth_values": depth_values, "inv_intrinsics": inv_intrinsics, "guide": guide}
        values = head.run({name: np.ascontiguousarray(feeds[name], dtype=np.float32) for name in head.inputs})
        return dict(zip(head.outputs, values))

    def prepare(self, variance_shape: tuple[int, ...], window: tuple[int, int], depth_map: tuple[int, int]) -> None:
        """Start compiling, on threads, the head for windows of ``window`` ``(h, w)`` with a volume of
        ``variance_shape`` and the refinement for a depth map of ``depth_map`` ``(h, w)``, where the engine
        compiles per shape (OpenVINO): the compilation then overlaps the first view's cost volume."""
        window_shapes = {"variance": tuple(variance_shape), "depth_values": (1, int(variance_shape[0]) - 2),
                         "inv_intrinsics": (1, 3, 3), "guide": (1, 3, *window)}
        head = self.stages["head"]
        head.prepare({name: window_shapes[name] for name in head.inputs})
        refine = self.stages.get("refine")
        if refine is not None:
            map_shapes = {"depth_initial": (1, *depth_map), "inv_intrinsics": (1, 3, 3), "guide": (1, 3, *depth_map)}
            refine.prepare({name: map_shapes[name] for name in refine.inputs})

    def run_refine(self, depth_initial: np.ndarray, inv_intrinsics: np.ndarray, guide: np.ndarray) -> np.ndarray:
        """The refined depth ``(1, h, w)`` of the whole map (``depth_initial`` for a model without the
        refinement)."""
        stage = self.stages.get("refine")
        if stage is None:
            return depth_initial.copy()
        feeds = {"depth_initial": depth_initial, "inv_intrinsics": inv_intrinsics, "guide": guide}
        refined = stage.run({name: np.ascontiguousarray(feeds[name], dtype=np.float32) for name in stage.inputs})[0]
        broken = ~np.isfinite(refined) & np.isfinite(depth_initial)
        if broken.any():
            # A guard: the refinement is finite wherever its input is (the zero normal of a border pixel
            # beside a depth edge, tests/test_onnx_standalone.py).  Exports made before that fix divided
            # 0 by 0 there, and some engines let the NaN through: such a pixel keeps its initial depth, as
            # the refinement does for a pixel with no usable neighbour.
            log.warning("%s: the refinement gave %d non-finite pixels; they keep their initial depth (an export "
                        "of an earlier version: export it again)", self.path.name, int(broken.sum()))
            refined = np.where(broken, depth_initial, refined)
        return refined

    def _check_signature(self) -> None:
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name for o in self.session.get_outputs()}
        self.input_names = [n for n in INPUT_NAMES if n in inputs]
        missing = [n for n in REQUIRED_INPUTS if n not in inputs] + [n for n in OUTPUT_NAMES if n not in outputs]
        if missing:
            raise InputError(f"model lacks the inputs/outputs {missing} of an M3VSNet model", self.path)
        check_output_ranks(self.session, self.path, "model")
        depth_dim = inputs["depth_values"].shape[1]
        if isinstance(depth_dim, int) and depth_dim != self.info.depth_num:
            raise InputError(f"model metadata says D={self.info.depth_num} but its depth_values input takes "
                             f"{depth_dim}", self.path)
        views_dim = inputs["images"].shape[1]
        if isinstance(views_dim, int) and self.info.num_views not in (None, views_dim):
            raise InputError(f"model metadata says N={self.info.num_views} but its images input takes {views_dim}",
                             self.path)

    def check_request(self, depth_num: int | None = None, num_views: int | None = None) -> None:
        """:class:`InputError` when ``depth_num`` or ``num_views`` differ from what the model was exported for."""
        info = self.info
        if depth_num is not None and depth_num != info.depth_num:
            raise InputError(f"the model was exported with D={info.depth_num} depth hypotheses, but D={depth_num} "
                             f"was asked; export it again with --depth-num {depth_num}", self.path)
        if num_views is not None and info.num_views is not None and num_views != info.num_views:
            raise InputError(f"the model takes exactly {info.num_views} views (reference + {info.num_views - 1} "
                             f"sources), but {num_views} were asked", self.path)
        if num_views is not None and num_views < 2:
            raise InputError(f"at least 2 views (reference + 1 source) are needed, not {num_views}", self.path)

    def run(self, images: np.ndarray, proj_matrices: np.ndarray, depth_values: np.ndarray,
            inv_intrinsics: np.ndarray, tile: int | tuple[int, int] | None = None, margin: int | None = None,
            whole: bool = False) -> dict[str, np.ndarray]:
        """Run the network on prepared float32 inputs; returns ``{"depth", "depth_initial", "confidence"}``.

        With stages (and not ``whole``) the depth map is computed in tiles of ``tile`` depth-map pixels
        (a side or ``(w, h)``; None = one tile) with ``margin`` pixels of context (:mod:`m3vsnet.runtime.engine.tiling`); else the
        whole graph runs at once.
        """
        from m3vsnet.runtime.engine.tiling import DEFAULT_MARGIN, run_tiled

        feeds = {"images": np.ascontiguousarray(images, dtype=np.float32),
                 "proj_matrices": np.ascontiguousarray(proj_matrices, dtype=np.float32),
                 "depth_values": np.ascontiguousarray(depth_values, dtype=np.float32),
                 "inv_intrinsics": np.ascontiguousarray(inv_intrinsics, dtype=np.float32)}
        height, width = feeds["images"].shape[-2:]
        multiple = self.info.size_multiple
        if height % multiple or width % multiple:
            raise InputError(f"network input {width}x{height} is not a multiple of {multiple}", self.path)
        if feeds["depth_values"].shape[-1] != self.info.depth_num:
            self.check_request(depth_num=feeds["depth_values"].shape[-1])
        if self.has_stages and not whole:
            intrinsic = np.linalg.inv(feeds["inv_intrinsics"][0].astype(np.float64))
            return run_tiled(self, feeds["images"], feeds["proj_matrices"], feeds["depth_values"], intrinsic, tile,
                             DEFAULT_MARGIN if margin is None else margin, self.threads, self._thread_buffers())
        values = self.whole.run({name: feeds[name] for name in self.input_names})
        return dict(zip(OUTPUT_NAMES, values))


    def _thread_buffers(self) -> dict:
        """This thread's reusable volume memory (:func:`~m3vsnet.runtime.engine.tiling.run_tiled`)."""
        buffers = getattr(self._local, "buffers", None)
        if buffers is None:
            buffers = self._local.buffers = {}
        return buffers


def load_model(path: str | os.PathLike | None = None, threads: int | None = None, backend: str = "auto",
               precision: str = "auto") -> DepthModel:
    """Load an exported model (the bundled default when ``path`` is None)."""
    return DepthModel(path, threads, backend, precision)
