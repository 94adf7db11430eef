"""Which engine runs the network's stages, at which precision: onnxruntime or OpenVINO, fp32, bf16 or int8.

The runtime's stages (:data:`m3vsnet.runtime.engine.model.STAGES`) are plain ONNX graphs; this module
chooses who runs them and wraps each engine behind one small interface (:class:`Graph`):

* **OpenVINO** (in the base install on x86-64; ``pip install 'm3vsnet[openvino]'`` elsewhere), called
  directly: each stage is compiled for the static shape it is fed and the compiled model cached per
  shape (a dynamic-shape head runs slower), inputs shared instead of copied (``share_inputs``: the
  head's volume is large), bf16 through the inference-precision hint.  On a CPU with AMX or AVX512-BF16
  the bf16 convolutions run the head faster than onnxruntime fp32 (docs/benchmarks.md, backends).
* **onnxruntime** (the base install everywhere; the engine on ARM and macOS): the CPU provider, or the
  CUDA provider when ``onnxruntime-gpu`` is installed (then the whole graph runs on the GPU, see
  :func:`select`).  onnxruntime's CPU provider has no bf16 convolutions, so it runs fp32 only.

Precision applies to the head stage (the 3D U-Net, most of the work) only: the variance volume is
built in float32 on the CPU (:mod:`m3vsnet.runtime.engine.costvolume`), the feature stage runs in fp32 (in bf16
it tripled the depth error for 0.08 s per view), and the normal-depth refinement, its own stage in
current exports, runs in fp32 (in bf16 it carried most of the head's error).  int8 is a second head
graph in the model (``stage_head_int8``: static QDQ with per-channel weights, calibrated at export,
:mod:`m3vsnet.export.precision`), run by either engine on a CPU with int8 dot products (VNNI, AMX-INT8);
it is never chosen by ``auto``: it is less exact than bf16 and was little faster.

``auto`` picks, in order: the CUDA provider when present; OpenVINO when installed, in bf16 when the
CPU has bf16 units (``amx_bf16``, else ``avx512_bf16``) *and* bf16 on that kind of unit was measured
to keep the model's depth within 0.1 % of fp32 on at least :data:`BF16_MIN_AGREEMENT` of the pixels of
real views (:data:`MEASURED_AGREEMENT_FILE`, per model; AMX's bf16 and AVX512-BF16's differ), fp32
otherwise; onnxruntime on the CPU.
"""

from __future__ import annotations

import collections
import importlib.util
import logging
import json
import subprocess
import threading
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from m3vsnet.runtime.errors import InputError

log = logging.getLogger("m3vsnet")

BACKENDS = ("auto", "onnxruntime", "openvino")
PRECISIONS = ("auto", "fp32", "bf16", "int8")
#: CPU flags (as /proc/cpuinfo and lscpu spell them) of hardware bf16 arithmetic.
BF16_FLAGS = ("amx_bf16", "avx512_bf16")
#: CPU flags of int8 dot-product instructions (x86 AMX-INT8 and VNNI, Arm's dot product).
INT8_FLAGS = ("amx_int8", "avx512_vnni", "avx_vnni", "asimddp")
CUDA_PROVIDER = "CUDAExecutionProvider"
OPENVINO_HINT = "pip install 'm3vsnet[openvino]'"
#: The accuracy condition of ``auto``'s bf16: the depth within 0.1 % of fp32 on at least this share of
#: the pixels of real views, measured for the model on the kind of bf16 unit the CPU has.
BF16_MIN_AGREEMENT = 0.97
#: Measured bf16 agreement on real views: ``{model SHA-256: {"bf16": {unit flag: {"within_0.1pct": share,
#: "views": what was measured, "results": results file}}}}`` (unit flag: ``amx_bf16`` or ``avx512_bf16``).
MEASURED_AGREEMENT_FILE = Path(__file__).resolve().parents[1] / "models" / "precision_real_views.json"


@lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (``/proc/cpuinfo``, else ``lscpu``); empty where neither tells."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as handle:
            for line in handle:
                if line.startswith("flags") and ":" in line:
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10, check=False).stdout
    except (OSError, subprocess.SubprocessError):
        return frozenset()
    for line in text.splitlines():
        if line.strip().lower().startswith("flags:"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def cpu_model_name() -> str:
    """The CPU's model name (as lscpu prints it), or "unknown"."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as handle:
            for line in handle:
                if line.startswith("model name") and ":" in line:
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def cpu_has_bf16(flags: frozenset[str] | set[str] | None = None) -> bool:
    """Whether the CPU computes in bf16 in hardware (AMX-BF16 or AVX512-BF16)."""
    flags = cpu_flags() if flags is None else flags
    return any(flag in flags for flag in BF16_FLAGS)


def bf16_unit(flags: frozenset[str] | set[str] | None = None) -> str | None:
    """The CPU's kind of bf16 unit as OpenVINO uses it: ``amx_bf16`` (AMX tiles, taken first where
    present), ``avx512_bf16`` (vector dot products), or None."""
    flags = cpu_flags() if flags is None else flags
    return next((flag for flag in BF16_FLAGS if flag in flags), None)


@lru_cache(maxsize=8)
def measured_bf16_agreement(model_sha256: str, path: Path = MEASURED_AGREEMENT_FILE) -> dict[str, float]:
    """``{unit flag: share of real-view pixels within 0.1 % of fp32}`` measured for the model of
    ``model_sha256`` (:data:`MEASURED_AGREEMENT_FILE`); empty when nothing was measured."""
    try:
        table = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    entry = table.get(model_sha256, {}).get("bf16", {}) if isinstance(table, dict) else {}
    return {unit: float(value["within_0.1pct"]) for unit, value in entry.items()
            if isinstance(value, dict) and isinstance(value.get("within_0.1pct"), (int, float))}


def cpu_has_int8(flags: frozenset[str] | set[str] | None = None) -> bool:
    """Whether the CPU has int8 dot-product instructions (AMX-INT8, AVX512-VNNI, AVX-VNNI, Arm dotprod)."""
    flags = cpu_flags() if flags is None else flags
    return any(flag in flags for flag in INT8_FLAGS)


def openvino_installed() -> bool:
    return importlib.util.find_spec("openvino") is not None


def engine_version(backend: str) -> str:
    """The installed version of ``backend``'s package."""
    from importlib.metadata import PackageNotFoundError, version

    for package in ((backend, "onnxruntime-gpu") if backend == "onnxruntime" else (backend,)):
        try:
            return version(package)
        except PackageNotFoundError:
            continue
    return "?"


def onnxruntime_providers() -> list[str]:
    import onnxruntime as ort

    return list(ort.get_available_providers())


@dataclass(frozen=True)
class Selection:
    """The engine, device and precision the network's stages run with, and why."""

    backend: str     # "onnxruntime" | "openvino"
    device: str      # "cpu" | "cuda"
    precision: str   # "fp32" | "bf16" | "int8"
    reason: str = ""

    def describe(self) -> str:
        where = "CUDA GPU, whole graph" if self.device == "cuda" else "CPU"
        return f"{self.backend} {self.precision} ({where}){'; ' + self.reason if self.reason else ''}"


