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
from .options import SILHOUETTE_SLOPE

__all__ = ["EDGE_TOLERANCE", "CREASE_COSINE", "SILHOUETTE_SLOPE", "extent_thickness", "extent_back_depth", "face_thickness"]

# A pair of neighbouring pixels lies on one surface when 1/z extrapolated from either side predicts
# the other pixel within this fraction of its 1/z (tuned on the built-in scenes at 256x192 with
# 0.02, 0.05 and 0.1: docs/bitmask.md).
EDGE_TOLERANCE = 0.05
# thickness_model="faces" (docs/bitmask.md, "Thickness from the faces around it"): neighbouring
# pixels lie on two faces of one object where their normals' cosine is below CREASE_COSINE (60
# degrees apart; a box's edge is 90, a coarse mesh's facets bend by far less), and an object's
# thickness behind a pixel grows from 0 at its silhouette at most SILHOUETTE_SLOPE times as fast as
# the world distance to it. Both tuned on the procedural scenes, the meshes held out
# (scripts/thickness_prior_study.py, docs/results/thickness_prior_study.md).
CREASE_COSINE = 0.5
# (SILHOUETTE_SLOPE is the default of the option silhouette_slope, so it lives in the options table)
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
    first, last = _runs(_cuts(iz, valid, dim), dim)
    return _distance(z, along.expand_as(z), across, first, last, dim)


def _distance(z: torch.Tensor, ray: torch.Tensor, across: torch.Tensor, i: torch.Tensor, j: torch.Tensor,
              dim: int) -> torch.Tensor:
    """World distance between the view-space points of pixels ``i`` and ``j`` (indices along
    ``dim``) of each line: ``(ray z, across z, z)``, with ``ray`` the coordinate that varies along
    ``dim`` (expanded) and ``across`` the one constant along the line."""
    zi, zj = torch.gather(z, dim, i), torch.gather(z, dim, j)
    ri, rj = torch.gather(ray, dim, i), torch.gather(ray, dim, j)
    dz = zj - zi
    d_along = rj * zj - ri * zi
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
    return _estimate(depth, valid, intrinsics, cap, out,
                     lambda z, iz, ok, rs, cs, along, across, inv_f, dim: _run_width(z, iz, ok, along, across, dim))


