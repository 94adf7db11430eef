"""``reconstruct --ray``: a batch's scenes and views as Ray tasks; ``reconstruct --merge``: shards' batches as one.

The command's process (the driver) checks everything first (:func:`m3vsnet.batch.plan_batch`), joins or
starts a Ray cluster, ships the model file once through the object store and holds the batch folder's lock
for the whole run.  Then:

* a scene is one task (:func:`reconstruct_scene_task`): every stage of ``reconstruct`` on one node;
* a scene with more reference views than ``--views-per-task`` is planned by the driver exactly as one
  machine plans it (its run folder reconciled, ``settings.json`` and ``pair.txt`` written), its views run as
  view tasks (:func:`infer_views_task`, each writing its depth and confidence files atomically and returning
  their fingerprints), the driver records each view in ``settings.json`` as its task returns (it is the one
  writer of that file), and one more scene task (:func:`reconstruct_scene_task` given the views' summary)
  fuses, meshes, scores and reports.

Every task asks Ray for ``--threads`` CPUs (default 1) and the memory the memory planner estimates for a view
of its scene (:func:`m3vsnet.runtime.engine.memory.estimate_view_memory`), so a node never takes more views
than fit.  A task whose worker or node dies is run again elsewhere (``--task-retries``); its files are written
atomically and its results do not depend on where it runs, so the batch is byte-identical to a run on one
machine.  Inputs and ``--out`` must be on storage every node sees at the same paths (NFS, a mounted
bucket), and tasks run in the folder the command was started in.

Scenes, jobs and outcomes are the batch core's (:mod:`m3vsnet.batch`), the same as on one machine; the
tasks get the command's :class:`~m3vsnet.batch.ReconstructOptions` as they are (no progress bars, and
``--threads`` the CPUs each task asks for).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from m3vsnet.batch import (ReconstructOptions, SceneInput, SceneJob, SceneOutcome, failed_outcome, finish_batch,
                           plan_batch, print_summary, write_batch_index, write_batch_record)
from m3vsnet.runtime.engine.driver import InferSummary, make_estimator, open_run_folder, plan_inference, run_views
from m3vsnet.runtime.engine.estimator import DepthEstimator
from m3vsnet.runtime.engine.memory import GIB, estimate_view_memory, memory_budget, peak_rss
from m3vsnet.runtime.engine.model import DepthModel, resolve_model_path
from m3vsnet.runtime.engine.tiling import DEFAULT_MARGIN, window_size
from m3vsnet.runtime.errors import InputError
from m3vsnet.runtime.formats.atomic import atomic_write_bytes, atomic_write_text
from m3vsnet.runtime.formats.runfolder import view_outputs
from m3vsnet.runtime.layouts.mvsnet import load_scene
from m3vsnet.runtime.hashing import file_sha256
from m3vsnet.runtime.runs.fingerprint import outputs_record
from m3vsnet.runtime.runs.ownership import BATCH_KIND, FolderClaims, mark_folder
from m3vsnet.shards import check_shard_records

log = logging.getLogger("m3vsnet")

#: What to install when Ray is missing.
RAY_HINT = "--ray needs Ray: pip install 'm3vsnet[ray]'"
#: Errors a task is retried on besides its node or worker dying (storage or network that may come back).
TRANSIENT_ERRORS = (TimeoutError, ConnectionError)
#: Seconds to wait for a cluster address to answer before giving up.
CONNECT_TIMEOUT = 10.0


@dataclass(frozen=True)
class ClusterOptions:
    """How ``reconstruct --ray`` runs: the cluster to join (``address``: ``""`` starts one here), the CPUs of
    one started here, the views per task of a split scene, and a task's retries."""

    address: str = ""
    cpus: int | None = None
    views_per_task: int = 8
    task_retries: int = 3
    verbose: bool = False


# --- the cluster ------------------------------------------------------------------------------------
def require_ray():
    """The ``ray`` module, or :class:`InputError` saying what to install."""
    try:
        import ray
    except ImportError:
        raise InputError(RAY_HINT) from None
    return ray