def select(backend: str = "auto", precision: str = "auto", *, cpu_only: bool = False,
           flags: frozenset[str] | set[str] | None = None, has_openvino: bool | None = None,
           providers: list[str] | None = None, bf16_agreement: dict[str, float] | None = None) -> Selection:
    """The :class:`Selection` for ``--backend`` and ``--precision``; :class:`InputError` when the
    request cannot be met (an engine not installed, bf16 on a CPU or engine without it, int8 on a CPU
    without int8 dot products).  int8 runs on the CPU (OpenVINO when installed and not told otherwise).

    ``bf16_agreement``: the model's measured bf16 agreement with fp32 on real views per kind of bf16
    unit (:func:`measured_bf16_agreement`); ``auto`` picks bf16 only where this CPU's kind reaches
    :data:`BF16_MIN_AGREEMENT` (None or a kind not measured: fp32).  ``cpu_only``: never the CUDA
    provider (the export's CPU parity checks).  ``flags``, ``has_openvino`` and ``providers`` default
    to this machine's (tests pass their own).
    """
    if backend not in BACKENDS:
        raise InputError(f"--backend must be one of {', '.join(BACKENDS)}, not {backend!r}")
    if precision not in PRECISIONS:
        raise InputError(f"--precision must be one of {', '.join(PRECISIONS)}, not {precision!r}")
    flags = cpu_flags() if flags is None else frozenset(flags)
    has_openvino = openvino_installed() if has_openvino is None else has_openvino
    providers = onnxruntime_providers() if providers is None else providers
    bf16_cpu = cpu_has_bf16(flags)

    if backend == "openvino" and not has_openvino:
        raise InputError(f"--backend openvino: OpenVINO is not installed ({OPENVINO_HINT})")
    if precision == "bf16":
        if not bf16_cpu:
            raise InputError("--precision bf16: this CPU has neither AMX-BF16 nor AVX512-BF16 (no amx_bf16 or "
                             "avx512_bf16 in its flags), so bf16 would be emulated and slower; use --precision fp32")
        if backend == "onnxruntime":
            raise InputError("--precision bf16: onnxruntime's CPU provider has no bf16 convolutions; use "
                             f"--backend openvino ({OPENVINO_HINT})")
        if not has_openvino:
            raise InputError(f"--precision bf16 needs the OpenVINO backend, which is not installed ({OPENVINO_HINT})")
        return Selection("openvino", "cpu", "bf16", "bf16 asked; the CPU has " + _bf16_flags(flags))
    if precision == "int8":
        if not cpu_has_int8(flags):
            raise InputError("--precision int8: this CPU has no int8 dot-product instructions (none of "
                             f"{', '.join(INT8_FLAGS)} in its flags), so int8 would not be faster than fp32; "
                             "use --precision fp32")
        engine = "openvino" if backend == "openvino" or (backend == "auto" and has_openvino) else "onnxruntime"
        found = " and ".join(flag for flag in INT8_FLAGS if flag in flags)
        return Selection(engine, "cpu", "int8", f"int8 asked; the CPU has {found}")

    if backend in ("auto", "onnxruntime") and CUDA_PROVIDER in providers and not cpu_only:
        return Selection("onnxruntime", "cuda", "fp32", "onnxruntime's CUDA provider is installed")
    if backend == "onnxruntime" or (backend == "auto" and not has_openvino):
        why = "asked" if backend == "onnxruntime" else f"OpenVINO not installed ({OPENVINO_HINT} for it)"
        return Selection("onnxruntime", "cpu", "fp32", why)
    if precision == "fp32":
        return Selection("openvino", "cpu", "fp32", "fp32 asked")
    if not bf16_cpu:
        return Selection("openvino", "cpu", "fp32", "the CPU has no amx_bf16 or avx512_bf16")
    unit = bf16_unit(flags)
    share = (bf16_agreement or {}).get(unit)
    if share is None:
        return Selection("openvino", "cpu", "fp32", f"the CPU has {unit}, but this model's bf16 depth was not "
                         "measured on real views there (--precision bf16 to use it)")
    if share < BF16_MIN_AGREEMENT:
        return Selection("openvino", "cpu", "fp32", f"the CPU has {unit}, but there this model's bf16 depth is "
                         f"within 0.1 % of fp32 on only {100 * share:.1f} % of real-view pixels (< "
                         f"{100 * BF16_MIN_AGREEMENT:.0f} %; --precision bf16 to use it)")
    return Selection("openvino", "cpu", "bf16", f"the CPU has {_bf16_flags(flags)}; bf16 there keeps {100 * share:.1f} % "
                     "of real-view depth within 0.1 % of fp32")


