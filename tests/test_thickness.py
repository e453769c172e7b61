"""The object thickness estimated from the visible extent (torchocc/thickness.py, docs/bitmask.md):
exact widths on analytic depth buffers, no cut on planes at any slant or across a shallow crease, a
cut at every depth step, and the block-wise evaluation equal to one block."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import analytic_plane

import torchocc
from torchocc import thickness
from torchocc.camera import valid_depth
from torchocc.thickness import EDGE_TOLERANCE, extent_thickness

F = 100.0  # focal length (pixels) of the analytic buffers


def _k(h: int, w: int) -> torch.Tensor:
    return torch.tensor([[F, 0.0, (w - 1) / 2], [0.0, F, (h - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _bar_before_a_wall(h=32, w=40):
    """A wall at z = 5 and a bar at z = 3 over image rows 10..13, across the whole width."""
    z = torch.full((1, 1, h, w), 5.0, dtype=torch.float64)
    z[:, :, 10:14] = 3.0
    return z


def test_a_bar_is_as_thick_as_its_visible_width():
    """On a fronto-parallel bar 4 pixels tall at z = 3 the column run spans rows 10..13: 3 pixel
    spacings of 3/F between its ends plus one pixel's footprint, 4 * 3/F = 0.12 in all; the wall
    above (rows 0..9) 10 * 5/F = 0.5, below (rows 14..31) 18 * 5/F = 0.9. Rows are all one run,
    wider than that. An off-by-one in a run's ends moves a figure by a pixel's 0.03 or 0.05."""
    z = _bar_before_a_wall()
    t = extent_thickness(z, valid_depth(z), _k(32, 40), math.inf)[0, 0]
    assert torch.allclose(t[10:14], torch.full_like(t[10:14], 4 * 3 / F), rtol=0, atol=1e-12)
    assert torch.allclose(t[:10], torch.full_like(t[:10], 10 * 5 / F), rtol=0, atol=1e-12)
    assert torch.allclose(t[14:], torch.full_like(t[14:], 18 * 5 / F), rtol=0, atol=1e-12)
    capped = extent_thickness(z, valid_depth(z), _k(32, 40), 0.3)[0, 0]
    assert torch.equal(capped, t.clamp(max=0.3))


@pytest.mark.parametrize("tilt", [0.0, 50.0, 80.0])
def test_a_plane_at_any_slant_is_one_run(tilt):
    """1/z is affine on screen on a plane, so extrapolation predicts every neighbour and nothing is
    cut: every pixel gets the cap. At 80 degrees neighbours differ in depth by far more than the
    tolerance, which a test of the depth step itself would cut."""
    depth, _, k = analytic_plane(48, 64, 60.0, tilt)
    valid = valid_depth(depth)
    t = extent_thickness(depth, valid, k, 0.3)
    assert bool((t[valid] == 0.3).all()), float(t[valid].min())
    if tilt == 80.0:
        step = (depth[..., 1:, :] / depth[..., :-1, :] - 1).abs()[valid[..., 1:, :] & valid[..., :-1, :]]
        assert float(step.max()) > 2 * EDGE_TOLERANCE  # the case discriminates


def _kinked(jump: float, h=64, w=40):
    """Two planes meeting in a vertical line between columns 19 and 20 (1/z piecewise affine in u,
    slopes +-1% of its value per pixel), with a step of ``jump`` (relative 1/z) at the line."""
    u = torch.arange(w, dtype=torch.float64)
    iz = 0.5 * (1 + 0.01 * (u - 19.5).abs()) * torch.where(u >= 20, 1.0 + jump, 1.0)
    return (1.0 / iz).view(1, 1, 1, w).expand(1, 1, h, w).contiguous()


def test_a_shallow_crease_is_not_cut_and_a_depth_step_is():
    """A crease whose slopes differ by 2% of 1/z per pixel stays one run (the cap everywhere); the
    same crease with a 10% step in 1/z at the line is cut there: the left run spans columns 0..19
    and the right one 20..39, each as wide as the distance between its end columns' points plus a
    pixel (a cut one pixel off moves that by a pixel's 0.02)."""
    k = _k(64, 40)  # tall enough that the column runs are the wider ones
    z = _kinked(0.0)
    assert bool((extent_thickness(z, valid_depth(z), k, 0.3) == 0.3).all())
    z = _kinked(0.1)
    t = extent_thickness(z, valid_depth(z), k, math.inf)[0, 0]
    zl = z[0, 0, 0].tolist()
    x = [(u - 19.5) / F for u in range(40)]

    def run(a: int, b: int, row: int, at: int) -> float:
        """|P(b) - P(a)| on image row ``row``, plus the pixel footprint at column ``at``."""
        y = (row - 31.5) / F
        d = (x[b] * zl[b] - x[a] * zl[a], y * (zl[b] - zl[a]), zl[b] - zl[a])
        return math.sqrt(sum(c * c for c in d)) + zl[at] / F

    for row in (0, 31, 63):
        assert abs(float(t[row, 5]) - run(0, 19, row, 5)) < 1e-12, row
        assert abs(float(t[row, 30]) - run(20, 39, row, 30)) < 1e-12, row


def test_a_pixel_alone_is_one_footprint_thick_and_the_background_none():
    z = torch.zeros(1, 1, 5, 6, dtype=torch.float64)
    z[0, 0, 2, 3] = 2.0
    t = extent_thickness(z, valid_depth(z), _k(5, 6), math.inf)
    assert float(t[0, 0, 2, 3]) == pytest.approx(2.0 / F, abs=1e-15)
    assert float(t.sum()) == pytest.approx(2.0 / F, abs=1e-15)


def test_blocks_batches_and_a_shared_matrix_give_the_same_figures(monkeypatch):
    """The runs are searched in blocks of rows and of columns to bound the memory; a block of a few
    pixels (every block boundary inside the image), and a batch of two frames under one (3,3)
    matrix, give the one-block figures to the bit."""
    z = torch.cat([_bar_before_a_wall(), _kinked(0.1, 32, 40)], dim=0)
    z[1, 0, 5:9, 7:30] = 1.5  # a box in front of the crease
    k = _k(32, 40)
    whole = extent_thickness(z, valid_depth(z), k.expand(2, 3, 3), 0.6)
    monkeypatch.setattr(thickness, "_BLOCK", 7)
    assert torch.equal(extent_thickness(z, valid_depth(z), k, 0.6), whole)
    for i in range(2):
        assert torch.equal(extent_thickness(z[i:i + 1], valid_depth(z[i:i + 1]), k, 0.6), whole[i:i + 1])


@pytest.mark.parametrize("backend", ["torch", "kernel"])
def test_the_thickness_plane_acts_as_the_second_layer_of_an_object_as_thick_as_wide(backend):
    """A bar 4 pixels tall (0.12 wide) at z = 3, 0.2 in front of a wall: the extent model gives the
    bar a thickness of 0.12 and the wall the cap (0.3 at radius 1), which is what a second layer at
    z + 0.12 on the bar and z + 0.3 on the wall states. The two agree but for their interpolation
    at the bar's edges (the plane blends thicknesses, the layer inverse depths): measured max
    difference 0.0023, mean 6.2e-5 (both paths); the constant slab differs from the layer by
    0.029, so the case discriminates. (Both join samples by the slope only: a depth join, which
    only the constant model makes, would close the gap between the bar and the wall.)"""
    from torchocc import _kernel

    if backend == "kernel" and _kernel.unavailable_reason(torch.device("cpu"), torch.float64) is not None:
        pytest.skip("the kernel needs the 'kernel' extra")
    h, w = 48, 40
    z = torch.full((1, 1, h, w), 3.2, dtype=torch.float64)
    z[:, :, 22:26] = 3.0
    n = torch.zeros(1, 3, h, w, dtype=torch.float64)
    n[:, 2] = -1.0
    k = _k(h, w)
    assert torch.allclose(extent_thickness(z, valid_depth(z), k, 0.3), torch.where(z < 3.1, 0.12, 0.3).to(z.dtype), atol=1e-12)
    opts = dict(radius=1.0, slices=8, steps=32, occlusion="bitmask", backend=backend)
    layer = torchocc.gtao(z, n, k, thickness_model="constant", back_depth=z + torch.where(z < 3.1, 0.12, 0.3), **opts).visibility
    extent = torchocc.gtao(z, n, k, **opts).visibility
    const = torchocc.gtao(z, n, k, thickness_model="constant", **opts).visibility
    assert float((extent - layer).abs().max()) <= 0.0035  # 1.5 x 0.0023
    assert float((extent - layer).abs().mean()) <= 9.4e-5  # 1.5 x 6.2e-5
    assert float((const - layer).abs().max()) > 0.02
