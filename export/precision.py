"""The head stage below fp32: its int8 form (quantised here) and each precision's measured depth error.

**int8.**  The runtime's head stage (the 3D U-Net, soft-argmin and confidence on a window's variance
volume, :data:`m3vsnet.runtime.engine.model.STAGES`) is quantised statically by onnxruntime's quantisation
tool: QDQ format, per-channel int8 weights, uint8 activations (the variance volume and the ReLU
outputs it feeds are non-negative), the convolutions only.  The last convolution, the probability
logits before the softmax, stays fp32: one output channel, little work, and its error goes straight
into the depth.  Activation ranges are calibrated (the 99.999th percentile of each tensor) on the
variance volumes of synthetic scenes that the verification does not use
(:data:`CALIBRATION_VIEWS`).  The quantised graph is stored beside the fp32 one in the model's
metadata (``stage_head_int8``), so one file serves every precision; onnxruntime's CPU provider and
OpenVINO both run it (``--precision int8``).

Measured on the bundled D=192 model at 640x512 on a real DTU view, against its fp32 depth: bf16
within 0.1 % on 98.2 % of pixels (mean 0.08 mm); int8 calibrated this way 79.9 % (0.53 mm); with
min/max ranges 76.2 % (0.70 mm); calibrated on real DTU views instead, 63 % (1.4 mm); int8 with the
first convolution (2/3 of the work) left in fp32, 82.6 %.  So int8 is an option with its error on the
label, never ``auto``'s choice.

**Measured errors.**  :func:`measure_precisions` runs each precision this machine can run (bf16 on
OpenVINO where the CPU has it; int8 on onnxruntime and on OpenVINO where the CPU has int8 dot
products and the model an int8 head) against the fp32 onnxruntime staged path on the verification
views; ``m3vsnet infer`` prints the numbers of the one it runs (``precision_errors`` in the metadata).
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from m3vsnet.runtime.engine.inputs import network_inputs
from m3vsnet.runtime.engine.model import INT8_HEAD
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_path
from m3vsnet.runtime.runs.fingerprint import file_sha256
from m3vsnet.runtime.synthetic import synthetic_views

log = logging.getLogger("m3vsnet")

#: Input sizes (width, height) and numbers of views of the export's parity check (synthetic seed 7),
#: on which each precision's error is measured too.
VERIFY_CASES: tuple[tuple[int, int, int], ...] = ((160, 128, 3), (224, 160, 4))
#: Calibration views of the int8 head: ``(width, height, N, seed)`` synthetic scenes (the verification
#: uses seed 7).
CALIBRATION_VIEWS: tuple[tuple[int, int, int, int], ...] = tuple((320, 256, 3, seed) for seed in (11, 12, 13, 14))
#: Percentile of each activation's absolute values that sets its int8 range.
CALIBRATION_PERCENTILE = 99.999
#: Metadata entry that says how the int8 head was made.
INT8_RECIPE = "int8_recipe"


def head_inputs(model, images: list[np.ndarray], cams) -> dict[str, np.ndarray]:
    """The head stage's feeds for a whole view, as the runtime builds them: ``variance`` ``(D + 2, h, w, C)``
    (zero end planes) and ``depth_values`` ``(1, D)``.  ``model``: a staged fp32
    :class:`~m3vsnet.runtime.engine.model.DepthModel`."""
    from m3vsnet.runtime.engine.costvolume import SourceFeatures, variance_volume

    info = model.info
    feeds = network_inputs(images, cams, cams[0].depth_hypotheses(info.depth_num), info.image_mean, info.image_std)
    features, _ = model.run_features(feeds["images"][0])
    _, channels, height, width = features.shape
    variance = np.zeros((info.depth_num + 2, height, width, channels), np.float32)
    variance[1:-1] = variance_volume(features[0], [SourceFeatures(f) for f in features[1:]],
                                     feeds["proj_matrices"][0], feeds["depth_values"][0], threads=model.threads)
    return {"variance": variance, "depth_values": feeds["depth_values"]}


def quantize_head(head: bytes, calibration: list[dict[str, np.ndarray]]) -> bytes:
    """The fp32 head graph ``head`` (serialised ONNX) quantised to int8 QDQ, its activation ranges
    calibrated on ``calibration`` (feeds of :func:`head_inputs`)."""
    import onnx
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quant_pre_process, quantize_static)

    class Feeds(CalibrationDataReader):
        def __init__(self):
            self.items = iter(calibration)

        def get_next(self):
            return next(self.items, None)

    proto = onnx.load_from_string(head)
    convolutions = [node.name for node in proto.graph.node if node.op_type == "Conv"]
    if not convolutions:
        raise InputError("the model's head stage has no convolutions to quantise")
    with tempfile.TemporaryDirectory(prefix="m3vsnet-int8-") as tmp:
        source, prepared, quantised = (Path(tmp) / name for name in ("head.onnx", "prepared.onnx", "int8.onnx"))
        source.write_bytes(head)
        quant_pre_process(str(source), str(prepared), skip_symbolic_shape=True)
        with contextlib.redirect_stdout(io.StringIO()):  # the calibrator prints its ranges' method
            quantize_static(str(prepared), str(quantised), Feeds(), quant_format=QuantFormat.QDQ, per_channel=True,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            op_types_to_quantize=["Conv"], nodes_to_exclude=[convolutions[-1]],
                            calibrate_method=CalibrationMethod.Percentile,
                            extra_options={"CalibPercentile": CALIBRATION_PERCENTILE},
                            calibration_providers=["CPUExecutionProvider"])
        return quantised.read_bytes()


def add_int8_head(path: str | os.PathLike, calibration_views=CALIBRATION_VIEWS, verify_cases=None,
                  threads: int | None = None) -> dict[str, dict]:
    """Add (or replace) the int8 head of the exported model at ``path``, in place: quantised by
    :func:`quantize_head`, calibrated on ``calibration_views``, its depth error measured on
    ``verify_cases`` (default: the export's verification views) and stored with the others in
    ``precision_errors``.  The file is rewritten atomically; everything else in it stays.  Returns the
    measured errors (:func:`measure_precisions`)."""
    import onnx

    from m3vsnet.runtime.engine.model import DepthModel, HEAD_VARIANCE_RANK

    path = Path(path)
    model = DepthModel(path, threads=threads, backend="onnxruntime", precision="fp32", cpu_only=True)
    if not model.has_stages or model.stages["head"].input_rank("variance") != HEAD_VARIANCE_RANK \
            or "refine" not in model.stages and model.info.normal_depth:
        raise InputError("only a model with the runtime's current stages (a separate refinement) can get an int8 "
                         "head; export it again with this version", path)
    props = dict(model.session.get_modelmeta().custom_metadata_map)
    calibration = []
    for width, height, views, seed in calibration_views:
        images, cams = synthetic_views(width, height, views, seed=seed)
        calibration.append(head_inputs(model, images, cams))
    log.info("int8 head: calibrating on %d synthetic views", len(calibration))
    int8 = quantize_head(base64.b64decode(props["stage_head"]), calibration)
    recipe = {"format": "QDQ", "weights": "int8 per channel", "activations": "uint8 per tensor",
              "calibration": f"percentile {CALIBRATION_PERCENTILE}",
              "calibration_views": [list(view) for view in calibration_views], "fp32_nodes": "the probability logits"}
    proto = onnx.load(str(path))
    entries = {entry.key: entry.value for entry in proto.metadata_props}
    entries.update({INT8_HEAD: base64.b64encode(int8).decode("ascii"), INT8_RECIPE: json.dumps(recipe)})
    with tempfile.TemporaryDirectory(prefix="m3vsnet-int8-") as tmp:
        candidate = Path(tmp) / path.name
        _write_metadata(proto, entries, candidate)
        errors = measure_precisions(candidate, model.info.depth_num, verify_cases or VERIFY_CASES, threads or 1)
        previous = json.loads(entries.get("precision_errors") or "{}")
        previous = {key: value for key, value in previous.items() if not key.startswith("int8")}
        entries["precision_errors"] = json.dumps({**previous, **errors})
        _write_metadata(proto, entries, candidate)
        with atomic_path(path) as target:
            shutil.copyfile(candidate, target)
    return errors


#: Metadata entry that says which ``precision_errors`` entries were carried from an earlier export.
CARRIED = "precision_errors_carried"


def _same_head(earlier: dict[str, str], current: dict[str, str], rtol: float = 1e-6) -> bool:
    """Whether two exports' fp32 head stages are one function: the same nodes, weights within ``rtol``."""
    import onnx
    from onnx import numpy_helper

    graphs = [onnx.load_from_string(base64.b64decode(props["stage_head"])).graph for props in (earlier, current)]
    if [node.op_type for node in graphs[0].node] != [node.op_type for node in graphs[1].node]:
        return False
    weights = [{init.name: numpy_helper.to_array(init) for init in graph.initializer} for graph in graphs]
    if weights[0].keys() != weights[1].keys():
        return False
    return all(a.shape == b.shape and np.allclose(a, b, rtol=rtol, atol=rtol * float(np.abs(a).max(initial=0.0)))
               for a, b in ((weights[0][name], weights[1][name]) for name in weights[0]))


def carry_precision_errors(path: str | os.PathLike, earlier: str | os.PathLike) -> list[str]:
    """Copy into the model at ``path`` the measured errors of the precisions this machine cannot run
    (:func:`runnable_precisions`) from ``earlier``, an export of the same checkpoint with the same D, int8
    recipe and head (:func:`_same_head`: re-exporting after a change outside the head, e.g. the
    refinement); recorded in the metadata entry :data:`CARRIED`.  Returns the keys copied; an
    :class:`InputError` when ``earlier`` is not such an export.  Rewritten atomically."""
    import onnx

    path, earlier = Path(path), Path(earlier)
    proto = onnx.load(str(path))
    current = {entry.key: entry.value for entry in proto.metadata_props}
    before = {entry.key: entry.value for entry in onnx.load(str(earlier)).metadata_props}
    def identity(key: str, props: dict) -> str | None:  # a checkpoint is its SHA-256, whatever its file name
        value = props.get(key)
        return value.rpartition(" ")[2] if key == "checkpoint" and value else value

    for key in ("checkpoint", "depth_num", INT8_RECIPE):
        if identity(key, before) != identity(key, current):
            raise InputError(f"its {key} is not that of {path.name} ({before.get(key)!r} against "
                             f"{current.get(key)!r}): its precision errors are not this model's", earlier)
    if not _same_head(before, current):
        raise InputError(f"its head stage is not that of {path.name}: its precision errors are not this model's",
                         earlier)
    measured = json.loads(current.get("precision_errors") or "{}")
    runnable = {f"{precision}@{backend}" for precision, backend in runnable_precisions(INT8_HEAD in current)}
    runnable |= {key.split("@")[0] for key in runnable}
    carried = {key: value for key, value in json.loads(before.get("precision_errors") or "{}").items()
               if key not in runnable and key not in measured}
    if not carried:
        return []
    current["precision_errors"] = json.dumps({**measured, **carried})
    current[CARRIED] = json.dumps({"from": f"{earlier.name} sha256:{file_sha256(earlier)}", "entries": sorted(carried),
                                   "why": "measured there on a CPU that runs them; the same checkpoint, D and head"})
    replace_metadata(proto, current)
    with atomic_path(path) as target:
        onnx.save(proto, str(target), save_as_external_data=False)
    return sorted(carried)


def replace_metadata(proto, entries: dict[str, str]) -> None:
    """Set the string metadata of the ONNX ``proto`` to ``entries`` (in their order), in place."""
    del proto.metadata_props[:]
    for key, value in entries.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, str(value)


def _write_metadata(proto, entries: dict[str, str], out: Path) -> None:
    import onnx

    replace_metadata(proto, entries)
    onnx.save(proto, str(out), save_as_external_data=False)


def runnable_precisions(has_int8_head: bool) -> list[tuple[str, str]]:
    """``(precision, backend)`` pairs below fp32 that this machine can run (for :func:`measure_precisions`)."""
    from m3vsnet.runtime.engine.backends import cpu_has_bf16, cpu_has_int8, openvino_installed

    pairs = []
    if openvino_installed() and cpu_has_bf16():
        pairs.append(("bf16", "openvino"))
    if has_int8_head and cpu_has_int8():
        pairs += [("int8", "onnxruntime")] + ([("int8", "openvino")] if openvino_installed() else [])
    return pairs


def measure_precisions(onnx_path: str | os.PathLike, depth_num: int, cases, threads: int = 1) -> dict[str, dict]:
    """Depth of each precision below fp32 this machine runs (:func:`runnable_precisions`) against the fp32
    onnxruntime staged path, on the synthetic views of ``cases`` (``(width, height, N)``): per
    ``precision@backend`` the share of pixels within 0.1 % and 1 % (``within_0.1pct``, ``within_1pct``), the mean and largest
    absolute difference (``mean_abs``, ``max_abs``, depth units) and the largest relative one
    (``max_rel``); the entry of the backend ``auto`` picks for that precision also under the precision's
    own name.  Empty where none runs."""
    from m3vsnet.runtime.engine.backends import select
    from m3vsnet.runtime.engine.model import DepthModel

    reference = DepthModel(onnx_path, threads=threads, backend="onnxruntime", precision="fp32", cpu_only=True)
    props = reference.info.metadata
    pairs = runnable_precisions(INT8_HEAD in props)
    if not pairs:
        log.info("no precision below fp32 measured: this machine runs none (OpenVINO, a bf16 CPU or an int8 head)")
        return {}
    views = [synthetic_views(width, height, count) for width, height, count in cases]
    feeds = [network_inputs(images, cams, cams[0].depth_hypotheses(depth_num), reference.info.image_mean,
                            reference.info.image_std) for images, cams in views]
    expected = [reference.run(**feed)["depth"].astype(np.float64) for feed in feeds]
    results = {}
    for precision, backend in pairs:
        model = DepthModel(onnx_path, threads=threads, backend=backend, precision=precision)
        diff = np.concatenate([np.abs(model.run(**feed)["depth"] - truth).ravel() for feed, truth in zip(feeds, expected)])
        rel = diff / np.maximum(np.abs(np.concatenate([truth.ravel() for truth in expected])), 1e-6)
        results[f"{precision}@{backend}"] = {
            "backend": backend, "within_0.1pct": float(np.mean(rel <= 1e-3)), "within_1pct": float(np.mean(rel <= 1e-2)),
            "mean_abs": float(diff.mean()),
            "max_abs": float(diff.max()), "max_rel": float(rel.max()), "pixels": int(diff.size)}
    for precision in {precision for precision, _ in pairs}:
        chosen = select("auto", precision, cpu_only=True).backend
        if f"{precision}@{chosen}" in results:
            results[precision] = results[f"{precision}@{chosen}"]
    return results
