"""Positional encoding by hand, and the field's layer layout against the nerf_pl listing."""

import math

import torch

from lens_core.nerf.config import FieldConfig
from lens_core.nerf.encoding import FrequencyEncoding
from lens_core.nerf.field import NerfWField, _split_linear


def test_frequency_encoding_values_by_hand():
    # N = 2: [x, sin(x), cos(x), sin(2x), cos(2x)], each block 3 channels, no pi factor.
    x = torch.tensor([[0.5, -1.0, 2.0]])
    out = FrequencyEncoding(2)(x)[0]
    expected = [0.5, -1.0, 2.0]
    for k in (1.0, 2.0):
        expected += [math.sin(k * 0.5), math.sin(-k), math.sin(2 * k)]
        expected += [math.cos(k * 0.5), math.cos(-k), math.cos(2 * k)]
    assert out.shape == (15,)  # 3 + 6 * 2
    torch.testing.assert_close(out, torch.tensor(expected), rtol=0, atol=1e-6)
    # The paper sizes: 10 frequencies -> 63 channels, 4 -> 27 (nerf_pl layout doc).
    assert FrequencyEncoding(10).out_dim == 63 and FrequencyEncoding(4).out_dim == 27


def test_paper_field_shapes_match_nerf_pl_listing():
    fine = NerfWField(FieldConfig(), appearance_dim=48, transient_dim=16)
    coarse = NerfWField(FieldConfig(), appearance_dim=0, transient_dim=0)
    # (out, in) of nn.Linear weights, from the nerf_pl layout listing.
    assert fine.trunk[0].weight.shape == (256, 63)
    assert [layer.weight.shape[1] for layer in fine.trunk] == [63, 256, 256, 256, 319, 256, 256, 256]
    assert fine.density_head.weight.shape == (1, 256)
    assert fine.feature_head.weight.shape == (256, 256)
    assert coarse.colour_hidden.weight.shape == (128, 283)  # 256 + 27
    assert fine.colour_hidden.weight.shape == (128, 331)  # 256 + 27 + 48
    assert [layer.weight.shape for layer in fine.transient_layers] == [(128, 272), (128, 128), (128, 128), (128, 128)]
    assert fine.transient_density_head.weight.shape == (1, 128)
    assert fine.transient_colour_head.weight.shape == (3, 128)
    assert fine.transient_beta_head.weight.shape == (1, 128)
    assert not coarse.has_transient and len(coarse.transient_layers) == 0


def test_split_linear_equals_linear_of_concatenation():
    torch.manual_seed(0)
    layer = torch.nn.Linear(5 + 3, 4)
    per_sample, per_ray = torch.randn(7, 5), torch.randn(2, 3)
    rows = torch.tensor([0, 0, 1, 1, 1, 0, 1])
    direct = layer(torch.cat([per_sample, per_ray[rows]], dim=-1))
    torch.testing.assert_close(_split_linear(layer, per_sample, per_ray, rows), direct)


def test_field_outputs_are_in_range():
    torch.manual_seed(0)
    field = NerfWField(FieldConfig(depth=2, width=16, skips=(1,), colour_width=8, transient_depth=1,
                                   transient_width=8, appearance_dim=4, transient_dim=3), 4, 3)
    dirs = torch.nn.functional.normalize(torch.randn(3, 3), dim=-1)
    out = field(torch.randn(10, 3), torch.randint(0, 3, (10,)), dirs, torch.randn(3, 4), torch.randn(3, 3))
    assert out.density.shape == (10,) and bool((out.density >= 0).all())
    assert out.rgb.shape == (10, 3) and bool(((out.rgb > 0) & (out.rgb < 1)).all())
    assert out.transient is not None and bool((out.transient.beta >= 0).all())