def check_address(address: str) -> None:
    """:class:`InputError` unless ``HOST:PORT`` accepts a connection within :data:`CONNECT_TIMEOUT` seconds
    (``auto`` and ``ray://`` addresses are checked by Ray itself)."""
    if address in ("", "auto", "local"):
        return
    target = address.split("://", 1)[-1]
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        raise InputError(f"--ray {address}: a cluster address is auto, HOST:PORT or ray://HOST:PORT")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT) as connection:
            speaks_grpc = _answers_http2(connection)
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise InputError(f"--ray {address}: the Ray cluster does not answer ({reason}); is `ray start` running "
                         "there, and is this the head node's address?") from None
    if not speaks_grpc:
        raise InputError(f"--ray {address}: no Ray cluster answers at that address: something else listens there "
                         "(it does not speak gRPC, as Ray's head node does); give the head node's address and port "
                         "(`ray start --head` prints it)") from None


#: What an HTTP/2 client sends first; a gRPC server (Ray's head node, Ray Client) answers with a SETTINGS frame.
HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def _answers_http2(connection: socket.socket) -> bool:
    """Whether the server on ``connection`` answers an HTTP/2 preface with a frame header of type SETTINGS."""
    try:
        connection.sendall(HTTP2_PREFACE)
        head = b""
        while len(head) < 9:
            chunk = connection.recv(9 - len(head))
            if not chunk:
                break
            head += chunk
    except OSError:  # reset, or silent for CONNECT_TIMEOUT seconds
        return False
    return len(head) == 9 and head[3] == 0x04


def connect(cluster: ClusterOptions) -> None:
    """Join the cluster ``cluster.address`` names, or start one here (``--ray`` alone); :class:`InputError` in
    one line when it cannot be reached, before any work."""
    ray = require_ray()
    check_address(cluster.address)
    quiet = not cluster.verbose
    options: dict[str, Any] = {"log_to_driver": not quiet, "logging_level": logging.WARNING if quiet else logging.INFO}
    if cluster.address in ("", "local"):
        options.update(num_cpus=cluster.cpus, include_dashboard=False)
    else:
        options["address"] = cluster.address
    try:
        ray.init(**options)
    except Exception as err:  # noqa: BLE001 - Ray raises ConnectionError, RuntimeError, its own errors
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise InputError(f"--ray {cluster.address or '(a cluster here)'}: cannot join the Ray cluster: "
                         f"{first[:300]}") from None
    resources = ray.cluster_resources()
    log.info("Ray cluster: %d nodes, %g CPUs, %.1f GiB of memory for tasks", len(ray.nodes()),
             resources.get("CPU", 0), resources.get("memory", 0) / 1024 ** 3)


# --- the model, shipped once --------------------------------------------------------------------------
@dataclass(frozen=True)
class ShippedModel:
    """The model file in the object store: ``path`` as the driver names it (recorded in ``settings.json``
    and ``model.json`` exactly as one machine records it), its SHA-256, and the object holding its bytes."""

    path: str
    sha256: str
    data: Any  # ray.ObjectRef of the file's bytes

    def local_copy(self) -> Path:
        """The model as a file on this node: fetched from the object store once per node, then reused."""
        copy = Path(tempfile.gettempdir()) / "m3vsnet-models" / f"{self.sha256}.onnx"
        if not copy.is_file():
            import ray

            atomic_write_bytes(copy, ray.get(self.data))
        return copy


def ship_model(path: Path) -> ShippedModel:
    """Put the model file into the cluster's object store (once for the whole run)."""
    import ray

    return ShippedModel(str(path), file_sha256(path), ray.put(path.read_bytes()))


