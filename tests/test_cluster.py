"""``reconstruct --ray`` on a real two-node Ray cluster on loopback, a node killed mid-run, and the Slurm array.

The cluster is two ``ray start`` nodes of one CPU each on loopback addresses (127.0.0.2 and 127.0.0.3, in
temporary folders, stopped in teardown); the batch is three small synthetic scenes and one scene split into
view tasks, reconstructed with the bundled D=48 model.  Every file a scene writes must equal, byte for byte,
what one machine writes (its reports' timings and paths aside).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from m3vsnet.cli import main
from m3vsnet.runtime.engine.model import DEMO_MODEL_PATH
from m3vsnet.runtime.formats.ply import read_ply
from m3vsnet.runtime.synthetic import make_synthetic_scene

REPO = Path(__file__).resolve().parents[1]
SIZE = (160, 128)
#: Scenes of the batch: name -> (seed, views).  "big" has more views than --views-per-task: view tasks.
SCENES = {"big": (3010, 6), "s0": (3000, 4), "s1": (3001, 4), "s2": (3002, 4)}
VIEWS_PER_TASK = "2"
#: Report fields that say when, where and how fast, not what was made.
VARYING = {"seconds", "seconds_total", "peak_memory_bytes", "memory_budget_bytes", "input"}
VARYING_INFERENCE = {"out_dir", "network", "seconds_total", "seconds_network", "seconds_read", "seconds_write",
                     "seconds_per_view", "peak_memory_bytes", "memory_budget_bytes"}

#: The test clusters' token (Ray's token authentication; one per test process, which Ray reads once).
TOKEN = secrets.token_hex(16)

try:
    import ray  # noqa: F401
    HAS_RAY = True
except ImportError:
    HAS_RAY = False
needs_ray = pytest.mark.skipif(not HAS_RAY, reason="needs the [ray] extra")


def reconstruct(*args: str) -> int:
    return main(["reconstruct", "--model", str(DEMO_MODEL_PATH), "--quiet", "--photometric", "0.3", *args])


@pytest.fixture(scope="module")
def batch(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("batch")
    for name, (seed, views) in SCENES.items():
        make_synthetic_scene(root / name, seed=seed, kind="heightfield", width=SIZE[0], height=SIZE[1],
                             num_views=views)
    return root


@pytest.fixture(scope="module")
def serial(batch, tmp_path_factory) -> Path:
    """The batch reconstructed on one machine: what every cluster run must reproduce."""
    out = tmp_path_factory.mktemp("serial") / "out"
    assert reconstruct(str(batch), "--out", str(out)) == 0
    return out


def scene_files(run_dir: Path) -> dict[str, bytes]:
    """Every file a scene wrote, by path in its folder, but the reports (they hold timings)."""
    return {p.relative_to(run_dir).as_posix(): p.read_bytes() for p in sorted(run_dir.rglob("*"))
            if p.is_file() and p.name not in ("report.json", "report.html") and not p.name.startswith(".")}


def report_content(run_dir: Path, resumed: bool = False) -> dict:
    """A scene's report without what may differ between runs (timings, paths, the engine's thread count;
    ``resumed``: which views were computed and which kept)."""
    report = json.loads((run_dir / "report.json").read_text())
    for key in VARYING:
        report.pop(key, None)
    for key in VARYING_INFERENCE | ({"views_done", "views_skipped"} if resumed else set()):
        report["inference"].pop(key, None)
    report["fusion"].pop("seconds", None)
    for key in ("ply", "preview"):
        report["fusion"].pop(key, None)
    return report


def assert_same_as_serial(out: Path, serial: Path, resumed: bool = False) -> None:
    for name in SCENES:
        expected, got = scene_files(serial / name), scene_files(out / name)
        assert sorted(got) == sorted(expected), f"{name}: other files than one machine writes"
        different = [path for path in expected if got[path] != expected[path]]
        assert not different, f"{name}: {different} differ from one machine's"
        assert report_content(out / name, resumed) == report_content(serial / name, resumed)
        cloud, reference = read_ply(out / name / "points.ply"), read_ply(serial / name / "points.ply")
        assert len(cloud) > 100 and np.array_equal(cloud.points, reference.points)
    def rows(batch: Path) -> list[tuple]:  # a resumed run skips the complete scenes
        return [(r["name"], "done" if resumed else r["status"], r["views"], r["points"])
                for r in json.loads((batch / "batch.json").read_text())["scenes"]]

    assert rows(out) == rows(serial)
    index = (out / "index.html").read_text()
    assert all(f'href="{name}/report.html"' in index for name in SCENES)


# --- the cluster ---------------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.2", 0))
        return sock.getsockname()[1]


class LocalCluster:
    """``ray start --head`` on 127.0.0.2 and a second node on 127.0.0.3, one CPU each, in ``root``; each
    node is a ``ray start --block`` process in its own process group, stopped by its id."""

    def __init__(self, root: Path):
        self.root, self.port = root, free_port()
        self.address = f"127.0.0.2:{self.port}"
        self.env = {**os.environ, "RAY_AUTH_TOKEN": os.environ["RAY_AUTH_TOKEN"]}
        self.nodes: dict[str, subprocess.Popen] = {}

    def start_node(self, name: str, *options: str) -> None:
        ray_cli = Path(sys.executable).with_name("ray")
        (self.root / name).mkdir()
        log = open(self.root / f"{name}.log", "wb")  # noqa: SIM115 - kept open for the node's life
        self.nodes[name] = subprocess.Popen(
            [str(ray_cli), "start", "--block", "--num-cpus", "1", "--object-store-memory", str(100 * 1024 ** 2),
             "--disable-usage-stats", "--temp-dir", str(self.root / name), *options],
            stdout=log, stderr=subprocess.STDOUT, env=self.env, start_new_session=True)

    def start(self) -> "LocalCluster":
        self.start_node("head", "--head", "--node-ip-address", "127.0.0.2", "--port", str(self.port),
                        "--include-dashboard=false")
        self.wait_until_started("head")
        self.start_node("worker", "--address", self.address, "--node-ip-address", "127.0.0.3")
        self.wait_until_started("worker")
        return self

    def wait_until_started(self, name: str, timeout: float = 120.0) -> None:
        """Until the node's ``ray start`` says it runs (a worker node: once it joined the head)."""
        log = self.root / f"{name}.log"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if "Ray runtime started" in log.read_text(errors="replace"):
                return
            if self.nodes[name].poll() is not None:
                break
            time.sleep(0.5)
        raise AssertionError(f"the {name} node did not start: " + log.read_text(errors="replace")[-2000:])

    def raylet(self, name: str):
        import psutil

        return next(p for p in psutil.Process(self.nodes[name].pid).children(recursive=True) if p.name() == "raylet")

    def running_task(self, name: str) -> str | None:
        """The name of a reconstruct task running on node ``name`` now (Ray titles the process ``ray::NAME``)."""
        import psutil

        for process in psutil.Process(self.nodes[name].pid).children(recursive=True):
            try:
                title = process.cmdline()[0] if process.cmdline() else ""
            except psutil.Error:
                continue
            if title.startswith(("ray::scene ", "ray::views ", "ray::fuse ")):
                return title[len("ray::"):]
        return None

    def stop(self) -> None:
        """Each node's process group ended by its id (a node whose raylet was killed may have left workers)."""
        for signum, wait in ((signal.SIGTERM, 10), (signal.SIGKILL, 10)):
            for process in self.nodes.values():
                try:
                    os.killpg(process.pid, signum)
                except ProcessLookupError:
                    pass
            for process in self.nodes.values():
                try:
                    process.wait(timeout=wait)
                except subprocess.TimeoutExpired:
                    pass


