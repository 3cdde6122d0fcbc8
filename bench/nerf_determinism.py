"""NeRF-W training under load: the same weights as on a quiet machine, with and without deterministic algorithms.

Trains the fast preset on the demo's world (lens_core.datasets.toyworld indoor, seed 0, 40 train / 20 test views of
80 x 60) for --steps steps at 2 torch threads, on the quiet machine and again beside --load-processes busy processes
(a pure-Python loop each), once with the default `train.deterministic = True` (torch's deterministic algorithms
on a CPU) and once with False (torch's defaults). Reports the sha256 of the trained weights and the training
seconds of each run.
    .venv/bin/python bench/nerf_determinism.py [--steps 80]
Writes bench/results/nerf_determinism.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib

import torch
from nerf_common import busy_processes, command_line, load_average, machine, write_result

from lens_core.datasets.toyworld.world import make_scene
from lens_core.nerf.config import preset
from lens_core.nerf.train import Trainer


def trained_weights(steps: int, deterministic: bool) -> dict:
    """Train once; the sha256 of the state dict's bytes, the seconds and the load average after."""
    scene = make_scene("indoor", n_train=40, n_test=20, width=80, height=60, seed=0)
    config = preset("fast")
    config = config.replace(train=dataclasses.replace(config.train, iterations=steps, deterministic=deterministic))
    trainer = Trainer(scene, config, progress=False)
    result = trainer.fit(final_eval=False)
    digest = hashlib.sha256()
    for _, value in sorted(trainer.model.state_dict().items()):
        digest.update(value.detach().cpu().numpy().tobytes())
    return {"sha256": digest.hexdigest(), "seconds": round(result.seconds, 1), "load_average_after": load_average()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=80, help="NeRF-W steps per run.")
    parser.add_argument("--load-processes", type=int, default=2, help="Busy processes beside the loaded runs.")
    args = parser.parse_args()
    torch.set_num_threads(2)
    runs = {}
    for deterministic in (True, False):
        name = "deterministic" if deterministic else "default_torch"
        runs[name] = {"quiet": trained_weights(args.steps, deterministic)}
        with busy_processes(args.load_processes):
            runs[name]["loaded"] = trained_weights(args.steps, deterministic)
        runs[name]["same_weights"] = runs[name]["quiet"]["sha256"] == runs[name]["loaded"]["sha256"]
        print(f"{name:<14} quiet {runs[name]['quiet']['sha256'][:16]} {runs[name]['quiet']['seconds']:>6} s   "
              f"loaded {runs[name]['loaded']['sha256'][:16]} {runs[name]['loaded']['seconds']:>6} s   "
              f"same: {runs[name]['same_weights']}", flush=True)
    payload = {
        "machine": machine(2, None),
        "command": command_line(),
        "steps": args.steps,
        "load_processes": args.load_processes,
        "runs": runs,
        "quiet_seconds_ratio_deterministic_to_default": round(
            runs["deterministic"]["quiet"]["seconds"] / runs["default_torch"]["quiet"]["seconds"], 3),
        "meets_goal": runs["deterministic"]["same_weights"],
    }
    print(f"quiet time, deterministic / default: {payload['quiet_seconds_ratio_deterministic_to_default']}")
    print(f"-> {write_result('nerf_determinism', payload)}")


if __name__ == "__main__":
    main()