class ShippedEstimator(DepthEstimator):
    """A :class:`DepthEstimator` of a shipped model that records the model as the driver names it."""

    def __init__(self, shipped: ShippedModel, options):
        model = DepthModel(shipped.local_copy(), options.threads, backend=options.backend, precision=options.precision)
        super().__init__(model, options.threads, options.inverse_depth, options.max_side, options.max_memory,
                         options.resize_mode, options.tile, options.backend, options.precision,
                         depth_sampling=options.depth_sampling)
        self.shipped = shipped
        self.info = replace(self.info, path=Path(shipped.path))

    def settings(self) -> dict:
        return {**super().settings(), "model": self.shipped.path, "model_sha256": self.shipped.sha256}


#: Estimators of this worker process, reused by its later tasks: (model hash, options) -> estimator.
_ESTIMATORS: dict[tuple, Any] = {}


def shipped_estimator(shipped: ShippedModel, options):
    """The estimator of ``shipped`` with ``options`` (:class:`InferOptions`), made once per worker process."""
    key = (shipped.sha256, options.threads, options.inverse_depth, options.depth_sampling, options.max_side,
           options.max_memory, options.resize_mode, options.tile, options.backend, options.precision)
    if key not in _ESTIMATORS:
        _ESTIMATORS.clear()  # one model at a time per process
        _ESTIMATORS[key] = ShippedEstimator(shipped, options)
    return _ESTIMATORS[key]


# --- what runs in the tasks -------------------------------------------------------------------------
class TaskClaims(FolderClaims):
    """Claims of a task: the driver holds the batch folder's lock; a task makes and marks the run folder it
    writes but locks nothing (a dead node's lock must not hold up the task's rerun elsewhere)."""

    def __init__(self, out_root: Path):
        super().__init__()
        self.out_root = Path(out_root)

    def take(self, path: Path, kind: str, what: str = "folder") -> Path:
        path = Path(path)
        if path != self.out_root:
            mark_folder(path, kind)
        return path


def _enter(cwd: str, out_root: Path) -> None:
    """Work in the folder the command was started in (relative paths mean there what they meant there)."""
    if Path(cwd).is_dir():
        os.chdir(cwd)
    if not Path(cwd).is_dir() or not Path(out_root).is_dir():
        raise InputError(f"not on node {socket.gethostname()}: the inputs and --out must be on storage every node "
                         f"sees at the same paths, and the command started in such a folder", cwd)


def _node() -> str:
    try:
        import ray

        return ray.util.get_node_ip_address()
    except Exception:  # noqa: BLE001 - only for the log
        return socket.gethostname()


class ClusterSceneJob(SceneJob):
    """A scene's stages in a task: the model from the object store; with ``summary``, the views were
    computed by view tasks and this job fuses, meshes, scores and reports."""

    def __init__(self, scene: SceneInput, out_root: Path, options: ReconstructOptions, shipped: ShippedModel | None,
                 summary: InferSummary | None = None):
        super().__init__(scene, out_root, options, TaskClaims(out_root))
        self.shipped, self.summary = shipped, summary
        if summary is not None:
            self.times["infer"] = summary.seconds_total
            self.offset = summary.seconds_total

    def estimator_for(self, model):
        if self.shipped is None or self.adaptation is not None:
            return None  # an adapted model, written into the run folder on storage every node sees
        return shipped_estimator(self.shipped, self.options.infer_options(model))

    def infer(self, scene_dir: Path, model) -> InferSummary:
        if self.summary is not None:
            return self.summary
        return super().infer(scene_dir, model)


def reconstruct_scene_task(scene: SceneInput, out_root: Path, options: ReconstructOptions,
                           shipped: ShippedModel | None, cwd: str,
                           summary: InferSummary | None = None) -> tuple[SceneOutcome, str]:
    """One scene, every stage (``summary``: its views are done; fusion onwards) -> ``(SceneOutcome, node)``.

    A scene's own fault (bad input, a full disk) is its failed outcome, as on one machine; a transient error
    (:data:`TRANSIENT_ERRORS`) is raised so that Ray runs the task again."""
    _enter(cwd, out_root)
    job = ClusterSceneJob(scene, out_root, options, shipped, summary)
    try:
        outcome = job.run()
    except TRANSIENT_ERRORS:
        raise
    except Exception as err:  # noqa: BLE001 - one scene's fault must not stop the batch
        outcome = failed_outcome(scene, out_root, err)
    return outcome, _node()