@pytest.fixture(scope="module")
def cluster():
    """One cluster for the module's tests (the test that kills its worker node runs last)."""
    saved = {key: os.environ.get(key) for key in ("RAY_AUTH_TOKEN", "RAY_USAGE_STATS_ENABLED")}
    os.environ.update(RAY_AUTH_TOKEN=TOKEN, RAY_USAGE_STATS_ENABLED="0")
    root = Path(tempfile.mkdtemp(prefix="m3ray-", dir="/tmp"))  # short: Ray's sockets live under it (107 bytes)
    running = LocalCluster(root)
    try:
        yield running.start()
    finally:
        running.stop()
        shutil.rmtree(root, ignore_errors=True)
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


# --- tests -------------------------------------------------------------------------------------------
@needs_ray
@pytest.mark.slow
def test_a_batch_on_a_two_node_cluster_is_byte_identical_to_one_machine(batch, serial, cluster, tmp_path, capsys):
    out = tmp_path / "out"
    assert reconstruct(str(batch), "--out", str(out), "--ray", cluster.address, "--views-per-task", VIEWS_PER_TASK) == 0
    table = capsys.readouterr().out
    rows = {line.split()[0]: line.split()[1:5] for line in table.splitlines() if line.split()[:1] != ["scene"]
            and len(line.split()) >= 5}
    assert all(rows[name][:2] == ["mvsnet", "done"] for name in SCENES)  # the summary table, as on one machine
    assert_same_as_serial(out, serial)

    # A resumed run after a crash computes only what is missing: one view of the split scene, then its fusion.
    run = out / "big"
    kept = {p.name: p.stat().st_mtime_ns for p in (run / "depth").glob("*.pfm")}
    for path in (run / "depth" / "00000003.pfm", run / "points.ply", run / "report.json"):
        path.unlink()
    assert reconstruct(str(batch), "--out", str(out), "--ray", cluster.address, "--views-per-task", VIEWS_PER_TASK,
                       "--resume") == 0
    report = json.loads((run / "report.json").read_text())
    assert report["inference"]["views_done"] == [3] and len(report["inference"]["views_skipped"]) == 5
    assert all((run / "depth" / name).stat().st_mtime_ns == stamp for name, stamp in kept.items()
               if name != "00000003.pfm")
    assert_same_as_serial(out, serial, resumed=True)


