"""The bitmask model's object thickness estimated from the depth buffer (docs/bitmask.md, "Thickness
from the visible extent").

A depth buffer holds the front of every object and nothing of its back, so the bitmask model needs a
prior for how far each sample's slab reaches behind it. A constant (``object_thickness``) is wrong
both ways at once: thin slats and posts come out too dark behind them (the slab closes the gap
between them and the wall), and solid walls meeting in a crease too bright (the slab lets light
through the wall). This module gives each pixel the prior that objects are about as thick as they
are wide, where the width is the visible one: along the image row and the image column through the
pixel, the run of pixels that belong to the same surface (no depth edge between them), measured in
world units between the run's two ends, and the smaller of the two runs, plus one pixel's
footprint. The constant stays the cap, so that no slab is thicker than ``object_thickness``.

The depth edge test extrapolates ``1/z`` (affine in screen space on a plane) from the pixels on
either side of a pair of neighbours: a pair is cut when neither extrapolation predicts it within
``EDGE_TOLERANCE`` of its ``1/z``. A plane at any slant is never cut, nor a crease between two
planes unless the slopes differ by much, while a step in depth is.
"""

from __future__ import annotations

import math
from typing import Optional

import torch

from .camera import _ray_axes, batch_intrinsics

__all__ = ["EDGE_TOLERANCE", "extent_thickness", "extent_back_depth"]

# A pair of neighbouring pixels lies on one surface when 1/z extrapolated from either side predicts
# the other pixel within this fraction of its 1/z (tuned on the built-in scenes at 256x192 with
# 0.02, 0.05 and 0.1: docs/bitmask.md).
EDGE_TOLERANCE = 0.05
# pixels per block of the run search (bounds the peak memory at any resolution)
_BLOCK = 1 << 18


def _cuts(iz: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """``(.., n-1, ..)`` along ``dim``: whether pixels ``i`` and ``i+1`` lie on different surfaces
    (or either has none)."""
    n = iz.shape[dim]
    a, b = iz.narrow(dim, 0, n - 1), iz.narrow(dim, 1, n - 1)
    both = valid.narrow(dim, 0, n - 1) & valid.narrow(dim, 1, n - 1)
    d = b - a
    # the step predicted from the pair before (i-1, i) and from the pair after (i+1, i+2); at the
    # image border, or where that pixel has no surface, a flat 1/z
    left, right = torch.zeros_like(d), torch.zeros_like(d)
    if n > 2:
        both_prev = both.narrow(dim, 0, n - 2)
        left.narrow(dim, 1, n - 2).copy_(torch.where(both_prev, d.narrow(dim, 0, n - 2), 0.0))
        right.narrow(dim, 0, n - 2).copy_(torch.where(both.narrow(dim, 1, n - 2), d.narrow(dim, 1, n - 2), 0.0))
    miss = torch.minimum((d - left).abs(), (d - right).abs())
    return ~both | (miss > EDGE_TOLERANCE * torch.maximum(a, b))


def _run_width(z: torch.Tensor, iz: torch.Tensor, valid: torch.Tensor, along: torch.Tensor, across: torch.Tensor,
               dim: int) -> torch.Tensor:
    """World distance between the two ends of each pixel's run along ``dim`` (pixels joined by no
    cut), ``(B,1,H,W)``. ``along``: the rays' coordinate that varies along ``dim`` (per index, shaped to
    broadcast), ``across``: the other one (constant along the run)."""
    n = iz.shape[dim]
    if n == 1:
        return torch.zeros_like(iz)
    cut = _cuts(iz, valid, dim)
    index = torch.arange(n, device=iz.device).view([1] * dim + [n] + [1] * (3 - dim)).expand_as(iz)
    # a run starts at 0 or after a cut, and ends at n - 1 or before one
    starts = torch.zeros_like(valid)
    starts.narrow(dim, 1, n - 1).copy_(cut)
    first = torch.where(starts, index, 0).cummax(dim).values
    ends = torch.zeros_like(valid)
    ends.narrow(dim, 0, n - 1).copy_(cut)
    last = torch.where(ends, index, n - 1).flip(dim).cummin(dim).values.flip(dim)
    del starts, ends, cut, index
    # the two ends' points: (along z, across z, z), the ray's along-coordinate read at each end's index
    z0, z1 = torch.gather(z, dim, first), torch.gather(z, dim, last)
    ray = along.expand_as(z)
    r0, r1 = torch.gather(ray, dim, first), torch.gather(ray, dim, last)
    dz = z1 - z0
    d_along = r1 * z1 - r0 * z0
    d_across = across * dz
    return torch.sqrt(d_along * d_along + d_across * d_across + dz * dz)


@torch.no_grad()
def extent_thickness(depth: torch.Tensor, valid: torch.Tensor, intrinsics: torch.Tensor, cap: float,
                     out: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Each pixel's object thickness (view z, world units), ``(B,1,H,W)``: the smaller world width of
    its surface's visible run along the image row and column, plus one pixel's footprint, at most
    ``cap`` (0 where ``valid`` is false).

    ``depth`` is view z; ``valid`` where it holds a surface; ``intrinsics (3,3)`` or ``(B,3,3)``.
    ``out``: a ``(B,1,H,W)`` tensor (or view) to write into, e.g. a plane of a texture, so that no
    full-size copy is made. The estimate is a prior, not a function of the inputs to
    differentiate, so it carries no gradient. Every intermediate is one block of rows or columns
    (``_BLOCK`` pixels), so the peak memory beyond ``out`` stays small at any resolution.
    """
    b, _, h, w = depth.shape
    k = batch_intrinsics(intrinsics, b).to(device=depth.device, dtype=depth.dtype)
    x, y = _ray_axes(k, h, w)  # (B,1,1,W), (B,1,H,1)
    inv_f = torch.rsqrt(k[:, 0, 0] * k[:, 1, 1]).view(b, 1, 1, 1)
    if out is None:
        out = torch.empty_like(depth)

    def block(rs: slice, cs: slice):
        ok = valid[:, :, rs, cs]
        z = torch.where(ok, depth[:, :, rs, cs], 1.0)
        return z, torch.where(ok, 1.0 / z, 0.0), ok

    # runs along W in blocks of rows, then runs along H in blocks of columns
    step = max(1, _BLOCK // max(w, 1))
    for r0 in range(0, h, step):
        rs = slice(r0, min(h, r0 + step))
        z, iz, ok = block(rs, slice(None))
        out[:, :, rs] = _run_width(z, iz, ok, x, y[:, :, rs], 3)
    step = max(1, _BLOCK // max(h, 1))
    for c0 in range(0, w, step):
        cs = slice(c0, min(w, c0 + step))
        z, iz, ok = block(slice(None), cs)
        width = _run_width(z, iz, ok, y, x[:, :, :, cs], 2)
        # plus one pixel's footprint, at most the cap, and 0 without a surface
        width = torch.minimum(out[:, :, :, cs], width).add_(z * inv_f)
        if math.isfinite(cap):
            width.clamp_(max=cap)
        out[:, :, :, cs] = torch.where(ok, width, 0.0)
    return out


def extent_back_depth(depth: torch.Tensor, valid: torch.Tensor, intrinsics: torch.Tensor, cap: float) -> torch.Tensor:
    """``depth + extent_thickness(...)``: the estimated back of each pixel's object, as a second depth
    layer (0 where there is no surface)."""
    back = depth + extent_thickness(depth, valid, intrinsics, cap)
    return torch.where(valid, back, torch.zeros_like(back))