def _bf16_flags(flags: frozenset[str]) -> str:
    return " and ".join(flag for flag in BF16_FLAGS if flag in flags)


# --- the engines ------------------------------------------------------------------------------
class Graph:
    """One ONNX graph ready to run: ``run(feeds) -> [outputs]`` in the order of ``outputs``."""

    inputs: list[str]
    outputs: list[str]

    def run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:  # pragma: no cover - interface
        raise NotImplementedError

    def input_rank(self, name: str) -> int | None:  # pragma: no cover - interface
        """The rank of input ``name`` (None when the graph has no such input)."""
        raise NotImplementedError

    def prepare(self, shapes: dict[str, tuple[int, ...]]) -> None:
        """Get ready, on another thread, for feeds of these shapes (an engine that compiles per shape starts
        compiling); the next :meth:`run` of them waits for it.  Nothing to do for engines with dynamic shapes."""


class OnnxRuntimeGraph(Graph):
    """An onnxruntime session of a graph (file name or serialized bytes) on the CPU or CUDA provider.

    ``arena``: keep onnxruntime's memory arena (see :meth:`m3vsnet.runtime.engine.model.DepthModel`); a feed
    of another shape than the last one's gets a fresh session (:meth:`run`) so that the arena does not
    keep a larger window's buffers through a memory-bounded run of smaller ones.
    """

    def __init__(self, model: str | bytes, threads: int, device: str = "cpu", arena: bool = False,
                 outputs: list[str] | None = None):
        self.model, self.threads, self.device, self.arena = model, threads, device, arena
        self.session = self._session()
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.outputs = outputs or [o.name for o in self.session.get_outputs()]
        self._shape: tuple | None = None
        self._lock = threading.Lock()  # the session is replaced by one thread at a time

    def _session(self):
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = self.threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3
        options.enable_cpu_mem_arena = self.arena
        # no memory pattern: it plans one block for a run's tensors from the first run and allocates it on
        # the second (more peak memory, and the second view's page faults)
        options.enable_mem_pattern = False
        # no busy-waiting threads after a run: NumPy builds the cost volume between the stages
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        providers = ([CUDA_PROVIDER, "CPUExecutionProvider"] if self.device == "cuda" else ["CPUExecutionProvider"])
        return ort.InferenceSession(self.model, sess_options=options, providers=providers)

    def run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        """The outputs for ``feeds``; threads may call it at once (onnxruntime's ``run`` is thread-safe; a
        session replaced for another shape stays alive for the runs still using it)."""
        shape = tuple(feeds[name].shape for name in self.inputs)
        with self._lock:
            if self.arena and self._shape is not None and shape != self._shape:
                self.session = None  # the old arena is freed before the new session allocates (once unused)
                self.session = self._session()
            self._shape = shape
            session = self.session
        return session.run(self.outputs, {name: feeds[name] for name in self.inputs})

    def input_rank(self, name: str) -> int | None:
        return next((len(i.shape) for i in self.session.get_inputs() if i.name == name), None)


