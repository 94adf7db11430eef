"""Record a benchmark's result with what it ran on: the results files of ``bench/results/``.

    python bench/record.py --out bench/results/NAME.txt [--model M] -- python bench/bench_train.py ...
    python bench/record.py --out bench/results/NAME.json --json DIR/result.json [--model M] -- python bench/...

Runs the command after ``--``, shows its output, and writes ``--out``:

* a ``.txt`` out: a header of ``#`` lines (the provenance below), then the command's standard output;
* a ``.json`` out: the JSON file the command wrote (``--json``), with its absolute paths made relative
  (:func:`relative_paths`) and the provenance under the key ``"provenance"``.

The provenance (:func:`provenance`): the command, the date (UTC), the CPU model and logical CPUs, the
1-minute load average before and after, the git commit (and whether the tree had changes), the versions
of the engines, and the model's path (relative to the repository) and SHA-256; ``--model`` defaults to
the bundled default model.  Paths in results files are relative to the repository root, ``../shared/``
for the shared data beside it, or to the benchmark's own output folder (scratch files it wrote there).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
#: Where the benchmarks find the real data sets (docs/data.md): $M3VSNET_DATA, else ../shared/data.
DATA = Path(os.environ.get("M3VSNET_DATA") or REPO.parent / "shared" / "data").resolve()


def sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``, as lscpu shows it), else the platform's."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def git_state() -> tuple[str | None, bool | None]:
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                                    capture_output=True, text=True, check=True).stdout.strip())
        return commit, dirty
    except (OSError, subprocess.CalledProcessError):
        return None, None


def versions() -> dict:
    found = {"python": platform.python_version()}
    for name in ("numpy", "onnxruntime", "openvino", "torch", "open3d"):
        try:
            from importlib.metadata import version

            found[name] = version(name if name != "open3d" else "open3d-cpu")
        except Exception:  # not installed
            continue
    return found


def relative_path(text: str, bases: list[Path]) -> str:
    """``text`` with an absolute path made relative: to the data sets (``$M3VSNET_DATA/...``), the repository,
    ``../shared/...``, or a base."""
    if not text.startswith("/"):
        return text
    path = Path(text)
    for base, prefix in [(DATA, "$M3VSNET_DATA/"), (REPO, ""), (SHARED, "../shared/")] + [(b, "") for b in bases]:
        try:
            rest = path.relative_to(base)
        except ValueError:
            continue
        return prefix + (str(rest) if str(rest) != "." else ".")
    return text


def shown_argument(argument: str, scratch: list[Path]) -> str:
    """A command-line argument as a results file shows it: a scratch folder as ``OUT``, other paths relative."""
    for base in scratch:
        if argument.startswith("/") and Path(argument).resolve() == base:
            return "OUT"
    return relative_path(str(Path(argument).resolve()), []) if argument.startswith("/") else argument


def relative_paths(value, bases: list[Path]):
    """A JSON value with every absolute path string made relative (:func:`relative_path`)."""
    if isinstance(value, dict):
        return {k: relative_paths(v, bases) for k, v in value.items()}
    if isinstance(value, list):
        return [relative_paths(v, bases) for v in value]
    if isinstance(value, str):
        return relative_path(value, bases)
    return value


def provenance(command: list[str] | str, model: str | os.PathLike | None, load_before: float | None = None,
               load_after: float | None = None, seconds: float | None = None) -> dict:
    """What a result was measured with (module docstring)."""
    commit, dirty = git_state()
    if model == "none":  # the command uses no trained model (e.g. training speed with random weights)
        model_path = None
    elif model is not None:
        model_path = Path(model)
    else:
        from m3vsnet.runtime.engine.model import DEFAULT_MODEL_PATH

        model_path = DEFAULT_MODEL_PATH
    record = {
        "command": command if isinstance(command, str) else " ".join(command),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "cpu": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "load_average_1min": [load_before, load_after],
        "git_commit": commit,
        "git_tree_changed": dirty,
        "versions": versions(),
        "model": relative_path(str(model_path.resolve()), []) if model_path else None,
        "model_sha256": sha256(model_path) if model_path and model_path.is_file() else None,
    }
    if seconds is not None:
        record["seconds"] = round(seconds, 1)
    return record


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        print("usage: record.py --out FILE [--json FILE] [--model M] [--scratch DIR] -- COMMAND...", file=sys.stderr)
        return 2
    split = argv.index("--")
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="the results file (.txt or .json)")
    parser.add_argument("--json", type=Path, help="the JSON file the command writes (for a .json --out)")
    parser.add_argument("--model", help="the model the command measures (default: the bundled default model; "
                        "none: it uses no trained model)")
    parser.add_argument("--scratch", type=Path, action="append", default=[],
                        help="the command's output folder: paths under it are written relative to it")
    args = parser.parse_args(argv[:split])
    command = argv[split + 1:]
    load_before = os.getloadavg()[0]
    started = time.perf_counter()
    done = subprocess.run(command, cwd=REPO, stdout=subprocess.PIPE, text=True)
    sys.stdout.write(done.stdout)
    if done.returncode != 0:
        print(f"record.py: the command failed (exit {done.returncode}); nothing recorded", file=sys.stderr)
        return done.returncode
    bases = [p.resolve() for p in args.scratch]
    shown = [shown_argument(a, bases) for a in command]
    name = Path(shown[0]).name
    shown[0] = "python" if name.startswith("python") else name if name == "m3vsnet" else shown[0]
    record = provenance(shown, args.model, load_before, os.getloadavg()[0], time.perf_counter() - started)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.out.suffix == ".json":
        if args.json is None:
            print("record.py: a .json --out needs --json (the file the command wrote)", file=sys.stderr)
            return 2
        result = relative_paths(json.loads(args.json.read_text()), bases + [args.json.resolve().parent])
        args.out.write_text(json.dumps({"provenance": record, **result}, indent=1) + "\n")
    else:
        header = "".join(f"# {key}: {json.dumps(value) if not isinstance(value, str) else value}\n"
                         for key, value in record.items())
        body = done.stdout
        for base, prefix in [(b, "") for b in bases] + [(DATA, "$M3VSNET_DATA/"), (REPO, ""), (SHARED, "../shared/")]:
            body = body.replace(f"{base}/", prefix)
        for base in bases:
            body = body.replace(str(base), "OUT")
        args.out.write_text(header + "\n" + body)
    print(f"recorded: {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
