"""The LENS pipeline, embedded and in one process (`lens demo`, `lens pipeline`).

Stages, in order: scene -> (NeRF-W -> density volume -> virtual cameras -> renders ->
CoordiNet -> report, as those steps land). Each stage writes under `out/` and returns a
small record; the report lists them.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from lens_core.contact_sheet import contact_sheet, save_png
from lens_core.datasets import Scene, load_scene
from lens_core.datasets.toyworld import make_scene, write_scene


@dataclass(frozen=True)
class DemoConfig:
    """The demo: a toy world run through every pipeline stage on CPU-sized presets."""

    out: Path = Path("demo_output")
    """Folder for every output."""
    world: str = "outdoor"
    """Toy-world preset: "outdoor" (2D plane) or "indoor" (3D)."""
    n_train: int = 60
    """Training frames (the biased video trajectory)."""
    n_test: int = 20
    """Test frames (a different path)."""
    width: int = 160
    """Image width in pixels."""
    height: int = 120
    """Image height in pixels."""
    seed: int = 0
    """Seed for the world and every random step."""
    progress: bool | None = None
    """Progress bars: None shows them on a terminal only."""


@dataclass(frozen=True)
class StageRecord:
    """What one stage did."""

    name: str
    seconds: float
    outputs: dict[str, str] = field(default_factory=dict)
    numbers: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class PipelineReport:
    """All stages of one run."""

    stages: tuple[StageRecord, ...]
    out: Path

    def to_markdown(self) -> str:
        lines = ["# LENS pipeline report", "", "| stage | seconds | figures | outputs |", "|---|---|---|---|"]
        for s in self.stages:
            figures = ", ".join(f"{k} = {v:g}" for k, v in s.numbers.items())
            outputs = ", ".join(f"`{v}`" for v in s.outputs.values())
            lines.append(f"| {s.name} | {s.seconds:.1f} | {figures} | {outputs} |")
        return "\n".join(lines) + "\n"

    def write(self) -> Path:
        (self.out / "report.json").write_text(json.dumps([asdict(s) for s in self.stages], indent=2))
        path = self.out / "report.md"
        path.write_text(self.to_markdown())
        return path


def scene_stage(scene: Scene, out: Path, progress: bool | None) -> tuple[Scene, StageRecord]:
    """Write the scene to disk as nerfstudio json + PNGs, read it back, and draw a preview."""
    start = time.perf_counter()
    folder = out / "scene"
    write_scene(scene, folder, progress=progress)
    loaded = load_scene(folder)
    preview = [loaded.image(int(i)) for i in loaded.indices("train")[:: max(1, len(loaded) // 16)][:8]]
    preview += [loaded.image(int(i)) for i in loaded.indices("test")[:4]]
    sheet = save_png(contact_sheet(preview, columns=4), out / "scene_preview.png")
    summary = loaded.summary()
    record = StageRecord(
        name="scene",
        seconds=time.perf_counter() - start,
        outputs={"scene": str(folder / "transforms.json"), "preview": str(sheet)},
        numbers={"train_frames": summary["splits"].get("train", 0), "test_frames": summary["splits"].get("test", 0)},
    )
    return loaded, record


def run_demo(config: DemoConfig) -> PipelineReport:
    """Run the pipeline on a freshly generated toy world."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    world_scene = make_scene(
        config.world, n_train=config.n_train, n_test=config.n_test, width=config.width, height=config.height,
        seed=config.seed,
    )
    _, scene_record = scene_stage(world_scene, out, config.progress)
    report = PipelineReport(stages=(scene_record,), out=out)
    report.write()
    return report