@dataclass
class ViewsDone:
    """What a view task returns: each view's output fingerprints (for ``settings.json``) and its timings."""

    outputs: dict[int, dict] = field(default_factory=dict)
    seconds_read: float = 0.0
    seconds_network: float = 0.0
    seconds_write: float = 0.0
    peak_memory: int = 0
    node: str = ""


class _OutputRecords:
    """Stands in for the run's records in :func:`run_views`: fingerprints each view's outputs as written."""

    def __init__(self, run_dir: Path):
        self.run_dir, self.outputs = run_dir, {}

    def written(self, view_id: int) -> None:
        self.outputs[view_id] = outputs_record(view_outputs(self.run_dir, view_id))


def infer_views_task(scene_dir: str, run_dir: Path, options, shipped: ShippedModel, cwd: str,
                     input_size: tuple[int, int], num_views: int, sources: dict[int, list[int]],
                     views: list[int]) -> ViewsDone:
    """Depth and confidence maps of some reference views of a planned scene, written into its run folder."""
    _enter(cwd, run_dir)
    estimator = shipped_estimator(shipped, options)
    scene = load_scene(scene_dir, depth_line=options.depth_line)
    summary = InferSummary(out_dir=run_dir, input_size=input_size, num_views=num_views)
    records = _OutputRecords(run_dir)
    run_views(scene, estimator, sources, views, summary, False, records, options.masks)
    return ViewsDone(records.outputs, summary.seconds_read, summary.seconds_network, summary.seconds_write,
                     peak_rss(), _node())


# --- the driver ---------------------------------------------------------------------------------------
def task_options(options: ReconstructOptions) -> ReconstructOptions:
    """The options the tasks run with: the command's, with no progress bars, and ``--threads`` the CPUs each
    task asks for (default 1)."""
    return replace(options, quiet=True, threads=options.threads or 1)


@dataclass
class SplitScene:
    """A scene whose views run as view tasks: its plan and records (kept by the driver) and what came back."""

    index: int
    plan: Any          # InferencePlan
    records: Any       # RunRecords: the driver writes settings.json
    todo: list[int]
    memory: int
    pending: set = field(default_factory=set)
    done: list[ViewsDone] = field(default_factory=list)