@needs_ray
@pytest.mark.slow
def test_a_task_no_node_can_take_fails_its_scene_at_once(batch, cluster, tmp_path, capsys):
    """Two CPUs per task on nodes of one: each scene fails with the reason, instead of waiting for ever."""
    assert reconstruct(str(batch / "s0"), str(batch / "big"), "--out", str(tmp_path / "out"), "--ray",
                       cluster.address, "--threads", "2") == 2
    captured = capsys.readouterr()
    assert "needs 2 CPUs" in captured.out and "no node of the cluster offers that" in captured.out
    assert "2 of 2 scenes failed" in captured.err


@needs_ray
@pytest.mark.slow
def test_a_node_killed_mid_run_loses_nothing(batch, serial, cluster, tmp_path, caplog):
    killed: list[str] = []

    def kill_the_worker_node_mid_task() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            task = cluster.running_task("worker")
            if task is not None:
                raylet = cluster.raylet("worker")
                raylet.kill()  # SIGKILL: the node dies with the task on it
                raylet.wait(timeout=30)
                killed.append(task)
                return
            time.sleep(0.2)

    killer = threading.Thread(target=kill_the_worker_node_mid_task, daemon=True)
    killer.start()
    out = tmp_path / "out"
    with caplog.at_level("INFO", logger="m3vsnet"):
        status = reconstruct(str(batch), "--out", str(out), "--ray", cluster.address, "--views-per-task",
                             VIEWS_PER_TASK)
    killer.join(timeout=10)
    assert killed, "no task ran on the worker node"
    assert status == 0
    # The scene whose task died with the node was finished on the head node, the only one left ...
    scene = killed[0].split()[1]
    finished = [r.getMessage() for r in caplog.records if r.getMessage().startswith(f"{scene}: done on ")]
    assert finished == [f"{scene}: done on 127.0.0.2" + finished[0].split("127.0.0.2", 1)[1]], finished
    # ... and the batch is what one machine makes, byte for byte.
    assert_same_as_serial(out, serial)


@needs_ray
def test_an_address_that_does_not_answer_is_one_line_before_any_work(batch, tmp_path, capsys):
    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.2", 0))
        port = sock.getsockname()[1]
    out = tmp_path / "out"
    assert reconstruct(str(batch / "s0"), "--out", str(out), "--ray", f"127.0.0.2:{port}") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not answer" in err[0] and f"127.0.0.2:{port}" in err[0]
    assert not out.exists()


