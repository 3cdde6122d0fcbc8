"""ImageNet-pretrained vs random-init CoordiNet backbone at the cpu preset, on the 7-Scenes redkitchen subset.

A sanity check of the cpu preset's default (a pretrained MobileNetV2 at 60x80): both regressors train on
the real training frames only, with the same seed and the same fixed step budget, and are evaluated on
the test frames. One seed per arm by default, so this is a sanity check, not a claimed improvement
(claims need >= 3 seeds and an interval; `--seeds 0 1 2` runs more).

    nice -n 10 .venv/bin/python -u bench/pretrained.py             # about 5 minutes on 2 cores
    nice -n 10 .venv/bin/python -u bench/pretrained.py --steps 60  # a smoke run

Writes bench/results/pretrained.json (machine, command, rows; headline translation_error_ratio =
pretrained median / random median, and translation_error_reduction = 1 - ratio, from the mean over seeds).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from nerf_common import RESULTS, command_line, machine  # noqa: E402

from lens_core.datasets import load_scene  # noqa: E402
from lens_core.regress import regress_preset, train_regressor  # noqa: E402

SCENE = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen-subset"


def train_one(scene, pretrained: bool, seed: int, steps: int, steps_per_epoch: int, folder: Path) -> dict:
    """One regressor at the cpu preset with `steps` optimiser steps; its row."""
    base = regress_preset("cpu")
    epochs = steps // steps_per_epoch
    config = base.replace(model={"pretrained": pretrained},
                          train={"epochs": epochs, "steps_per_epoch": steps_per_epoch, "seed": seed})
    started = time.perf_counter()
    result = train_regressor(scene, [], config, folder, progress=False)
    errors = result.test_errors
    return {
        "backbone": config.model.backbone, "pretrained": pretrained, "seed": seed,
        "image_size": list(config.model.image_size), "steps": result.history[-1].steps,
        "batch_size": config.train.batch_size, "test_frames": int(errors.translation_m.size),
        "median_translation_m": round(errors.median_translation_m, 4),
        "median_rotation_deg": round(errors.median_rotation_deg, 2),
        "seconds": round(time.perf_counter() - started, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="optimiser steps per regressor (default 300)")
    parser.add_argument("--steps-per-epoch", type=int, default=15)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.steps % args.steps_per_epoch:
        raise SystemExit(f"--steps {args.steps} must be a multiple of --steps-per-epoch {args.steps_per_epoch}")
    torch.set_num_threads(args.threads)
    scene = load_scene(SCENE)
    rows = []
    with TemporaryDirectory() as scratch:
        for seed in args.seeds:
            for pretrained in (True, False):
                row = train_one(scene, pretrained, seed, args.steps, args.steps_per_epoch,
                                Path(scratch) / f"{seed}-{pretrained}")
                rows.append(row)
                print(f"{'pretrained' if pretrained else 'random':>10}  seed {seed}  {row['steps']} steps  "
                      f"{row['median_translation_m']:.3f} m  {row['median_rotation_deg']:.1f} deg  "
                      f"{row['seconds']:.0f} s", flush=True)
    pretrained = float(np.mean([r["median_translation_m"] for r in rows if r["pretrained"]]))
    random = float(np.mean([r["median_translation_m"] for r in rows if not r["pretrained"]]))
    ratio = pretrained / random
    document = {
        "machine": machine(args.threads, None) + " (shared with other jobs; the step budget makes this irrelevant "
                                                 "to the errors, only the seconds)",
        "command": command_line(),
        "scene": "7scenes-redkitchen-subset (144 train, 40 test frames), real frames only",
        "seeds": args.seeds,
        "note": (f"{len(args.seeds)} seed(s) per arm: a sanity check of the cpu preset's default, not a claimed "
                 "improvement (that needs >= 3 seeds and an interval)"),
        "pretrained_median_translation_m": round(pretrained, 4),
        "random_median_translation_m": round(random, 4),
        "translation_error_ratio": round(ratio, 3),
        "translation_error_reduction": round(1 - ratio, 3),
        "rows": rows,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "pretrained.json").write_text(json.dumps(document, indent=2) + "\n")
    print(f"\n| backbone | init | seeds | steps | median m |\n|---|---|---|---|---|\n"
          f"| mobilenet_v2 | ImageNet | {len(args.seeds)} | {args.steps} | {pretrained:.3f} |\n"
          f"| mobilenet_v2 | random | {len(args.seeds)} | {args.steps} | {random:.3f} |\n"
          f"ratio pretrained / random = {ratio:.3f} (reduction {1 - ratio:.1%}); "
          f"wrote {RESULTS / 'pretrained.json'}")


if __name__ == "__main__":
    main()
