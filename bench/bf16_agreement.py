"""How closely a model's bf16 head follows fp32 on real views: the measurement ``--precision auto`` rests on.

One real view of DTU scan37 at full size (the reference and its two best sources from ``pair.txt``, shrunk
to 640x512, D=192, N=3) runs through OpenVINO with the head in bf16 and through onnxruntime in fp32; the
share of depth pixels within 0.1 % of fp32 is what ``runtime/models/precision_real_views.json`` records for
the model's SHA-256 and this CPU's kind of bf16 unit (``--write``).  ``auto`` takes bf16 only where that
share is at least 97 % (:mod:`m3vsnet.runtime.engine.backends`).

    python bench/bf16_agreement.py [--model M.onnx] [--scene DIR] [--view 0] [--write RESULTS_FILE] --out DIR
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quality_report as qr  # noqa: E402  (the data folder)

from m3vsnet.runtime.engine.backends import MEASURED_AGREEMENT_FILE, cpu_flags  # noqa: E402
from m3vsnet.runtime.engine.estimator import DepthEstimator  # noqa: E402
from m3vsnet.runtime.engine.model import DEFAULT_MODEL_PATH  # noqa: E402
from m3vsnet.runtime.layouts.scenes import read_scene  # noqa: E402
from m3vsnet.runtime.runs.fingerprint import file_sha256  # noqa: E402

DEFAULT_SCENE = qr.DATA / "dtu" / "scan37_full"


def bf16_unit(flags: set[str]) -> str | None:
    """The kind of bf16 unit OpenVINO's bf16 runs on here (AMX first), None without one."""
    return "amx_bf16" if "amx_bf16" in flags else "avx512_bf16" if "avx512_bf16" in flags else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL_PATH)
    parser.add_argument("--scene", type=Path, default=DEFAULT_SCENE)
    parser.add_argument("--view", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="folder of the result (agreement.json)")
    parser.add_argument("--write", metavar="RESULTS_FILE", default=None,
                        help="record the share in precision_real_views.json, naming this committed results file")
    args = parser.parse_args(argv)
    unit = bf16_unit(cpu_flags())
    if unit is None:
        print("bf16_agreement: this CPU has no bf16 unit (AMX or AVX512-BF16)", file=sys.stderr)
        return 2
    scene = read_scene(args.scene)
    ids = [args.view, *scene.sources(args.view, 2)]
    images = [scene.views[i].read_image() for i in ids]
    cams = [scene.views[i].cam for i in ids]
    depth = {}
    for name, backend, precision in (("fp32", "onnxruntime", "fp32"), ("bf16", "openvino", "bf16")):
        estimator = DepthEstimator(args.model, max_side=640, backend=backend, precision=precision)
        depth[name] = estimator.estimate(images, cams).depth
    valid = np.isfinite(depth["fp32"]) & (depth["fp32"] > 0)
    relative = np.abs(depth["bf16"][valid] / depth["fp32"][valid] - 1)
    share = float(np.mean(relative < 1e-3))
    sha = file_sha256(args.model)
    result = {"model": str(args.model), "model_sha256": sha, "unit": unit, "within_0.1pct": round(share, 4),
              "views": f"{args.scene.name}, view {args.view} and its two best sources at 640x512, D=192, N=3; "
                       "OpenVINO bf16 head against onnxruntime fp32", "pixels": int(valid.sum())}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "agreement.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    if args.write:
        table = json.loads(MEASURED_AGREEMENT_FILE.read_text())
        entry = table.setdefault(sha, {"model": args.model.name, "bf16": {}})
        entry["bf16"][unit] = {"within_0.1pct": round(share, 4), "views": result["views"], "results": args.write}
        MEASURED_AGREEMENT_FILE.write_text(json.dumps(table, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
