"""The object thickness estimated from the visible extent (torchocc/thickness.py, docs/bitmask.md):
exact widths on analytic depth buffers, no cut on planes at any slant or across a shallow crease, a
cut at every depth step, and the block-wise evaluation equal to one block; and the faces' bounds
(``thickness_model="faces"``): thin at a silhouette, a plate as thick as its rim, the exact thickness
of a ray-cast board far closer than the extent's."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import analytic_plane, analytic_slab

import torchocc
from torchocc import thickness
from torchocc.camera import prepare_normals, valid_depth
from torchocc.thickness import EDGE_TOLERANCE, SILHOUETTE_SLOPE, extent_thickness, face_thickness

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


def _facing(z: torch.Tensor) -> torch.Tensor:
    """Normals (0, 0, -1): every surface faces the camera (no creases)."""
    n = torch.zeros(z.shape[0], 3, *z.shape[2:], dtype=z.dtype)
    n[:, 2] = -1.0
    return n


def test_faces_are_thin_at_their_silhouette_and_a_wall_behind_is_not():
    """The bar of the extent test (rows 10..13 at z = 3, a wall at z = 5): its column run ends at
    two silhouettes (the wall behind is farther), so its thickness grows from a footprint (0.03) on
    rows 10 and 13 by SILHOUETTE_SLOPE x the distance to the outline, one spacing (0.03) x 8 = 0.24,
    past the run's width 0.09 on rows 11 and 12 (0.09 + 0.03 = 0.12, as the extent gives). The
    wall's runs end where the bar covers it, no outline of the wall's: 0.5 and 0.9 as before, and
    the image border is no outline either. A silhouette test that took the wall's ends (or the
    border) for outlines makes the wall a footprint thick at rows 9 and 14 (0.05)."""
    z = _bar_before_a_wall()
    t = face_thickness(z, valid_depth(z), _k(32, 40), _facing(z), math.inf)[0, 0]
    assert SILHOUETTE_SLOPE * 3 / F > 3 * 3 / F  # the case: the width bounds the middle rows
    assert torch.allclose(t[10], torch.full_like(t[10], 3 / F), rtol=0, atol=1e-12)
    assert torch.allclose(t[13], torch.full_like(t[13], 3 / F), rtol=0, atol=1e-12)
    assert torch.allclose(t[11:13], torch.full_like(t[11:13], 4 * 3 / F), rtol=0, atol=1e-12)
    assert torch.allclose(t[:10], torch.full_like(t[:10], 10 * 5 / F), rtol=0, atol=1e-12)
    assert torch.allclose(t[14:], torch.full_like(t[14:], 18 * 5 / F), rtol=0, atol=1e-12)


@pytest.mark.parametrize("tilt", [0.0, 50.0, 80.0])
def test_faces_of_a_plane_at_any_slant_are_one(tilt):
    """A plane has one normal and no outline inside the image: the cap everywhere, as the extent."""
    depth, normal, k = analytic_plane(48, 64, 60.0, tilt)
    valid = valid_depth(depth)
    t = face_thickness(depth, valid, k, prepare_normals(normal, depth, k), 0.3)
    assert bool((t[valid] == 0.3).all()), float(t[valid].min())


def test_faces_give_a_board_the_thickness_of_its_rim():
    """A 5 cm board above a floor, ray cast exactly (conftest.analytic_slab, 96x128), seen from
    above at an angle: the camera sees its top and its near rim. The true thickness behind each
    board pixel (view z from entry to exit) is 0.092 at the median. The extent gives the top the cap
    (it is as wide as it is long): MAE 0.210 on the board. The faces bound the top by the rim's
    height over the view ray's cosine to the top, and the rim by its silhouette: measured MAE
    0.0141. Limit 1.5x: the rim bound without the cosine measured 0.052, the faces without the
    silhouette bound 0.036 (development runs that edited those lines out)."""
    depth, normal, k, back, _ = analytic_slab(thickness=0.05)
    valid = valid_depth(depth)
    board = back > 0
    true = (back - depth)[board]
    faces = face_thickness(depth, valid, k, prepare_normals(normal, depth, k), 0.3)[board]
    extent = extent_thickness(depth, valid, k, 0.3)[board]
    assert float((faces - true).abs().mean()) <= 0.021  # 1.5 x 0.0141
    assert float((extent - true).abs().mean()) > 0.15  # the case discriminates


def test_faces_in_blocks_give_the_one_block_figures(monkeypatch):
    """As the extent's: blocks of a few pixels and a batch of two frames give the same figures."""
    depth, normal, k, _, _ = analytic_slab(48, 64, thickness=0.05)
    z = torch.cat([depth, _bar_before_a_wall(48, 64)], dim=0)
    n = torch.cat([prepare_normals(normal, depth, k), _facing(depth)], dim=0)
    kk = k.expand(2, 3, 3)
    whole = face_thickness(z, valid_depth(z), kk, n, 0.3)
    monkeypatch.setattr(thickness, "_BLOCK", 7)
    assert torch.equal(face_thickness(z, valid_depth(z), kk, n, 0.3), whole)
    for i in range(2):
        assert torch.equal(face_thickness(z[i:i + 1], valid_depth(z[i:i + 1]), k, n[i:i + 1], 0.3), whole[i:i + 1])