class ClusterBatch:
    """The driver's side of ``reconstruct --ray``: submits the tasks, follows them, writes the split scenes'
    records, and returns the outcomes in the batch's order."""

    def __init__(self, scenes: list[SceneInput], out_root: Path, options: ReconstructOptions, cluster: ClusterOptions,
                 claims: FolderClaims):
        import ray

        self.ray, self.scenes, self.out_root, self.cluster, self.claims = ray, scenes, out_root, cluster, claims
        self.options = task_options(options)
        self.cwd = os.getcwd()
        adapting = options.adapting
        self.model_path = None if adapting else resolve_model_path(options.model)
        self.shipped = None if adapting else ship_model(self.model_path)
        self.estimator = None  # the driver's, for planning
        self.nodes: list[dict] | None = None  # the resources of the cluster's nodes
        self.outcomes: list = [None] * len(scenes)
        self.pending: dict[Any, tuple[str, int]] = {}  # task -> (what, scene index)
        self.split: dict[int, SplitScene] = {}
        self.bars = _Bars(len(scenes), enabled=not options.quiet)
        self.scene_task, self.views_task = ray.remote(reconstruct_scene_task), ray.remote(infer_views_task)

    def check_fits(self, memory: int) -> None:
        """:class:`InputError` when no node of the cluster offers a task's CPUs and memory (Ray would wait for
        such a node forever)."""
        cpus = self.options.threads

        def fits(nodes: list[dict]) -> bool:
            return any(r.get("CPU", 0) >= cpus and r.get("memory", 0) >= memory for r in nodes)

        if self.nodes is None or not fits(self.nodes):  # asked once, and again before a scene is refused
            self.nodes = [n.get("Resources", {}) for n in self.ray.nodes() if n.get("Alive")]
        nodes = self.nodes
        if not fits(nodes):
            largest = max((r.get("memory", 0) for r in nodes if r.get("CPU", 0) >= cpus), default=0)
            raise InputError(f"a task of this scene needs {cpus} CPUs and {memory / GIB:.1f} GiB, but no node of the "
                             f"cluster offers that (the most memory beside {cpus} CPUs: {largest / GIB:.1f} GiB); use "
                             f"fewer --threads, a smaller --max-memory or --max-side")

    def task_resources(self, name: str, memory: int) -> dict:
        """What a task asks Ray for: the CPUs of --threads, its memory, its retries and its name."""
        return {"num_cpus": self.options.threads, "memory": int(memory), "max_retries": self.cluster.task_retries,
                "retry_exceptions": list(TRANSIENT_ERRORS), "name": name}

    def run(self) -> list:
        with logging_redirect_tqdm([log]) if self.bars.enabled else contextlib.nullcontext():
            for index, scene in enumerate(self.scenes):
                self.submit(index, scene)
            while self.pending:
                ready, _ = self.ray.wait(list(self.pending), num_returns=1)
                what, index = self.pending.pop(ready[0])
                self.collect(what, index, ready[0])
            self.bars.close()
        return self.outcomes

    # -- submitting
    def submit(self, index: int, scene: SceneInput) -> None:
        plan = self.plan(scene)
        memory = self.view_memory(plan)
        try:
            self.check_fits(memory)
        except Exception as err:  # noqa: BLE001 - one scene's fault must not stop the batch
            self.finish(index, failed_outcome(scene, self.out_root, err))
            return
        if plan is None or self.cluster.views_per_task == 0 or len(plan.sources) <= self.cluster.views_per_task:
            self.bars.add_views(len(plan.sources) if plan is not None else 0)
            task = self.scene_task.options(**self.task_resources(f"scene {scene.name}", memory))
            self.pending[task.remote(scene, self.out_root, self.options, self.shipped, self.cwd)] = ("scene", index)
            return
        try:
            self.submit_views(index, scene, plan, memory)
        except Exception as err:  # noqa: BLE001 - one scene's fault must not stop the batch
            self.finish(index, failed_outcome(scene, self.out_root, err))

    def plan(self, scene):
        """The scene's inference planned here as one machine plans it (nothing written), or None where it
        cannot be planned before its task runs (photos, COLMAP projects, --adapt) or fails (the task then
        fails as one machine would, with the same reason)."""
        if scene.kind != "mvsnet" or self.model_path is None:
            return None
        job = SceneJob(scene, self.out_root, self.options, self.claims)
        options = self.options.infer_options(self.model_path)
        try:
            job.replace_other_input()  # --overwrite: the other input's results go before the plan reads them
            if self.estimator is None:
                self.estimator = make_estimator(options)
            return plan_inference(scene.path, job.run_dir, options, self.estimator)
        except Exception as err:  # noqa: BLE001
            log.debug("%s: not planned here (%s): the scene runs as one task", scene.name, err)
            return None

    def view_memory(self, plan) -> int:
        """Bytes a task of the scene asks for: the memory planner's estimate of one of its views (the default
        budget of a view where the scene is not planned yet)."""
        if plan is None:
            return memory_budget(self.options.max_memory)
        (width, height), summary, info = plan.summary.input_size, plan.summary, self.estimator.info
        window = None
        if summary.tile is not None:
            window = window_size(width // info.depth_scale, height // info.depth_scale, summary.tile, DEFAULT_MARGIN)
        return estimate_view_memory(width, height, info.depth_num, summary.num_views, info.depth_scale, window,
                                    staged=self.estimator.model.has_stages).bytes

    def submit_views(self, index: int, scene, plan, memory: int) -> None:
        """Check, claim and prepare the run folder as one machine does, then one task per ``--views-per-task``
        views to compute (the fusion task follows when they are done)."""
        job = SceneJob(scene, self.out_root, self.options, self.claims)
        job.check_fusion(plan)
        job.claim()
        records, todo = open_run_folder(plan, self.claims)
        split = self.split[index] = SplitScene(index, plan, records, todo, memory)
        self.bars.add_views(len(plan.sources))
        self.bars.views(len(plan.summary.views_skipped))
        step = self.cluster.views_per_task
        task, summary = self.views_task, plan.summary
        for start in range(0, len(todo), step):
            views = todo[start:start + step]
            resources = self.task_resources(f"views {scene.name} {views[0]}-{views[-1]}", memory)
            ref = task.options(**resources).remote(str(scene.path), job.run_dir, plan.options, self.shipped, self.cwd,
                                                 summary.input_size, summary.num_views,
                                                 {v: plan.sources[v] for v in views}, views)
            split.pending.add(ref)
            self.pending[ref] = ("views", index)
        if not todo:
            self.submit_fusion(split)

    def submit_fusion(self, split: SplitScene) -> None:
        """The split scene's summary (as one machine's inference would return it) and its fusion task."""
        summary = split.plan.summary
        summary.views_done = list(split.todo)
        summary.seconds_read = sum(d.seconds_read for d in split.done)
        summary.seconds_network = sum(d.seconds_network for d in split.done)
        summary.seconds_write = sum(d.seconds_write for d in split.done)
        summary.peak_memory = max([d.peak_memory for d in split.done], default=0)
        summary.seconds_total = time.perf_counter() - split.plan.started
        scene = self.scenes[split.index]
        plan, split.plan = split.plan, None  # the scene and estimator stay here; the task needs the summary
        task = self.scene_task.options(**self.task_resources(f"fuse {scene.name}", split.memory))
        ref = task.remote(scene, self.out_root, self.options, self.shipped, self.cwd, plan.summary)
        self.pending[ref] = ("fuse", split.index)

    # -- collecting
    def collect(self, what: str, index: int, ref) -> None:
        scene = self.scenes[index]
        try:
            result = self.ray.get(ref)
        except Exception as err:  # noqa: BLE001 - a task's error, or its node lost for good
            if what == "views" and index not in self.split:
                return  # a scene that failed already: its other view tasks were cancelled
            if what == "views":
                self.cancel(self.split.pop(index))
            self.finish(index, failed_outcome(scene, self.out_root, getattr(err, "cause", None) or err))
            return
        if what == "views":
            split = self.split.get(index)
            if split is None:  # the scene failed already
                return
            split.pending.discard(ref)
            split.done.append(result)
            for view_id in sorted(result.outputs):
                split.records.written(view_id, result.outputs[view_id])
            self.bars.views(len(result.outputs))
            log.debug("%s: views %s done on %s", scene.name, sorted(result.outputs), result.node)
            if not split.pending:
                self.submit_fusion(self.split.pop(index))
            return
        outcome, node = result
        if what == "scene":
            self.bars.views(outcome.views)
        log.info("%s: %s on %s (%d views, %d points, %.1f s)", scene.name, outcome.status, node, outcome.views,
                 outcome.points, outcome.seconds)
        self.finish(index, outcome)

    def cancel(self, split: SplitScene) -> None:
        """Cancel a failed scene's other view tasks (still collected, so that their errors are handled)."""
        for ref in split.pending - {None}:
            self.ray.cancel(ref)

    def finish(self, index: int, outcome) -> None:
        self.outcomes[index] = outcome
        self.bars.scene()


class _Bars:
    """Progress over the whole cluster: scenes done, and views done of those planned so far."""

    def __init__(self, scenes: int, enabled: bool):
        self.enabled = enabled
        if enabled:
            self._scenes = tqdm(total=scenes, desc="scenes", unit="scene", file=sys.stderr, position=0)
            self._views = tqdm(total=0, desc="views", unit="view", file=sys.stderr, position=1)

    def add_views(self, count: int) -> None:
        if self.enabled and count:
            self._views.total += count
            self._views.refresh()

    def views(self, count: int) -> None:
        if self.enabled and count:
            self._views.update(count)

    def scene(self) -> None:
        if self.enabled:
            self._scenes.update(1)

    def close(self) -> None:
        if self.enabled:
            self._views.close()
            self._scenes.close()


def run_on_cluster(options: ReconstructOptions, cluster: ClusterOptions) -> int:
    """``reconstruct INPUT... --ray [ADDRESS]``: every check first, then the cluster, then the tasks."""
    ray = require_ray()
    if options.demo:
        raise InputError("--ray reconstructs the INPUT scenes on a cluster; give them (the demo runs without --ray)")
    out_root, scenes, batch = plan_batch(options)
    connect(cluster)
    try:
        with FolderClaims() as claims:
            claims.take(out_root, BATCH_KIND, "batch folder")  # held by this process for the whole run
            outcomes = ClusterBatch(scenes, out_root, options, cluster, TaskClaims(out_root)).run()
            write_batch_record(outcomes, out_root, options.shard, batch)
            write_batch_index(outcomes, out_root)
    finally:
        ray.shutdown()
    return finish_batch(outcomes, out_root)


# --- merging shards ---------------------------------------------------------------------------------
def merge_shards(root: Path) -> int:
    """``reconstruct --merge OUT``: the batches in ``OUT/*/`` (the shards of one run, each a batch folder) as
    one ``OUT/index.html``, ``OUT/batch.json`` and summary table; exit 2 when a scene failed or a shard of
    ``I/N`` is missing."""
    if not root.is_dir():
        raise InputError("is not a folder; --merge takes the folder that holds the shards' batch folders", root)
    records = {}
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and (p / "batch.json").is_file()):
        try:
            record = json.loads((folder / "batch.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            raise InputError("unreadable batch record", folder / "batch.json") from None
        if isinstance(record, dict) and record.get("kind") == BATCH_KIND:
            records[folder / "batch.json"] = record
    check_shard_records(records)  # shards of one run: the same scenes and settings, each scene run once
    outcomes, shards, counts = [], {}, set()
    for path, record in records.items():
        folder = path.parent
        shard = record.get("shard")
        if shard:
            shards[tuple(shard)] = folder.name
            counts.add(shard[1])
        for row in record.get("scenes", []):
            outcomes.append(SceneOutcome(**{**row, "name": f"{folder.name}/{row['name']}"}))
    if not outcomes:
        raise InputError("holds no batch folders (OUT/NAME/batch.json, as reconstruct --shard I/N --out OUT/NAME "
                         "writes them) to merge", root)
    missing = sorted(f"{i}/{n}" for n in counts for i in range(n) if (i, n) not in shards)
    common = next((r for r in records.values() if r.get("shard")), {})
    record = {"kind": BATCH_KIND, "shards": sorted(shards.values()), "missing_shards": missing,
              **{key: common[key] for key in ("batch_scenes", "settings", "settings_sha256") if key in common},
              "scenes": [asdict(o) for o in outcomes]}
    atomic_write_text(root / "batch.json", json.dumps(record, indent=1, default=str) + "\n")
    write_batch_index(outcomes, root)
    print_summary(outcomes, root)
    failed = [o.name for o in outcomes if o.status == "failed"]
    if missing:
        print(f"shards missing: {', '.join(missing)} (not run yet, or their batch record was not written)",
              file=sys.stderr)
    if failed:
        print(f"{len(failed)} of {len(outcomes)} scenes failed: {', '.join(failed)}", file=sys.stderr)
    return 2 if failed or missing else 0
