"""``reconstruct --ray`` against one process: scenes per hour and views per second by worker processes.

A local Ray cluster of W worker processes (``ray start --head --num-cpus W`` on a loopback address, each task
asking for one CPU) runs:

* ``batch``: ``--scenes`` synthetic scenes of ``--views`` views, each scene one task (``--views-per-task 0``);
* ``split``: one scene of ``--split-views`` views as view tasks of ``--views-per-task`` views, then its fusion task;

and the same inputs run in one ``m3vsnet reconstruct`` process with one thread (``serial``), the baseline.
Each time is the ``reconstruct`` command's wall time, process start to exit: joining the cluster, shipping
the model and planning included, starting the cluster not (its time is reported beside).  Every run's
point clouds and depth maps are compared with the serial run's (``identical``: every file byte for byte).

    python bench/record.py --out bench/results/cluster_160x128.txt --model runtime/models/m3vsnet_d48.onnx -- \\
        python bench/bench_cluster.py --workers 1,2,4
"""

from __future__ import annotations

import argparse
import hashlib
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODEL = REPO / "runtime" / "models" / "m3vsnet_d48.onnx"
HOST = "127.0.0.2"


def make_scenes(root: Path, count: int, views: int, width: int, height: int, seed: int) -> Path:
    from m3vsnet.runtime.synthetic import make_synthetic_scene

    root.mkdir(parents=True)
    for index in range(count):
        make_synthetic_scene(root / f"scene{index:02d}", seed=seed + index, kind="heightfield", width=width,
                             height=height, num_views=views)
    return root


def outputs_digest(out: Path) -> str:
    """One hash of every scene's depth maps, confidence maps, records and point cloud."""
    digest = hashlib.sha256()
    for path in sorted(out.rglob("*")):
        if path.is_file() and (path.suffix in (".pfm", ".ply") or path.name in ("settings.json", "model.json")):
            digest.update(path.relative_to(out).as_posix().encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def run_reconstruct(inputs: Path, out: Path, model: Path, env: dict, *options: str) -> float:
    """Wall seconds of one ``m3vsnet reconstruct`` process."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "m3vsnet", "reconstruct", str(inputs), "--out", str(out), "--model", str(model),
           "--photometric", "0.3", "--quiet", *options]
    start = time.perf_counter()
    result = subprocess.run(cmd, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - start
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{result.stderr[-3000:]}")
    return seconds


class Cluster:
    """A one-node Ray cluster of ``cpus`` worker CPUs on a loopback address, stopped by its process group."""

    def __init__(self, cpus: int, root: Path, env: dict):
        self.root, self.env = root / f"ray{cpus}", env
        self.root.mkdir()
        with socket_port() as port:
            self.address = f"{HOST}:{port}"
        self.log = self.root / "head.log"
        start = time.perf_counter()
        self.process = subprocess.Popen(
            [str(Path(sys.executable).with_name("ray")), "start", "--head", "--block", "--num-cpus", str(cpus),
             "--node-ip-address", HOST, "--port", self.address.rsplit(":", 1)[1], "--include-dashboard=false",
             "--object-store-memory", str(200 * 1024 ** 2), "--disable-usage-stats", "--temp-dir", str(self.root)],
            stdout=open(self.log, "wb"), stderr=subprocess.STDOUT, env=env, start_new_session=True)  # noqa: SIM115
        while "Ray runtime started" not in self.log.read_text(errors="replace"):
            if self.process.poll() is not None:
                raise SystemExit(f"ray start failed:\n{self.log.read_text(errors='replace')[-3000:]}")
            time.sleep(0.5)
        self.start_seconds = time.perf_counter() - start

    def stop(self) -> None:
        for signum in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(self.process.pid, signum)
            except ProcessLookupError:
                return
            try:
                self.process.wait(timeout=15)
                return
            except subprocess.TimeoutExpired:
                continue


class socket_port:
    """A free TCP port on :data:`HOST` (a context manager yielding it)."""

    def __enter__(self) -> int:
        import socket

        self.sock = socket.socket()
        self.sock.bind((HOST, 0))
        return self.sock.getsockname()[1]

    def __exit__(self, *exc) -> None:
        self.sock.close()


def row(mode: str, workers: str, seconds: float, scenes: int, views: int, baseline: float, identical: bool,
        start: float | None) -> str:
    return (f"{mode:<6} {workers:>7} {seconds:8.1f} {scenes / seconds * 3600:11.0f} {views / seconds:8.2f} "
            f"{baseline / seconds:8.2f} {'yes' if identical else 'NO':>9} "
            f"{'' if start is None else f'{start:.1f}':>8}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workers", default="1,2,4", help="worker processes of the local cluster (default 1,2,4)")
    parser.add_argument("--scenes", type=int, default=4, help="scenes of the batch (default 4)")
    parser.add_argument("--views", type=int, default=4, help="views per scene of the batch (default 4)")
    parser.add_argument("--split-views", type=int, default=12, help="views of the split scene (default 12)")
    parser.add_argument("--views-per-task", type=int, default=2, help="views per view task (default 2)")
    parser.add_argument("--size", default="160x128", help="image size (default 160x128)")
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    workers = [int(w) for w in args.workers.split(",")]
    work = Path(tempfile.mkdtemp(prefix="m3bench-", dir="/tmp"))  # short: Ray's socket paths live under it
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(16), "RAY_USAGE_STATS_ENABLED": "0",
           "OMP_NUM_THREADS": "1"}
    try:
        batch = make_scenes(work / "batch", args.scenes, args.views, width, height, seed=5000)
        split = make_scenes(work / "split", 1, args.split_views, width, height, seed=6000) / "scene00"
        batch_views, split_views = args.scenes * args.views, args.split_views
        serial_batch = run_reconstruct(batch, work / "serial-batch", args.model, env, "--threads", "1")
        serial_split = run_reconstruct(split, work / "serial-split", args.model, env, "--threads", "1")
        reference = {"batch": outputs_digest(work / "serial-batch"), "split": outputs_digest(work / "serial-split")}
        print(f"# {args.scenes} scenes of {args.views} views and one scene of {args.split_views} views "
              f"({args.views_per_task} per view task), {width}x{height}, D=48 model, one thread per task; "
              f"{os.cpu_count()} logical CPUs")
        print("# mode   workers  seconds  scenes/hour  views/s  speed-up  identical  ray start (s)")
        print(row("batch", "serial", serial_batch, args.scenes, batch_views, serial_batch, True, None))
        print(row("split", "serial", serial_split, 1, split_views, serial_split, True, None))
        sys.stdout.flush()
        for count in workers:
            cluster = Cluster(count, work, env)
            try:
                out = work / f"ray{count}-batch"
                seconds = run_reconstruct(batch, out, args.model, env, "--ray", cluster.address,
                                          "--views-per-task", "0")
                print(row("batch", str(count), seconds, args.scenes, batch_views, serial_batch,
                          outputs_digest(out) == reference["batch"], cluster.start_seconds))
                out = work / f"ray{count}-split"
                seconds = run_reconstruct(split, out, args.model, env, "--ray", cluster.address,
                                          "--views-per-task", str(args.views_per_task))
                print(row("split", str(count), seconds, 1, split_views, serial_split,
                          outputs_digest(out) == reference["split"], cluster.start_seconds))
                sys.stdout.flush()
            finally:
                cluster.stop()
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
