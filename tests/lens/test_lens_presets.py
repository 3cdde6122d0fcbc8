"""The paper's presets (DESIGN.md) and parameter overrides."""

import pytest

from lens_core.lens import LensConfigError, lens_preset, parse_override


def test_outdoor_preset_has_the_paper_values():
    config = lens_preset("outdoor")
    volume, cameras = config.volume, config.cameras
    assert (volume.resolution, volume.density_threshold, volume.box_margin) == (128, 20.0, 1.0)
    assert (cameras.max_train_distance, cameras.min_density_distance, cameras.box_margin) == (8.0, 1.0, 1.0)
    assert (cameras.initial_ratio, cameras.ratio_step, cameras.rotation_range_deg) == (1.0, 1.0, 15.0)
    assert (cameras.grid_dimensions, cameras.views_per_image, cameras.density_pruning) == (2, 5.0, True)


def test_indoor_preset_has_the_paper_values():
    config = lens_preset("indoor")
    volume, cameras = config.volume, config.cameras
    assert (volume.resolution, volume.density_threshold, volume.box_margin) == (128, 20.0, 0.2)
    assert (cameras.max_train_distance, cameras.min_density_distance, cameras.box_margin) == (0.5, 0.2, 0.2)
    assert (cameras.rotation_range_deg, cameras.grid_dimensions, cameras.views_per_image) == (20.0, 3, 10.0)


def test_presets_threshold_is_an_opacity_and_an_explicit_t_sigma_switches_to_density():
    # alpha_t = 1 - exp(-20 / m x 7.41 mm) = 0.138, rounded to 0.14 (lens_core.lens.volume).
    assert lens_preset("indoor").volume.opacity_threshold == 0.14
    assert lens_preset("outdoor").volume.opacity_threshold == 0.14
    density = lens_preset("indoor", density_threshold=20.0).volume
    assert density.opacity_threshold is None and density.density_threshold == 20.0
    both = lens_preset("indoor", density_threshold=5.0, opacity_threshold=0.3).volume
    assert both.opacity_threshold == 0.3
    assert parse_override("opacity_threshold=none") == ("opacity_threshold", None)
    assert parse_override("opacity_threshold=0.5") == ("opacity_threshold", 0.5)


def test_overrides_reach_the_right_config():
    config = lens_preset("indoor", resolution=32, box_margin=0.3, density_pruning=False, views_per_image=2.0)
    assert config.volume.resolution == 32
    assert config.volume.box_margin == 0.3 and config.cameras.box_margin == 0.3  # E_max is shared
    assert config.cameras.density_pruning is False and config.cameras.views_per_image == 2.0
    assert config.preset == "indoor"
    with pytest.raises(LensConfigError, match=r"unknown parameter\(s\) \['d_sigma'\]"):
        lens_preset("indoor", d_sigma=1.0)
    with pytest.raises(LensConfigError, match="unknown preset 'beach'"):
        lens_preset("beach")
    with pytest.raises(ValueError, match="max_train_distance: must be > 0"):
        lens_preset("outdoor", max_train_distance=-1.0)


def test_parse_override_types():
    assert parse_override("resolution=64") == ("resolution", 64)
    assert parse_override("min_density_distance = 0.5") == ("min_density_distance", 0.5)
    assert parse_override("density_pruning=false") == ("density_pruning", False)
    with pytest.raises(LensConfigError, match="resolution expects an integer, got 'sixty'"):
        parse_override("resolution=sixty")
    with pytest.raises(LensConfigError, match="expected NAME=VALUE"):
        parse_override("resolution")
    with pytest.raises(LensConfigError, match="unknown parameter 'colour'"):
        parse_override("colour=red")