def test_ray_missing_is_one_line_saying_what_to_install(batch, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails as without the extra
    assert reconstruct(str(batch / "s0"), "--out", str(tmp_path / "out"), "--ray") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["m3vsnet reconstruct: error: --ray needs Ray: pip install 'm3vsnet[ray]'"]
    assert not (tmp_path / "out").exists()


# --- Slurm -------------------------------------------------------------------------------------------
def run_array_task(task_id: int, count: int, out: Path, batch: Path) -> subprocess.CompletedProcess:
    """The array script as Slurm would run array task ``task_id`` of ``count`` (no Slurm needed)."""
    env = {**os.environ, "SLURM_ARRAY_TASK_ID": str(task_id), "SLURM_ARRAY_TASK_COUNT": str(count),
           "SLURM_ARRAY_TASK_MIN": "0", "SLURM_CPUS_PER_TASK": "1", "M3VSNET": f"{sys.executable} -m m3vsnet"}
    return subprocess.run(["bash", str(REPO / "scripts" / "slurm" / "reconstruct_array.sbatch"), str(out), str(batch),
                           "--", "--model", str(DEMO_MODEL_PATH), "--photometric", "0.3"],
                          capture_output=True, text=True, env=env, timeout=600)


@pytest.mark.slow
def test_the_slurm_array_script_shards_the_batch_and_the_merge_joins_them(batch, serial, tmp_path, capsys):
    out = tmp_path / "out"
    first = run_array_task(0, 2, out, batch)
    assert first.returncode == 0, first.stderr
    # One shard of two: the merge says which is missing.
    assert main(["reconstruct", "--merge", str(out)]) == 2
    assert "shards missing: 1/2" in capsys.readouterr().err
    second = run_array_task(1, 2, out, batch)
    assert second.returncode == 0, second.stderr

    # reconstruct takes scenes I, I+N, ... from 0: shard 0 of the sorted batch is big and s1, shard 1 s0 and s2.
    shards = {"shard-0-of-2": ["big", "s1"], "shard-1-of-2": ["s0", "s2"]}
    for shard, names in shards.items():
        for name in names:
            assert scene_files(out / shard / name) == scene_files(serial / name)
    assert main(["reconstruct", "--merge", str(out)]) == 0
    table = capsys.readouterr().out
    merged = json.loads((out / "batch.json").read_text())
    assert sorted(r["name"] for r in merged["scenes"]) == sorted(f"{s}/{n}" for s, names in shards.items()
                                                                  for n in names)
    assert merged["missing_shards"] == [] and all(r["status"] == "done" for r in merged["scenes"])
    index = (out / "index.html").read_text()
    assert "4 scenes" in index
    for shard, names in shards.items():
        for name in names:
            assert f'href="{shard}/{name}/report.html"' in index and (out / shard / name / "report.html").is_file()
            assert f"{shard}/{name}" in table
    # A rerun of a shard (a requeued array task) redoes nothing: --resume keeps every complete scene.
    stamp = (out / "shard-0-of-2" / "big" / "points.ply").stat().st_mtime_ns
    assert run_array_task(0, 2, out, batch).returncode == 0
    assert (out / "shard-0-of-2" / "big" / "points.ply").stat().st_mtime_ns == stamp


def test_the_array_script_refuses_to_run_outside_an_array(tmp_path):
    result = subprocess.run(["bash", str(REPO / "scripts" / "slurm" / "reconstruct_array.sbatch"), str(tmp_path / "o"),
                             str(tmp_path)], capture_output=True, text=True,
                            env={k: v for k, v in os.environ.items() if not k.startswith("SLURM_")})
    assert result.returncode != 0 and "not a Slurm array task" in result.stderr
    assert not (tmp_path / "o").exists()


def test_the_multinode_training_script_starts_torchrun_on_every_node(tmp_path):
    """With stand-ins for srun and scontrol (no Slurm), the command each node runs: one torchrun per node,
    rendezvous at the first node, every process in ``m3vsnet train``."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "scontrol").write_text("#!/bin/sh\nprintf 'gpu-node-7\\ngpu-node-8\\n'\n")
    (bin_dir / "srun").write_text(f"#!/bin/sh\nprintf '%s\\n' \"$@\" > {tmp_path / 'srun-args'}\n")
    for tool in bin_dir.iterdir():
        tool.chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "SLURM_JOB_NODELIST": "gpu-node-[7-8]",
           "SLURM_NNODES": "2", "SLURM_JOB_ID": "4242", "SLURM_GPUS_ON_NODE": "4"}
    result = subprocess.run(["bash", str(REPO / "scripts" / "slurm" / "train_multinode.sbatch"), "--data", "DATA",
                             "--out", "RUN"], capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stderr
    args = (tmp_path / "srun-args").read_text().split("\n")
    command = args[args.index("-m") - 1:]  # python -m torch.distributed.run ... -m m3vsnet train ...
    assert command[1:3] == ["-m", "torch.distributed.run"]
    joined = " ".join(command)
    assert "--nnodes 2 --nproc_per_node 4" in joined and "--rdzv_endpoint gpu-node-7:29500" in joined
    assert "--rdzv_id 4242" in joined and joined.strip().endswith("-m m3vsnet train --data DATA --out RUN")


def test_the_ray_extra_exists_and_ci_installs_it():
    import tomllib

    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(d.startswith("ray") for d in extras["ray"])
    assert "ray" in extras["test"][0].split("[", 1)[1].rstrip("]").split(",")


@needs_ray
def test_an_address_where_something_else_listens_says_no_ray_cluster_answers(batch, tmp_path, capsys):
    import http.server
    import threading

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):  # the server's own lines are not the command's
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        address = f"127.0.0.1:{server.server_address[1]}"
        out = tmp_path / "out"
        assert reconstruct(str(batch / "s0"), "--out", str(out), "--ray", address) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"--ray {address}: no Ray cluster answers at that address" in err[0], err
        assert "token" not in err[0] and not out.exists()
    finally:
        server.shutdown()
        server.server_close()
