"""Import of kwea123/nerf_pl NeRF-W Lightning checkpoints, against a reference forward of the raw weights."""

import argparse
import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from lens_core.cameras import Intrinsics, look_at
from lens_core.nerf.checkpoint import NerfCheckpointError
from lens_core.nerf.nerf_pl import import_nerf_pl
from lens_core.nerf.view_renderer import NerfRenderer

N_VOCAB = 5


def fabricated_state_dict() -> dict[str, torch.Tensor]:
    """Keys and shapes of the PhotoTourism defaults, as listed in the nerf_pl layout notes."""
    g = torch.Generator().manual_seed(0)
    state = {}

    def linear(name, out, inp):
        state[f"{name}.weight"] = torch.randn(out, inp, generator=g) / math.sqrt(inp)
        state[f"{name}.bias"] = torch.randn(out, generator=g) * 0.1

    for model, dir_in in (("nerf_coarse", 283), ("nerf_fine", 331)):
        linear(f"{model}.xyz_encoding_1.0", 256, 63)
        for i in range(2, 9):
            linear(f"{model}.xyz_encoding_{i}.0", 256, 319 if i == 5 else 256)
        linear(f"{model}.static_sigma.0", 1, 256)
        linear(f"{model}.xyz_encoding_final", 256, 256)
        linear(f"{model}.dir_encoding.0", 128, dir_in)
        linear(f"{model}.static_rgb.0", 3, 128)
    linear("nerf_fine.transient_encoding.0", 128, 272)
    for j in (2, 4, 6):
        linear(f"nerf_fine.transient_encoding.{j}", 128, 128)
    linear("nerf_fine.transient_sigma.0", 1, 128)
    linear("nerf_fine.transient_rgb.0", 3, 128)
    linear("nerf_fine.transient_beta.0", 1, 128)
    state["embedding_a.weight"] = torch.randn(N_VOCAB, 48, generator=g)
    state["embedding_t.weight"] = torch.randn(N_VOCAB, 16, generator=g)
    return state


def write_lightning_checkpoint(path, state):
    hparams = argparse.Namespace(N_samples=16, N_importance=8, beta_min=0.05, N_vocab=N_VOCAB, N_a=48, N_tau=16)
    torch.save({"state_dict": state, "epoch": 1, "global_step": 42, "hyper_parameters": hparams}, path)


def reference_embed(x, n):
    """The layout doc's encoding: [x, sin(2^0 x), cos(2^0 x), ..., sin(2^(n-1) x), cos(2^(n-1) x)]."""
    out = [x]
    for k in range(n):
        out += [torch.sin(2.0**k * x), torch.cos(2.0**k * x)]
    return torch.cat(out, dim=-1)


def reference_fine_forward(state, xyz, direction, appearance, transient):
    """nerf_pl's fine NeRF forward written straight from the layout notes."""

    def lin(name, x):
        return x @ state[f"nerf_fine.{name}.weight"].T + state[f"nerf_fine.{name}.bias"]

    ex, ed = reference_embed(xyz, 10), reference_embed(direction, 4)
    h = ex
    for i in range(8):
        if i == 4:
            h = torch.cat([ex, h], dim=-1)
        h = F.relu(lin(f"xyz_encoding_{i + 1}.0", h))
    sigma = F.softplus(lin("static_sigma.0", h))[:, 0]
    final = lin("xyz_encoding_final", h)
    rgb = torch.sigmoid(lin("static_rgb.0", F.relu(lin("dir_encoding.0", torch.cat([final, ed, appearance], -1)))))
    t = torch.cat([final, transient], dim=-1)
    for j in (0, 2, 4, 6):
        t = F.relu(lin(f"transient_encoding.{j}", t))
    return sigma, rgb, F.softplus(lin("transient_sigma.0", t))[:, 0], torch.sigmoid(lin("transient_rgb.0", t)), \
        F.softplus(lin("transient_beta.0", t))[:, 0]


def test_import_matches_reference_forward_and_renders(tmp_path):
    state = fabricated_state_dict()
    path = tmp_path / "epoch=1.ckpt"
    write_lightning_checkpoint(path, state)
    loaded = import_nerf_pl(path, scale_factor=2.0, near=0.5, far=5.0)
    config = loaded.model.config
    assert (config.field.depth, config.field.width, config.field.skips) == (8, 256, (4,))
    assert (config.field.appearance_dim, config.field.transient_dim, config.field.beta_min) == (48, 16, 0.05)
    assert (config.sampling.coarse_samples, config.sampling.fine_samples) == (16, 8)
    assert loaded.model.appearance_ids == tuple(range(N_VOCAB)) and loaded.step == 42 and loaded.source == "nerf_pl"
    assert loaded.bounds.normalization.scale == 0.5  # NeRF = scene / scale_factor

    g = torch.Generator().manual_seed(1)
    xyz = torch.randn(6, 3, generator=g)
    direction = F.normalize(torch.randn(6, 3, generator=g), dim=-1)
    rows = torch.tensor([0, 1, 2, 3, 4, 2])
    a, t = state["embedding_a.weight"][rows], state["embedding_t.weight"][rows]
    expected = reference_fine_forward(state, xyz, direction, a, t)
    with torch.no_grad():
        out = loaded.model.fine(xyz, torch.arange(6), direction, a, t)
    got = (out.density, out.rgb, out.transient.density, out.transient.rgb, out.transient.beta)
    for value, reference in zip(got, expected, strict=True):
        torch.testing.assert_close(value, reference, atol=1e-4, rtol=1e-4)

    camera = Intrinsics.from_fov(4, 3, 60.0)
    view = NerfRenderer(loaded.model, loaded.bounds, device="cpu").render_view(
        look_at(np.array([0.0, -4.0, 1.0]), np.zeros(3)), camera, 3)
    assert view.rgb.shape == (3, 4, 3) and np.all(np.isfinite(view.rgb)) and np.all(np.isfinite(view.depth))


def test_import_names_missing_or_foreign_tensors(tmp_path):
    state = fabricated_state_dict()
    del state["nerf_fine.static_rgb.0.bias"]
    path = tmp_path / "partial.ckpt"
    write_lightning_checkpoint(path, state)
    with pytest.raises(NerfCheckpointError, match=r"partial.ckpt: state_dict lacks 1 tensor.*fine.colour_head.bias"):
        import_nerf_pl(path)
    state = fabricated_state_dict()
    state["nerf_fine.extra_layer.0.weight"] = torch.zeros(1)
    write_lightning_checkpoint(path, state)
    with pytest.raises(NerfCheckpointError, match="unexpected nerf_pl key"):
        import_nerf_pl(path)
    torch.save({"weights": torch.zeros(1)}, path)
    with pytest.raises(NerfCheckpointError, match="no 'state_dict' entry"):
        import_nerf_pl(path)
