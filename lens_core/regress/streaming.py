"""Training on a dataset that grows while it trains: the synthetic views arrive in batches (a render farm's finished
chunks) and CoordiNet takes each batch at the next epoch boundary, instead of waiting for the last view.

    result = train_regressor(real, (), config, "out/regress", stream=my_stream)

A `SyntheticStream` says how many synthetic frames are planned, which share of the steps must run on the complete
set, and hands out what landed since it was last asked. The schedule is the batch run's: the same epochs of the
same steps (ceil((real + planned) / batch) per epoch, whatever has landed), the same cosine learning rate, so a
streaming run and a batch run of one job take the same optimiser steps. Three rules keep the result comparable:

- the last `final_share` of the steps runs on the complete set;
- before that, the steps keep pace with the data: an epoch starts only if it ends within the first
  (1 - final_share) of the run scaled by the share of the frames (real + planned synthetic) that exist
  (`streaming_step_budget`), so a fast trainer does not spend its early steps on the real images alone; it waits,
  polling the stream, until more views land;
- while views are missing, the synthetic share of a batch is the requested share times the fraction of the planned
  frames that landed (`streaming_real_probability`), so a handful of early views is not drawn as often as the
  full set will be.

These rules were fixed before any streaming run was measured.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from lens_core.datasets import Scene


@dataclass(frozen=True)
class StreamUpdate:
    """What a stream hands out when asked."""

    scenes: tuple[Scene, ...]
    """Synthetic scenes that landed since the previous poll (their frames all train frames)."""
    complete: bool
    """Every planned view has landed: no more will come."""
    version: int = 0
    """The dataset version the stream is at after these scenes (the farm's chunk-list version), for the record."""


class SyntheticStream(Protocol):
    """A growing synthetic dataset (the farm's render chunks: workers.trainer.streaming.ChunkStream)."""

    planned_frames: int
    """Synthetic frames the complete set will hold (fixes the steps per epoch)."""
    final_share: float
    """Share of the run's steps, in (0, 1], that must run on the complete set (1: wait for it, a batch run)."""

    def poll(self) -> StreamUpdate:
        """The scenes that landed since the last poll, and whether the set is complete."""

    def wait(self) -> None:
        """Block for a while (the stream's poll interval) before the trainer polls again."""


def check_stream(stream: SyntheticStream) -> None:
    """ValueError naming the field of a stream that cannot drive a run."""
    if stream.planned_frames < 0:
        raise ValueError(f"stream.planned_frames: must be >= 0, got {stream.planned_frames}")
    if not 0 < stream.final_share <= 1:
        raise ValueError(f"stream.final_share: must be in (0, 1], got {stream.final_share}")


def streaming_real_probability(requested: float | None, landed: int, planned: int, real: int) -> float:
    """The real share of a batch while `landed` of `planned` synthetic frames exist: 1 with none, else one minus
    the requested synthetic share scaled by landed / planned (with `requested` None, the share of a uniform draw
    over the complete set: real / (real + planned)).

    Worked example: requested 0.5 (half synthetic), 150 of 600 landed -> 1 - 0.5 * 150 / 600 = 0.875."""
    if landed == 0:
        return 1.0
    full = real / (real + planned) if requested is None else requested
    return 1.0 - (1.0 - full) * min(landed / max(planned, 1), 1.0)


def streaming_step_budget(total_steps: int, final_share: float, real: int, landed: int, planned: int) -> float:
    """Steps that may have run while `landed` of `planned` synthetic frames exist (the set incomplete): the first
    (1 - final_share) of the run, scaled by (real + landed) / (real + planned).

    Worked example: 300 steps, final_share 0.25, 60 real frames, 150 of 600 views landed -> 225 * 210 / 660
    = 71.6 steps; with every view landed but the set not yet complete, 225."""
    return (1.0 - final_share) * total_steps * (real + landed) / max(real + planned, 1)
