"""The torch.onnx exporters on the adapted model's export: the time of ``m3vsnet adapt``'s last step.

    python bench/record.py --out bench/results/export_exporters.json --json DIR/export_exporters.json -- \
        python bench/bench_export.py --out DIR --rounds 2

Exports the bundled checkpoint (what ``adapt`` starts from) at D=192 as ``adapt`` does (its verification cases,
no int8 head) with each exporter, ``--rounds`` times each in turn, and records per export: the wall time,
the exporter that made the file, the largest relative depth error of its verification against PyTorch,
and the file's size; then whether the exporters' models give the same depth on a synthetic view.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def export_once(exporter: str, out: Path) -> dict:
    from m3vsnet.adaptation import BUNDLED_CHECKPOINT
    from m3vsnet.export.onnx_export import export_checkpoint

    started = time.perf_counter()
    report = export_checkpoint(BUNDLED_CHECKPOINT, out, 192, exporter=exporter, int8=False)
    return {"exporter": exporter, "made_by": report.exporter, "seconds": round(time.perf_counter() - started, 2),
            "max_depth_rel_error": report.max_depth_error, "bytes": out.stat().st_size}


def same_depth(models: list[Path], scene_root: Path) -> float:
    """The largest relative depth difference between the models' depth maps of one synthetic view."""
    from m3vsnet.runtime.engine.estimator import DepthEstimator
    from m3vsnet.runtime.layouts.scenes import read_scene
    from m3vsnet.runtime.synthetic import make_synthetic_scene

    scene = read_scene(make_synthetic_scene(scene_root, seed=1000, kind="heightfield", width=320, height=256,
                                            num_views=3))
    views = [scene.views[i] for i in [0, *scene.sources(0, 2)]]
    images, cams = [v.read_image() for v in views], [v.cam for v in views]
    depths = [DepthEstimator(m, backend="onnxruntime", precision="fp32").estimate(images, cams).depth for m in models]
    return float(max(np.max(np.abs(d - depths[0]) / depths[0]) for d in depths[1:]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True,
                        help="scratch folder; the result is OUT/export_exporters.json")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--exporters", default="dynamo,torchscript")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    exporters = args.exporters.split(",")
    runs = []
    for round_index in range(args.rounds):
        for exporter in exporters:
            run = {"round": round_index, **export_once(exporter, args.out / f"{exporter}.onnx")}
            print(json.dumps(run), flush=True)
            runs.append(run)
    difference = same_depth([args.out / f"{e}.onnx" for e in exporters], args.out / "scene")
    summary = {e: {"median_seconds": float(np.median([r["seconds"] for r in runs if r["exporter"] == e])),
                   "max_depth_rel_error": max(r["max_depth_rel_error"] for r in runs if r["exporter"] == e)}
               for e in exporters}
    result = {"runs": runs, "summary": summary, "depth_difference_between_exporters": difference}
    (args.out / "export_exporters.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(summary), "max relative depth difference between the exporters' models:", difference)
    return 0


if __name__ == "__main__":
    sys.exit(main())
