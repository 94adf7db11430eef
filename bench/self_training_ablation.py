"""Self-training ablation: adaptation to the real DTU two-view sample with and without pseudo-label rounds.

Every variant starts from the same checkpoint (the bundled model's), takes the same number of steps on
the same windows with the same seed, and differs in one self-training switch: no labels (the
unsupervised loss alone), labels from the model, from the plane sweep or from both where they agree,
the pseudo-label weight, the consistency threshold, the number of rounds.  Each adapted model then
infers the two views (N=2, D=192, 640x512) and is scored against the sample's ground-truth depth
(share within 2 / 4 / 8 mm); nothing of the ground truth reaches the adaptation.

    python bench/self_training_ablation.py --steps 120 --out DIR [--variants NAME ...] [--synthetic SEED]

``--synthetic SEED``: the held-out synthetic scene of that seed (640x512, 5 views, N=3, exact depth)
instead of the DTU sample.

Writes DIR/self_training_ablation.json (per variant: the scores, the labelled share per round, the loss
before and after, minutes) and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quality_report as qr  # noqa: E402  (the DTU sample, the inference driver and the depth scores)

#: name -> adapt() keywords; "rounds" 0 is the unsupervised loss alone.
VARIANTS: dict[str, dict] = {
    "unsupervised only": {"pseudo_rounds": 0},
    "model labels, w 0.5, 2 rounds": {"pseudo_rounds": 2, "pseudo_label_weight": 0.5},
    "plane-sweep labels, w 0.5, 2 rounds": {"pseudo_rounds": 2, "pseudo_label_weight": 0.5,
                                            "pseudo_method": "planesweep"},
    "both agreeing, w 0.5, 2 rounds": {"pseudo_rounds": 2, "pseudo_label_weight": 0.5, "pseudo_method": "both"},
    "model labels, w 2, 2 rounds": {"pseudo_rounds": 2, "pseudo_label_weight": 2.0},
    "model labels, w 0.5, 2 rounds, depth 0.01": {"pseudo_rounds": 2, "pseudo_label_weight": 0.5,
                                                  "pseudo_geo_depth": 0.01},
    "model labels, w 0.5, 4 rounds": {"pseudo_rounds": 4, "pseudo_label_weight": 0.5},
    "both agreeing, w 0.5, 2 rounds, depth 0.002": {"pseudo_rounds": 2, "pseudo_label_weight": 0.5,
                                                    "pseudo_method": "both", "pseudo_geo_depth": 0.002},
}


def within(summary: dict) -> str:
    return " / ".join(f"{summary['within_percent'][k]:.1f}" for k in ("2", "4", "8"))


def evaluation_scene(args: argparse.Namespace) -> tuple[Path, dict[int, Path], int, str, str]:
    """The scene every variant adapts to and is scored on: (scene, ground-truth depth per view, N, the cam
    files' depth-line reading, a description)."""
    if args.synthetic is None:
        scene, truths = qr.dtu_two_view_scene(qr.DEFAULT_DTU_SAMPLE, args.out / "scenes" / "dtu_train_sample_2view")
        return scene, truths, 2, "interval", "DTU two-view sample (N=2, 640x512)"
    scene = qr.synthetic_scene(args.out / "scenes", args.synthetic, (640, 512), 5)
    truths = {int(p.stem): p for p in sorted((scene / "gt" / "depth_4").glob("[0-9]*.pfm"))}
    return scene, truths, 3, "auto", f"synthetic seed {args.synthetic} (5 views, N=3, 640x512)"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=120, help="adaptation steps of every variant")
    parser.add_argument("--window", type=qr.parse_size, default=(160, 128), help="adaptation window WxH")
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=list(VARIANTS),
                        metavar="NAME", help="variants to run (default: all)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    parser.add_argument("--synthetic", type=int, default=None, metavar="SEED",
                        help="adapt to the held-out synthetic scene of SEED instead of the DTU sample")
    parser.add_argument("--exporter", choices=("auto", "dynamo", "torchscript"), default="auto",
                        help="torch.onnx exporter of the adapted models (the same depth within the export check)")
    parser.add_argument("--out", type=Path, default=Path("self_training_ablation"))
    args = parser.parse_args(argv)

    from m3vsnet.adaptation import adapt
    from m3vsnet.runtime.engine.estimator import DepthEstimator
    from m3vsnet.runtime.engine.model import DEFAULT_MODEL_PATH
    from m3vsnet.runtime.engine.planesweep import PlaneSweepEstimator

    args.out.mkdir(parents=True, exist_ok=True)
    scene, truths, num_views, depth_line, description = evaluation_scene(args)
    path = args.out / "self_training_ablation.json"
    report = json.loads(path.read_text()) if path.is_file() else {}
    report.update({"scene": description, "steps": args.steps, "window": list(args.window),
                   "seed": 0, "start": "bundled checkpoint (training/configs/default_model.pt)"})
    rows = report.setdefault("rows", {})

    def save() -> None:
        path.write_text(json.dumps(report, indent=1, default=float) + "\n")

    bundled = DepthEstimator(DEFAULT_MODEL_PATH)
    for label, estimator in (("plane sweep", PlaneSweepEstimator(depth_num=bundled.info.depth_num, window=5)),
                             ("bundled model, not adapted", bundled)):
        if label not in rows:
            run = args.out / "runs" / label.replace(" ", "_").replace(",", "")
            qr.run_method(estimator, scene, run, num_views, depth_line)
            rows[label] = {"depth": qr.summarise_depth(qr.depth_scores(run, truths))}
            save()
        qr.log(f"{label}: {within(rows[label]['depth'])}")
    for name in args.variants:
        if name in rows:
            qr.log(f"{name}: {within(rows[name]['depth'])} (measured before)")
            continue
        slug = name.replace(" ", "_").replace(",", "")
        started = time.perf_counter()
        result = adapt(scene, args.out / "adapt" / slug / "adapted.onnx", steps=args.steps, size=args.window,
                       num_views=num_views, threads=args.threads, resume=True, progress=False,
                       exporter=args.exporter, **VARIANTS[name])
        run = args.out / "runs" / slug
        qr.run_method(DepthEstimator(result.model), scene, run, num_views, depth_line)
        rows[name] = {"depth": qr.summarise_depth(qr.depth_scores(run, truths)), "settings": VARIANTS[name],
                      "adaptation": result.as_dict(), "wall_minutes": round((time.perf_counter() - started) / 60, 2)}
        qr.log(f"{name}: {within(rows[name]['depth'])}; labelled {result.labelled}")
        save()
    save()
    print("| variant | within 2 / 4 / 8 mm (%) | labelled share per round | loss before -> after |")
    print("|---|---|---|---|")
    for name, row in rows.items():
        adaptation = row.get("adaptation") or {}
        shares = ", ".join(f"{100 * s:.0f} %" for s in adaptation.get("labelled") or []) or "-"
        loss = (f"{adaptation['loss_before']:.4f} -> {adaptation['loss_after']:.4f}" if adaptation else "-")
        print(f"| {name} | {within(row['depth'])} | {shares} | {loss} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
