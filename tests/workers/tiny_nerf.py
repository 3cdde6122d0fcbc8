"""A NeRF-W small enough to train and render in a test in about a second."""

from __future__ import annotations

import dataclasses


def tiny_nerf_config():
    """A 2x16 NeRF-W with 8 + 8 samples and 2 iterations: a real checkpoint in a second."""
    from lens_core.nerf.config import FieldConfig, NerfConfig, SamplingConfig

    field = FieldConfig(depth=2, width=16, skips=(1,), position_frequencies=4, direction_frequencies=2,
                        colour_width=8, transient_depth=1, transient_width=8, appearance_dim=4, transient_dim=3)
    config = NerfConfig(field=field, sampling=SamplingConfig(coarse_samples=8, fine_samples=8))
    return config.replace(train=dataclasses.replace(config.train, iterations=2, batch_rays=64, checkpoint_every=0,
                                                    eval_views=1, chunk_rays=512))