def _crease(convex: bool, h=48, w=40, at=34.5, c=2.0):
    """Two planes at 45 degrees to the view meeting in a vertical line at column ``at``: a ridge
    toward the camera (``convex``, z = c + |x - x0|) or a valley (z = c - |x - x0|), their exact
    normals facing the camera."""
    k = _k(h, w)
    x = ((torch.arange(w, dtype=torch.float64) - k[0, 2]) / F).view(1, 1, 1, w).expand(1, 1, h, w)
    x0 = (at - float(k[0, 2])) / F
    # along each ray (x, y, 1) z: the plane z = c + s (x z - x0 c') meets it where z (1 - s x) = c - s x0 c'
    # with the crease's own point (x0 c', c') on both planes; c' = c
    right = x > x0
    s = torch.where(right, 1.0, -1.0) * (1.0 if convex else -1.0)
    z = (c - s * x0 * c) / (1.0 - s * x)
    n = torch.zeros(1, 3, h, w, dtype=torch.float64)
    n[:, 0], n[:, 2] = s[:, 0] / math.sqrt(2.0), -1.0 / math.sqrt(2.0)
    return z, n, k


def test_a_convex_crease_bounds_the_face_beside_it_and_a_concave_one_does_not():
    """A ridge toward the camera whose right face is 5 pixels wide: the left face is bounded by
    that face's extent over the view ray's cosine to the left face (0.22 next to the crease, under
    the cap 0.3; more toward the image's left, where the view ray grazes the face), as a plate's top
    by its rim. The same faces as a valley (a room's corner) keep the cap:
    the far side of a concave crease says nothing of how thick the near one is. The 1/z test cuts
    neither (the crease is too shallow in 1/z), so the normals alone tell the faces apart."""
    z, n, k = _crease(convex=True)
    assert bool((extent_thickness(z, valid_depth(z), k, 0.3) == 0.3).all())  # no depth cut: the case needs the normals
    ridge = face_thickness(z, valid_depth(z), k, n, 0.3)[0, 0]
    near = ridge[:, 25:35]  # the left face's pixels next to the crease
    assert float(near.max()) < 0.25 and float(near.min()) > 0.1, (float(near.min()), float(near.max()))
    z, n, k = _crease(convex=False)
    valley = face_thickness(z, valid_depth(z), k, n, 0.3)[0, 0]
    assert bool((valley == 0.3).all()), float(valley.min())


def _bar_close_to_a_wall():
    """A bar 4 pixels tall, 0.2 in front of a wall at 3.2, facing the camera: depth, normal, K."""
    h, w = 48, 40
    z = torch.full((1, 1, h, w), 3.2, dtype=torch.float64)
    z[:, :, 22:26] = 3.0
    return z, _facing(z), _k(h, w)


