"""Volume rendering weights, sampling and the NeRF-W loss against values worked out by hand."""

import math

import pytest
import torch

from lens_core.nerf.config import preset
from lens_core.nerf.loss import distortion_loss, nerfw_loss, psnr
from lens_core.nerf.model import RenderOutput
from lens_core.nerf.rendering import composite, nerfw_weights, render_weights, transmittance
from lens_core.nerf.sampling import hierarchical_samples, importance_positions, stratified_samples


def test_render_weights_by_hand():
    # sigma = (1, 2, 0), delta = (0.5, 0.5, 100):
    # alpha = (1 - e^-0.5, 1 - e^-1, 0) = (0.39347, 0.63212, 0); T = (1, e^-0.5, e^-1.5)
    # w = (0.39347, e^-0.5 (1 - e^-1) = 0.38340, 0).
    density = torch.tensor([[1.0, 2.0, 0.0]])
    deltas = torch.tensor([[0.5, 0.5, 100.0]])
    w = render_weights(density, deltas)
    torch.testing.assert_close(w, torch.tensor([[0.393469, 0.383401, 0.0]]), atol=1e-5, rtol=0)
    torch.testing.assert_close(transmittance(1 - torch.exp(-density * deltas))[0, 1:],
                               torch.tensor([math.exp(-0.5), math.exp(-1.5)]), atol=1e-6, rtol=0)
    # Colour red then green: C = (0.39347, 0.38340, 0); depth at t = (1, 1.5, 2): 0.39347 + 1.5 * 0.38340.
    colours = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]])
    torch.testing.assert_close(composite(w, colours), torch.tensor([[0.393469, 0.383401, 0.0]]), atol=1e-5, rtol=0)
    depth = composite(w, torch.tensor([[1.0, 1.5, 2.0]]))
    assert float(depth) == pytest.approx(0.393469 + 1.5 * 0.383401, abs=1e-5)


def test_nerfw_weights_by_hand():
    # Static density 1 at the first sample, transient 2 at the second; delta 0.5 each (NeRF-W eq. 8-9).
    # Combined alpha = (1 - e^-0.5, 1 - e^-1), T = (1, e^-0.5):
    # static w = (1 - e^-0.5, 0) = (0.39347, 0); transient w = (0, e^-0.5 (1 - e^-1)) = (0, 0.38340).
    w = nerfw_weights(torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 2.0]]), torch.tensor([[0.5, 0.5]]))
    torch.testing.assert_close(w.static, torch.tensor([[0.393469, 0.0]]), atol=1e-5, rtol=0)
    torch.testing.assert_close(w.transient, torch.tensor([[0.0, 0.383401]]), atol=1e-5, rtol=0)
    torch.testing.assert_close(w.combined, w.static + w.transient, atol=1e-6, rtol=0)


def test_stratified_samples_even_and_jittered_within_bins():
    near, far = torch.tensor([2.0]), torch.tensor([6.0])
    even = stratified_samples(near, far, 5, perturb=False, last_delta=100.0)
    torch.testing.assert_close(even.t, torch.tensor([[2.0, 3.0, 4.0, 5.0, 6.0]]))
    torch.testing.assert_close(even.deltas, torch.tensor([[1.0, 1.0, 1.0, 1.0, 100.0]]))
    g = torch.Generator().manual_seed(0)
    jittered = stratified_samples(near.expand(100), far.expand(100), 5, perturb=True, last_delta=100.0, generator=g)
    # Bins bounded by the midpoints: [2, 2.5], [2.5, 3.5], [3.5, 4.5], [4.5, 5.5], [5.5, 6].
    lower = torch.tensor([2.0, 2.5, 3.5, 4.5, 5.5])
    upper = torch.tensor([2.5, 3.5, 4.5, 5.5, 6.0])
    assert bool(((jittered.t >= lower) & (jittered.t <= upper)).all())


def test_importance_sampling_follows_the_weights():
    # All weight in the bin [3, 4] of edges (1, 2, 3, 4, 5): every sample lands in [3, 4].
    bins = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0]])
    weights = torch.tensor([[0.0, 0.0, 1.0, 0.0]])
    positions = importance_positions(bins, weights, 16, deterministic=False, generator=torch.Generator().manual_seed(1))
    assert bool(((positions >= 2.99) & (positions <= 4.01)).mean(dtype=torch.float32) > 0.99)
    # Uniform weights with deterministic u = linspace(0, 1, 5): inverse CDF of U[1, 5] -> 1, 2, 3, 4, 5.
    even = importance_positions(bins, torch.ones(1, 4), 5, deterministic=True)
    torch.testing.assert_close(even, torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0]]), atol=1e-3, rtol=0)


def test_hierarchical_samples_are_sorted_union():
    coarse = stratified_samples(torch.tensor([0.0]), torch.tensor([1.0]), 8, perturb=False, last_delta=100.0)
    weights = torch.rand(1, 8, generator=torch.Generator().manual_seed(0))
    fine = hierarchical_samples(coarse, weights, 6, deterministic=True, last_delta=100.0)
    assert fine.t.shape == (1, 14)
    assert bool((fine.t[:, 1:] >= fine.t[:, :-1]).all())
    assert all(bool(torch.isclose(fine.t, v).any()) for v in coarse.t[0])
    assert float(fine.deltas[0, -1]) == 100.0