def _estimate(depth: torch.Tensor, valid: torch.Tensor, intrinsics: torch.Tensor, cap: float, out: Optional[torch.Tensor],
              bound) -> torch.Tensor:
    """The block-wise frame of both estimates: ``bound(z, iz, ok, rs, cs, along, across, inv_f, dim)``
    gives each pixel's width along ``dim`` within the block of rows ``rs`` and columns ``cs`` (its
    inputs: the block's depth with 1 off the surfaces, ``1/z`` with 0, the surface mask, the rays'
    coordinates along and across the lines, ``1/f``); the smaller of the row's and the column's, plus
    one pixel's footprint, at most ``cap`` and 0 without a surface, is written into ``out``."""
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
        out[:, :, rs] = bound(z, iz, ok, rs, slice(None), x, y[:, :, rs], inv_f, 3)
    step = max(1, _BLOCK // max(h, 1))
    for c0 in range(0, w, step):
        cs = slice(c0, min(w, c0 + step))
        z, iz, ok = block(slice(None), cs)
        width = bound(z, iz, ok, slice(None), cs, y, x[:, :, :, cs], inv_f, 2)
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


def _runs(cut: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Each pixel's run along ``dim`` between the cuts ``cut`` (``(.., n-1, ..)``, True between ``i``
    and ``i+1``): the indices of its first and last pixel."""
    n = cut.shape[dim] + 1
    shape = list(cut.shape)
    shape[dim] = n
    index = torch.arange(n, device=cut.device).view([1] * dim + [n] + [1] * (3 - dim)).expand(shape)
    starts = torch.zeros(shape, dtype=torch.bool, device=cut.device)
    starts.narrow(dim, 1, n - 1).copy_(cut)
    first = torch.where(starts, index, 0).cummax(dim).values
    starts.zero_()
    starts.narrow(dim, 0, n - 1).copy_(cut)
    last = torch.where(starts, index, n - 1).flip(dim).cummin(dim).values.flip(dim)
    return first, last


def _face_bounds(z: torch.Tensor, iz: torch.Tensor, valid: torch.Tensor, normal: torch.Tensor, along: torch.Tensor,
                 across: torch.Tensor, inv_f: torch.Tensor, dim: int, crease: float, slope: float) -> torch.Tensor:
    """The smallest of three bounds on each pixel's thickness along ``dim`` (``(B,1,..)``): its
    surface's run width (as :func:`_run_width`), ``slope`` times the world distance to a silhouette
    that ends its run (the object is thin at its own outline), and the width of the face across a
    convex crease at either end of its face's run, over ``|n.v|`` (a plate's rim is as tall as the
    plate is thick, and the view ray crosses that thickness at ``|n.v|``), each less the pixel's own
    footprint, which the caller adds. ``normal`` ``(B,3,..)``: unit view-space normals;
    ``along``/``across``: as for :func:`_run_width`; ``inv_f``: ``1/f`` (a pixel's footprint is ``z/f``)."""
    n = iz.shape[dim]
    if n == 1:  # as _run_width: a line of one pixel has no width
        return torch.zeros_like(iz)
    ray = along.expand_as(z)
    index = torch.arange(n, device=iz.device).view([1] * dim + [n] + [1] * (3 - dim)).expand_as(iz)

    def dist(i, j):
        return _distance(z, ray, across, i, j, dim)

    # 1. the surface's run, as extent_thickness measures it
    cut = _cuts(iz, valid, dim)
    first, last = _runs(cut, dim)
    bound = dist(first, last)
    # 2. its silhouettes: a run end beyond which the next pixel is farther (by more than the cut
    # test's tolerance) or holds no surface; the image's border is none (the object goes on)
    inf = torch.full_like(bound, math.inf)
    if math.isfinite(slope):  # (an infinite slope bounds nothing, and inf * 0 at the outline is NaN)
        for end, beyond, inside in ((first, first - 1, first > 0), (last, last + 1, last < n - 1)):
            other = beyond.clamp(0, n - 1)
            iz_end, iz_other = torch.gather(iz, dim, end), torch.gather(iz, dim, other)
            outline = inside & (~torch.gather(valid, dim, other) | (iz_other < (1.0 - EDGE_TOLERANCE) * iz_end))
            bound = torch.minimum(bound, torch.where(outline, slope * dist(index, end), inf))
    # 3. the faces: runs cut at depth edges and at creases, where the normals turn by more than
    # acos(crease)
    nx, ny, nz = normal[:, 0:1], normal[:, 1:2], normal[:, 2:3]
    turn = (nx.narrow(dim, 0, n - 1) * nx.narrow(dim, 1, n - 1) + ny.narrow(dim, 0, n - 1) * ny.narrow(dim, 1, n - 1)
            + nz.narrow(dim, 0, n - 1) * nz.narrow(dim, 1, n - 1)) < crease
    f_first, f_last = _runs(cut | turn, dim)
    f_width = dist(f_first, f_last)
    # the view ray's cosine to the face: rays (x, y, 1), with x the along-coordinate in rows (dim 3)
    x, y = (ray, across.expand_as(z)) if dim == 3 else (across.expand_as(z), ray)
    cos_view = (nx * x + ny * y + nz).abs() * torch.rsqrt(x * x + y * y + 1.0)
    cos_view.clamp_(min=0.05)
    # a face's end where the next pixel lies on another face of the same surface (a crease, no depth
    # edge) behind this face's tangent plane (convex, seen from the camera)
    for end, beyond, inside, side in ((f_first, f_first - 1, f_first > 0, 0), (f_last, f_last + 1, f_last < n - 1, 1)):
        other = beyond.clamp(0, n - 1)
        edge = torch.gather(cut, dim, (end - 1 + side).clamp(0, n - 2))  # the cut between end and beyond
        ze, zo = torch.gather(z, dim, end), torch.gather(z, dim, other)
        xe, xo = torch.gather(x, dim, end), torch.gather(x, dim, other)
        ye, yo = torch.gather(y, dim, end), torch.gather(y, dim, other)
        ne = [torch.gather(c, dim, end) for c in (nx, ny, nz)]
        behind = (xo * zo - xe * ze) * ne[0] + (yo * zo - ye * ze) * ne[1] + (zo - ze) * ne[2] < 0
        plate = inside & ~edge & behind
        # the rim's visible extent (its run's width plus a pixel's footprint, as extent_thickness
        # counts it) over the cosine, less the footprint that the caller adds to every bound
        rim = (torch.gather(f_width, dim, other) + zo * inv_f) / cos_view - z * inv_f
        bound = torch.minimum(bound, torch.where(plate, rim.clamp_min(0.0), inf))
    return bound


@torch.no_grad()
def face_thickness(depth: torch.Tensor, valid: torch.Tensor, intrinsics: torch.Tensor, normal: torch.Tensor, cap: float,
                   out: Optional[torch.Tensor] = None, crease: float = CREASE_COSINE,
                   slope: float = SILHOUETTE_SLOPE) -> torch.Tensor:
    """Each pixel's object thickness (view z, world units) for ``thickness_model="faces"``,
    ``(B,1,H,W)``: :func:`extent_thickness`'s visible width, bounded also by the faces around the
    pixel (docs/bitmask.md, "Thickness from the faces around it"): near its object's silhouette by
    ``slope`` times the distance to it, and across a convex crease (normals more than
    ``acos(crease)`` apart) by the neighbouring face's width over the view ray's cosine to the
    pixel's face. Plus one pixel's footprint, at most ``cap``, 0 where ``valid`` is false.

    ``normal`` ``(B,3,H,W)``: unit view-space normals facing the camera
    (:func:`torchocc.camera.prepare_normals`). Other arguments as :func:`extent_thickness`; every
    intermediate is one block of rows or columns.
    """
    normal = normal.to(depth.dtype)

    def bound(z, iz, ok, rs, cs, along, across, inv_f, dim):
        return _face_bounds(z, iz, ok, normal[:, :, rs, cs], along, across, inv_f, dim, crease, slope)

    return _estimate(depth, valid, intrinsics, cap, out, bound)