@pytest.mark.parametrize("backend", ["torch", "kernel"])
@pytest.mark.parametrize("sampling", ["bilinear_inv", "nearest"])
def test_gtao_reads_the_faces_thickness_as_the_second_layer_it_states(backend, sampling):
    """The bar 0.2 in front of a wall again, through ``thickness_model="faces"``: its edge rows a
    footprint thick (0.03), its middle rows 0.12, the wall the cap. GTAO reading that estimate (the
    kernel has it written into its texels' fourth lane, the torch path into its surface texture;
    nearest reads take it as a second layer) against GTAO given the second layer z + thickness:
    with nearest reads the same layer, equal; with bilinear reads the plane blends thicknesses at
    the bar's edges where the layer blends inverse depths, measured max 0.0099, mean 6.0e-4 on both
    paths (limits 1.5x). The extent's estimate (0.12 on all four rows) differs from that layer by
    0.056 / 0.040, so the case tells the two estimates apart."""
    from torchocc import _kernel

    if backend == "kernel" and _kernel.unavailable_reason(torch.device("cpu"), torch.float64) is not None:
        pytest.skip("the kernel needs the 'kernel' extra")
    z, n, k = _bar_close_to_a_wall()
    t = face_thickness(z, valid_depth(z), k, n, 0.3)
    expected = torch.full_like(z, 0.3)
    expected[:, :, 22:26] = torch.tensor([0.03, 0.12, 0.12, 0.03], dtype=torch.float64).view(4, 1)
    assert torch.allclose(t, expected, rtol=0, atol=1e-12)
    opts = dict(radius=1.0, slices=8, steps=32, occlusion="bitmask", backend=backend, depth_sampling=sampling)
    layer = torchocc.gtao(z, n, k, thickness_model="constant", back_depth=z + t, **opts).visibility
    faces = torchocc.gtao(z, n, k, thickness_model="faces", **opts).visibility
    extent = torchocc.gtao(z, n, k, **opts).visibility
    if sampling == "nearest":
        assert float((faces - layer).abs().max()) <= 1e-12
    else:
        assert float((faces - layer).abs().max()) <= 0.015  # 1.5 x 0.0099
        assert float((faces - layer).abs().mean()) <= 9e-4  # 1.5 x 6.0e-4
    assert float((extent - layer).abs().max()) > 0.03


@pytest.mark.parametrize("backend", ["torch", "kernel"])
def test_silhouette_slope_inf_leaves_the_bar_its_width_on_both_paths(backend):
    """The same bar with ``silhouette_slope=math.inf`` (the ``high`` preset's): no silhouette bound, so
    all four rows get the bar's visible width, 0.12, as with the extent. GTAO with the option reads
    that (against the second layer z + 0.12 on the bar: measured max 0.0019, mean 6.0e-5 on both
    paths; limits 1.5x), and differs from the default slope's estimate by more than 0.03 (measured
    0.056): the option reaches the texture on both paths."""
    from torchocc import _kernel

    if backend == "kernel" and _kernel.unavailable_reason(torch.device("cpu"), torch.float64) is not None:
        pytest.skip("the kernel needs the 'kernel' extra")
    z, n, k = _bar_close_to_a_wall()
    t = face_thickness(z, valid_depth(z), k, n, 0.3, slope=math.inf)
    expected = torch.full_like(z, 0.3)
    expected[:, :, 22:26] = 0.12
    assert torch.allclose(t, expected, rtol=0, atol=1e-12)
    opts = dict(radius=1.0, slices=8, steps=32, occlusion="bitmask", backend=backend)
    layer = torchocc.gtao(z, n, k, thickness_model="constant", back_depth=z + t, **opts).visibility
    no_bound = torchocc.gtao(z, n, k, thickness_model="faces", silhouette_slope=math.inf, **opts).visibility
    bounded = torchocc.gtao(z, n, k, thickness_model="faces", **opts).visibility
    assert float((no_bound - layer).abs().max()) <= 0.0028
    assert float((no_bound - layer).abs().mean()) <= 9e-5
    assert float((bounded - no_bound).abs().max()) > 0.03