def test_nerfw_loss_by_hand():
    # One ray, target 0, fine colour 0.2 per channel, coarse 0.1, beta = 0.5, transient densities (1, 3).
    # fine term = 0.04 / (2 * 0.25) = 0.08; coarse = 0.5 * 0.01 = 0.005; log beta = log 0.5 = -0.693147;
    # transient = 0.01 * mean(1, 3) = 0.02. Total = 0.08 + 0.005 - 0.693147 + 0.02 = -0.588147.
    out = RenderOutput(
        rgb=torch.full((1, 3), 0.2), depth=torch.zeros(1), accumulation=torch.zeros(1),
        coarse_rgb=torch.full((1, 3), 0.1), beta=torch.tensor([0.5]), transient_density=torch.tensor([1.0, 3.0]),
    )
    loss = nerfw_loss(out, torch.zeros(1, 3), lambda_u=0.01)
    assert float(loss.fine_colour) == pytest.approx(0.08)
    assert float(loss.coarse_colour) == pytest.approx(0.005)
    assert float(loss.log_beta) == pytest.approx(math.log(0.5))
    assert float(loss.transient_density) == pytest.approx(0.02)
    assert float(loss.total) == pytest.approx(-0.588147, abs=1e-6)
    # Without a transient head: 1/2 MSE only, 0.5 * 0.04 = 0.02 (+ coarse 0.005).
    static = RenderOutput(rgb=out.rgb, depth=out.depth, accumulation=out.accumulation, coarse_rgb=out.coarse_rgb)
    assert float(nerfw_loss(static, torch.zeros(1, 3), 0.01).total) == pytest.approx(0.025)
    assert psnr(0.01) == pytest.approx(20.0)


def test_distortion_loss_by_hand():
    # Ray 1: w = (0.5, 0.5) at s = (0.2, 0.4), delta 0.1: between = 2 * 0.5 * 0.5 * |0.4 - 0.2| = 0.1, within =
    # (0.25 + 0.25) * 0.1 / 3 = 0.016667, so 0.116667. Ray 2: all weight on one sample, w = (0, 1, 0): between 0,
    # within = 1 * 0.1 / 3 = 0.033333 (compact weight costs least). An unevaluated sample (w = 0) changes nothing.
    weights = torch.tensor([[0.5, 0.5, 0.0], [0.0, 1.0, 0.0]])
    s = torch.tensor([[0.2, 0.4, 0.9], [0.2, 0.4, 0.6]])
    deltas = torch.full((2, 3), 0.1)
    torch.testing.assert_close(distortion_loss(weights, s, deltas), torch.tensor([0.116667, 0.033333]),
                               atol=1e-6, rtol=0)
    # In the loss: distances are divided by far = 2, so t = 2 s gives the same s; lambda 0.01 times the mean
    # (0.116667 + 0.033333) / 2 = 0.075 -> 0.00075 added to the total.
    out = RenderOutput(rgb=torch.zeros(2, 3), depth=torch.zeros(2), accumulation=torch.ones(2), weights=weights,
                       t=2 * s, deltas=2 * deltas)
    loss = nerfw_loss(out, torch.zeros(2, 3), 0.01, lambda_distortion=0.01, far=2.0)
    assert float(loss.distortion) == pytest.approx(0.00075, abs=1e-8)
    assert float(loss.total) == pytest.approx(0.00075, abs=1e-8)
    assert nerfw_loss(out, torch.zeros(2, 3), 0.01).distortion is None


@pytest.mark.parametrize(("name", "beta_min", "raised", "at_min", "at_raised"), [
    # One ray, colour error e = 0.05 per channel (13 of 255 levels), no transient density, lambda_u = 0:
    # L(b) = e^2 / (2 b^2) + log b, least at b = e (dL/db = -e^2 / b^3 + 1 / b = 0).
    # paper, beta_min 0.03: L(0.03) = 0.0025 / 0.0018 + ln 0.03 = 1.388889 - 3.506558 = -2.117669;
    #   L(0.08) = 0.0025 / 0.0128 + ln 0.08 = 0.195313 - 2.525729 = -2.330417, lower: raising beta pays.
    ("paper", 0.03, 0.08, -2.117669, -2.330417),
    # fast, beta_min 0.1: L(0.1) = 0.0025 / 0.02 + ln 0.1 = 0.125 - 2.302585 = -2.177585;
    #   L(0.15) = 0.0025 / 0.045 + ln 0.15 = 0.055556 - 1.897120 = -1.841564, higher: the pixel must be fitted.
    ("fast", 0.1, 0.15, -2.177585, -1.841564),
])
def test_beta_min_decides_which_errors_may_be_called_transient(name, beta_min, raised, at_min, at_raised):
    assert preset(name).field.beta_min == beta_min

    def loss(beta: float) -> float:
        out = RenderOutput(rgb=torch.full((1, 3), 0.05), depth=torch.zeros(1), accumulation=torch.ones(1),
                           beta=torch.tensor([beta]), transient_density=torch.zeros(1))
        return float(nerfw_loss(out, torch.zeros(1, 3), lambda_u=0.0).total)

    assert loss(beta_min) == pytest.approx(at_min, abs=1e-5)
    assert loss(raised) == pytest.approx(at_raised, abs=1e-5)