class OpenVinoGraph(Graph):
    """A graph compiled by OpenVINO for the CPU, once per input shape (static shapes), at ``precision``.

    Up to ``cache`` compiled shapes are kept; the tiles of a view share one window shape, so a run compiles
    once per stage and size (about a second each).  Each run takes an idle infer request of its shape, or
    creates one (each holds its own intermediate buffers): threads sharing the graph run at once, each in
    its own request, and the requests stay for the next runs.
    """

    def __init__(self, model: bytes, threads: int, precision: str = "fp32", cache: int = 2,
                 outputs: list[str] | None = None):
        import openvino as ov

        self.core = ov.Core()
        self.model = self.core.read_model(model, b"")
        self.inputs = [port.get_any_name() for port in self.model.inputs]
        self.outputs = outputs or [port.get_any_name() for port in self.model.outputs]
        # an int8 graph's unquantised rest (the logits' convolution, the elementwise steps, the softmax) in
        # bf16 where the CPU has it: the head runs faster than with an fp32 rest (and than bf16 alone), its
        # depth the same (docs/benchmarks.md, backends)
        rest_bf16 = precision == "bf16" or (precision == "int8" and cpu_has_bf16())
        self.config = {"INFERENCE_PRECISION_HINT": "bf16" if rest_bf16 else "f32",
                       "INFERENCE_NUM_THREADS": int(threads), "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1}
        self.cache = max(1, cache)
        self._compiled: collections.OrderedDict[tuple, object] = collections.OrderedDict()
        self._lock = threading.Lock()      # one compilation at a time; run() waits for prepare()'s

    def _compiled_for(self, shapes: tuple) -> "_CompiledShape":
        """The graph compiled for ``shapes`` (compiled now when it is not cached); under ``self._lock``."""
        compiled = self._compiled.get(shapes)
        if compiled is not None:
            self._compiled.move_to_end(shapes)
            return compiled
        while len(self._compiled) >= self.cache:
            self._compiled.popitem(last=False)  # free the least recent shape's buffers first
        model = self.model.clone()
        model.reshape(dict(zip(self.inputs, (list(shape) for shape in shapes))))
        compiled = _CompiledShape(self.core.compile_model(model, "CPU", self.config))
        compiled.idle.append(compiled.model.create_infer_request())
        self._compiled[shapes] = compiled
        log.debug("OpenVINO compiled %s for %s", self.inputs, shapes)
        return compiled

    def _request(self, shapes: tuple):
        """An infer request for ``shapes`` that no other thread uses, and what it belongs to."""
        with self._lock:
            compiled = self._compiled_for(shapes)
            request = compiled.idle.pop() if compiled.idle else compiled.model.create_infer_request()
            return compiled, request

    def prepare(self, shapes: dict[str, tuple[int, ...]]) -> None:
        """Compile for feeds of ``shapes`` on a thread (OpenVINO compiles with the GIL released), so that the
        compilation overlaps what the caller does next: for the head, the cost volume of the first view."""
        key = tuple(tuple(shapes[name]) for name in self.inputs)
        with self._lock:
            if key in self._compiled:
                return

        def compile_quietly() -> None:
            try:
                with self._lock:
                    self._compiled_for(key)
            except Exception as exc:  # noqa: BLE001 - run() compiles again and raises the error where it belongs
                log.debug("OpenVINO could not prepare %s: %s", key, exc)

        threading.Thread(target=compile_quietly, name="m3vsnet-compile", daemon=True).start()

    def run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        arrays = [np.ascontiguousarray(feeds[name], dtype=np.float32) for name in self.inputs]
        compiled, request = self._request(tuple(array.shape for array in arrays))
        try:
            request.infer(dict(zip(self.inputs, arrays)), share_inputs=True, share_outputs=False)
            return [np.array(request.get_tensor(name).data, copy=True) for name in self.outputs]
        finally:
            with self._lock:
                compiled.idle.append(request)  # free for the next run (dropped with its shape when evicted)

    def input_rank(self, name: str) -> int | None:
        return next((port.get_partial_shape().rank.get_length() for port in self.model.inputs
                     if name in port.get_names()), None)


class _CompiledShape:
    """An OpenVINO graph compiled for one set of input shapes, and its infer requests no run is using."""

    def __init__(self, model):
        self.model = model
        self.idle: list = []


def make_graph(model: str | bytes, selection: Selection, threads: int, precision: str | None = None,
               arena: bool = False, cache: int = 2) -> Graph:
    """A :class:`Graph` of ``model`` on the selected engine; ``precision`` overrides the selection's
    (the refinement stage always runs in fp32).  An int8 graph carries its own quantisation (QDQ): its
    quantised convolutions run in int8, the rest in fp32 (onnxruntime) or, on OpenVINO where the CPU
    has bf16, in bf16."""
    precision = precision or selection.precision
    if selection.backend == "openvino":
        return OpenVinoGraph(model, threads, precision, cache)
    return OnnxRuntimeGraph(model, threads, selection.device, arena)
