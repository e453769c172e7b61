"""The GTAO estimator's core: one horizon scan per pixel, slice and side, and its two reductions.

The scan is written as plain tensor functions over ``(B, S, 2, R, W)`` samples (batch, slices,
the two sides of a slice, a chunk of image rows, the image width), one step at a time, in the order of the
paper's Algorithm 1 (docs/gtao.md walks through each step next to its derivation):

1. :func:`slice_frame`: per pixel and slice, the slice plane, its screen direction, the projected
   normal's angle ``gamma`` and the per-pixel constants of the sample geometry.
2. :func:`sample_distance` and :func:`read_texture`: where the samples of each side lie on screen
   and the inverse depth each one reads (bilinear in ``1/z`` by default).
3. :func:`sample_cosines`: the cosine of the angle between ``V`` and ``S - P`` from homogeneous
   points, and the sample's distance falloff weight.
4. One reduction over the steps per side: :func:`reduce_horizon` (the paper's running maximum),
   :func:`reduce_horizon_thickness` (the paper's §4.3 heuristic, sequential over the steps) or
   :func:`reduce_bitmask` (the visibility bitmask: each sample is a slab that occludes only the
   sectors between its front and its back; docs/bitmask.md).
5. :func:`integrate_horizon` / :func:`integrate_bitmask`: the cosine-weighted slice integral, as
   occlusion subtracted from the open slice's exact value, and the bent normal.

One arithmetic path serves eager mode, ``torch.compile`` and autograd. The texture reads are the one
place where the two modes differ in how, not in what: eager mode reads with ``grid_sample`` (one
vectorised kernel), and under ``torch.compile`` the same positions, unnormalised exactly as
``grid_sample`` does, are read by four flat-index gathers, so inductor fuses "position -> read ->
cosine -> reduction" of all the steps of a chunk into one loop with no per-sample intermediate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, NamedTuple, Optional

import torch

from ._blocks import in_row_blocks
from .camera import pixel_rays

__all__ = ["ScanOptions", "Texture", "build_texture", "run_chunk", "chunk_frame", "scan_chunk", "sector_directions"]


@dataclass(frozen=True)
class ScanOptions:
    """The estimator's settings as the scan uses them (validated by :func:`torchocc.gtao`).

    ``radius`` is the search radius (the AO radius times ``radius_scale``); ``step_count`` the
    samples per side (``steps`` or, for ``steps="all"``, one per pixel to the image corner).
    """

    slices: int
    step_count: int
    all_steps: bool
    radius: float
    falloff: float
    falloff_shape: str
    thickness: float
    weighting: str
    max_radius_px: float
    depth_sampling: str
    step_power: float
    occlusion: str
    object_thickness: float
    sectors: int
    bent_normals: bool
    clamp: bool
    flat_reads: bool  # flat-index gathers (compiled) instead of grid_sample (eager)
    slices_out: bool = False  # also return each slice's visibility (:func:`slice_record`)
    transfer: int = 0  # the kernel also integrates the SH transfer of bands 0..transfer (2 or 3; torchocc/_transfer.py; kernel only)
    off_screen: str = "extend"  # beyond the image's border: "extend" its surfaces as planes, or "empty" (onto_image)


class Texture(NamedTuple):
    """A depth layer as the scan reads it, framed by one texel on every side: ``image (B,1,H+2,W+2)``,
    what the estimator interpolates (``1/z``, or ``z``), and optionally ``surface (B,3|4,H+2,W+2)``,
    read at the nearest texel: ``1/z``, its screen gradient and, as a fourth plane where the
    thickness is estimated per pixel, each texel's object thickness (see :func:`build_texture`)."""

    image: torch.Tensor
    height: int  # H + 2
    width: int  # W + 2
    surface: Optional[torch.Tensor] = None
    far_below: Optional[torch.Tensor] = None  # (B,1,1,1): the image's value off the surfaces
    # off_screen="extend": (B, 2H + 2W) outward 1/z slopes of the border texels (border_slopes)
    border: Optional[torch.Tensor] = None


def build_texture(z: torch.Tensor, valid: torch.Tensor, mode: str, surface: bool = False,
                  thickness: Optional[Callable[[torch.Tensor], object]] = None, for_kernel: bool = False,
                  texels: Optional[torch.Tensor] = None, off_screen: str = "empty") -> Texture:
    """The buffer the horizon search samples: ``1/z`` (``bilinear_inv``, ``nearest``) or ``z``
    (``bilinear``), inside a one-texel frame.

    Background texels and the frame hold a large negative value (``-1e8`` times the largest valid
    value): a bilinear read in a quad with a background corner of non-negligible weight comes out
    negative, so "the quad holds a surface" needs no separate test, and reads that reach the frame
    never hit. A quad corner of exactly zero weight is not read, so a sample on the edge of a
    surface next to the background counts.

    ``surface``: also the bitmask's surface texture, ``1/z`` and its screen gradient (``d/du``,
    ``d/dv`` per pixel; the one-sided difference of smaller magnitude, so that it is the gradient of
    the texel's own surface on one side of a depth edge, never across it; 0 where the texel has no
    surface neighbour). On a plane ``1/z`` is affine in screen space, so the nearest texel and its
    gradient predict a bilinear read exactly, and a read that mixes two surfaces does not match.
    ``thickness``: with ``surface``, a function that writes the fourth plane, each texel's object
    thickness (view z; :func:`torchocc.thickness.extent_thickness`), into the ``(B,1,H,W)`` view it
    is given (no full-size copy); the samples read it where they read their surface.
    ``texels``: with ``surface`` and ``for_kernel``, those planes already built, texel by texel
    ``(B,H+2,W+2,4)`` (:func:`torchocc._kernel_texture.surface_texels`; its fourth lane is the
    thickness where ``thickness`` is given, else unused), instead of the tensor ops below.
    ``off_screen="extend"``: the reads never leave the image (:func:`onto_image`), and the frame holds
    a copy of the texel beside it instead, so that a read at the border that float rounding moves a
    hair beyond it still reads the border (a frame of ``far_below`` would weigh in at any weight).
    ``for_kernel``: the layout the kernel reads, with no copy (docs/kernel.md, "Memory"). The surface
    planes are a view of one ``(B,H+2,W+2,4)`` buffer, texel by texel (133 MB at 3840x2160). And with
    ``surface`` in ``bilinear_inv``, where the kernel reads ``1/z`` from the surface texels (their
    first plane, with ``far_below`` where it holds no surface), ``image`` is ``None``.

    Every full-size temporary is one plane at most (docs/kernel.md, "Memory").
    """
    b, _, h, w = z.shape
    value = None
    if surface and texels is not None and for_kernel and mode == "plane":
        # the kernel's plane reads never read far_below (a texel with no surface is a miss), and a
        # pass over the depth here costs a full-size torch op between two kernels (docs/kernel.md,
        # "Two thread pools on one machine")
        planes = texels.permute(0, 3, 1, 2)[:, :3 if thickness is None else 4]
        return Texture(None, h + 2, w + 2, planes, None)
    if surface and texels is not None and for_kernel and mode == "bilinear_inv":
        # the kernel reads 1/z from the texels: only the largest value is needed here, and a full-size
        # 1/z beside the texels would raise the call's peak by two planes (docs/kernel.md, "Memory").
        # 1/z rounds monotonically, so the largest 1/z is 1/(the smallest z), to the bit.
        nearest = torch.full((b,), math.inf, dtype=z.dtype, device=z.device)
        step = max(1, _GRADIENT_BLOCK // max(w * b, 1))
        for r0 in range(0, h, step):
            rows = slice(r0, min(h, r0 + step))
            block = torch.where(valid[:, :, rows], z[:, :, rows], math.inf).detach()
            nearest = torch.minimum(nearest, block.amin(dim=(1, 2, 3)))
        largest = torch.reciprocal(nearest).view(b, 1, 1, 1).clamp_min(1e-30)
    else:
        z_safe = torch.where(valid, z, 1.0)
        value = torch.reciprocal(z_safe) if mode != "bilinear" else z_safe
        del z_safe
        value = torch.where(valid, value, 0.0)
        largest = value.detach().amax(dim=(1, 2, 3), keepdim=True).clamp_min(1.0 if mode == "bilinear" else 1e-30)
    far_below = (-1e8 * largest).clamp_min(-torch.finfo(z.dtype).max / 64)
    framed = None
    if not (for_kernel and surface and mode in ("bilinear_inv", "plane")):
        framed = far_below.expand(b, 1, h + 2, w + 2).contiguous()
        framed[:, :, 1:-1, 1:-1] = torch.where(valid, value, far_below)
        if off_screen == "extend":
            framed[:, :, 0], framed[:, :, -1] = framed[:, :, 1], framed[:, :, -2]
            framed[:, :, :, 0], framed[:, :, :, -1] = framed[:, :, :, 1], framed[:, :, :, -2]
    planes = None
    if surface and texels is not None:
        planes = texels.permute(0, 3, 1, 2)[:, :3 if thickness is None else 4]
    elif surface:
        count = 3 if thickness is None else 4
        if for_kernel:
            planes = value.new_zeros(b, h + 2, w + 2, 4).permute(0, 3, 1, 2)[:, :count]
        else:
            planes = value.new_zeros(b, count, h + 2, w + 2)
        if mode == "bilinear":
            value = torch.where(valid, torch.reciprocal(torch.where(valid, z, 1.0)), 0.0)
        planes[:, 0:1, 1:-1, 1:-1] = value
        del value
        iz = planes[:, 0:1, 1:-1, 1:-1]
        if thickness is not None:
            thickness(planes[:, 3:4, 1:-1, 1:-1])
        _surface_gradient(iz, valid, 3, out=planes[:, 1:2, 1:-1, 1:-1])
        _surface_gradient(iz, valid, 2, out=planes[:, 2:3, 1:-1, 1:-1])
        fill_lone_gradients(iz, valid, planes[:, 1:2, 1:-1, 1:-1], planes[:, 2:3, 1:-1, 1:-1])
    return Texture(framed, h + 2, w + 2, planes, far_below)


def border_slopes(z: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per border texel, the one-sided difference of ``1/z`` to the texel inside it, taken outward
    (``iz[border] - iz[inside]``, per pixel), 0 where either is not a surface: ``(B, 2H + 2W)``, the
    left column's rows, the right column's, the top row's columns, the bottom row's. What a sample
    beyond that border continues the border's surface by where there is no surface texture
    (:func:`continue_beyond`); the same difference the surface texture's gradient holds at a border
    texel. Reads the two outermost rows and columns only."""
    b, _, h, w = z.shape
    z, valid = z[:, 0], valid[:, 0]

    def outward(edge, inner):
        both = valid[edge] & valid[inner]
        one = torch.ones_like(z[edge])
        return torch.where(both, 1.0 / torch.where(both, z[edge], one) - 1.0 / torch.where(both, z[inner], one), 0.0)

    rows, cols = (slice(None), slice(None)), (slice(None),)
    left = outward(rows + (0,), rows + (1,)) if w > 1 else z.new_zeros(b, h)
    right = outward(rows + (-1,), rows + (-2,)) if w > 1 else z.new_zeros(b, h)
    top = outward(cols + (0,), cols + (1,)) if h > 1 else z.new_zeros(b, w)
    bottom = outward(cols + (-1,), cols + (-2,)) if h > 1 else z.new_zeros(b, w)
    return torch.cat([left, right, top, bottom], dim=1).contiguous()


def _surface_gradient(iz: torch.Tensor, valid: torch.Tensor, dim: int, out: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Per-pixel derivative of ``iz`` along image dimension ``dim`` (3: u, 2: v): the two one-sided
    differences to surface neighbours, weighted by the eighth power of the other's magnitude, so
    that the smaller one wins (beside a depth edge, the difference across it weighs ``(small /
    large)^8`` of the other: nothing) while the choice stays continuous in the depth (where both are
    alike, as on a plane, they average; a hard choice of the smaller one flips between them at a
    tie). A side without a surface neighbour has no weight; 0 where neither side has one.

    Written into ``out`` (a ``(B,1,H,W)`` tensor or view; a new one if ``None``) in blocks of rows,
    each with the row above and below it, so that the temporaries stay small at any size."""
    h, w = iz.shape[2], iz.shape[3]
    context = 1 if dim == 2 else 0  # along v, the rows above and below; along u, rows are independent
    return in_row_blocks(lambda a, e: _gradient_block(iz[:, :, a:e], valid[:, :, a:e], dim), h,
                         _GRADIENT_BLOCK // max(w * iz.shape[0], 1), context, context, out=out, like=iz)


# rows of this many pixels per block of _surface_gradient
_GRADIENT_BLOCK = 1 << 18


def one_sided_differences(iz: torch.Tensor, valid: torch.Tensor, dim: int):
    """Per pixel along image dimension ``dim`` (3: u, 2: v; ``dim`` at least 2 long): the differences
    of ``iz`` to the next and from the previous pixel, ``ahead = iz[i+1] - iz[i]`` and ``behind =
    iz[i] - iz[i-1]``, each 0 where the pair is not two surface pixels, and whether it is
    (``ok_ahead``, ``ok_behind``). The surface gradient here and the temporal stage's slope
    (torchocc.temporal._slope) combine them their own ways."""
    n = iz.shape[dim]
    fwd = iz.narrow(dim, 1, n - 1) - iz.narrow(dim, 0, n - 1)
    ok = valid.narrow(dim, 1, n - 1) & valid.narrow(dim, 0, n - 1)
    fwd.masked_fill_(~ok, 0.0)
    pad_shape = list(iz.shape)
    pad_shape[dim] = 1
    zero = torch.zeros(pad_shape, dtype=iz.dtype, device=iz.device)
    no = torch.zeros(pad_shape, dtype=torch.bool, device=iz.device)
    ahead, behind = torch.cat([fwd, zero], dim=dim), torch.cat([zero, fwd], dim=dim)
    return ahead, behind, torch.cat([ok, no], dim=dim), torch.cat([no, ok], dim=dim)


def _side_weights(ahead: torch.Tensor, behind: torch.Tensor, ok_ahead: torch.Tensor, ok_behind: torch.Tensor):
    """The weights of the two one-sided differences (:func:`_surface_gradient`): each the eighth
    power of the other's magnitude over the larger, a side alone 1, a side that is not ``ok`` 0;
    and their sum (1 where both sides are ``ok`` and of zero size: a flat plane along this axis; 1
    where neither is, which the callers mask)."""
    scale = torch.maximum(ahead.abs(), behind.abs())
    scale.masked_fill_(scale == 0, 1.0)  # (it is >= 0)
    wa = behind.div(scale).pow_(8).masked_fill_(~ok_ahead, 0.0)  # the weight of ahead: behind's size
    wb = ahead.div(scale).pow_(8).masked_fill_(~ok_behind, 0.0)
    del scale
    wa.masked_fill_(ok_ahead & ~ok_behind, 1.0)
    wb.masked_fill_(ok_behind & ~ok_ahead, 1.0)
    total = wa + wb
    # 1 also where neither side is ok: the callers mask those pixels out, and a 0/0 there, though
    # masked, made the gradient NaN
    total.masked_fill_(total == 0, 1.0)
    return wa, wb, total


def _gradient_block(iz: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """:func:`_surface_gradient` of a whole (block of the) image at once."""
    if iz.shape[dim] < 2:
        return torch.zeros_like(iz)
    ahead, behind, ok_ahead, ok_behind = one_sided_differences(iz, valid, dim)
    wa, wb, total = _side_weights(ahead, behind, ok_ahead, ok_behind)
    return wa.mul_(ahead).add_(wb.mul_(behind)).div_(total).masked_fill_(~(ok_ahead | ok_behind), 0.0)


def _shifted(x: torch.Tensor, dim: int, k: int, fill) -> torch.Tensor:
    """``x[i + k]`` along ``dim`` (``k`` = +-1), ``fill`` beyond the ends."""
    n = x.shape[dim]
    pad_shape = list(x.shape)
    pad_shape[dim] = 1
    pad = torch.full(pad_shape, fill, dtype=x.dtype, device=x.device)
    if k > 0:
        return torch.cat([x.narrow(dim, 1, n - 1), pad], dim=dim)
    return torch.cat([pad, x.narrow(dim, 0, n - 1)], dim=dim)


def _fill_block(iz: torch.Tensor, valid: torch.Tensor, grad: torch.Tensor, dim: int) -> torch.Tensor:
    """:func:`fill_lone_gradients` along image dimension ``dim`` of a whole (block of the) image."""
    across = 5 - dim  # (2 <-> 3)
    if iz.shape[dim] < 2 or iz.shape[across] < 2:
        return grad
    known = valid & (_shifted(valid, dim, 1, False) | _shifted(valid, dim, -1, False))
    ahead, behind, ok_ahead, ok_behind = one_sided_differences(iz, valid, across)
    ok_ahead = ok_ahead & _shifted(known, across, 1, False)  # (a neighbour that has the gradient)
    ok_behind = ok_behind & _shifted(known, across, -1, False)
    wa, wb, total = _side_weights(ahead, behind, ok_ahead, ok_behind)
    del ahead, behind
    fill = wa.mul_(_shifted(grad, across, 1, 0.0)).add_(wb.mul_(_shifted(grad, across, -1, 0.0))).div_(total)
    return torch.where(valid & ~known & (ok_ahead | ok_behind), fill, grad)


def fill_lone_gradients(iz: torch.Tensor, valid: torch.Tensor, d_u: torch.Tensor, d_v: torch.Tensor) -> None:
    """A surface pixel with no surface neighbour along ``u`` (or ``v``) has no difference to take its
    gradient along that axis from; it takes, in place, the gradient along it of its neighbours across
    it that have one, weighted as :func:`_surface_gradient` weighs two sides (the neighbour of its own
    surface wins). Exact on a plane, whose gradient is the same at every pixel: where a plane's
    last texel before the frame or the background (its vanishing line at an image corner) would
    otherwise read as flat, a plane read continuing it (``depth_sampling="plane"``) would rise
    above the plane and occlude it. A pixel whose neighbours across have none either (a wire one
    pixel wide) keeps 0. In blocks of rows, each with the rows above and below it; the neighbours
    read keep their values, so the blocks may write in place."""
    h, w = iz.shape[2], iz.shape[3]
    rows = max(1, _GRADIENT_BLOCK // max(w * iz.shape[0], 1))
    for grad, dim in ((d_u, 3), (d_v, 2)):
        for r0 in range(0, h, rows):
            r1 = min(h, r0 + rows)
            a, e = max(0, r0 - 1), min(h, r1 + 1)
            block = _fill_block(iz[:, :, a:e], valid[:, :, a:e], grad[:, :, a:e], dim)
            grad[:, :, r0:r1] = block[:, :, r0 - a:r1 - a]


# A bilinear read mixes two surfaces (a quad across a depth edge) where its 1/z is off the nearest
# texel's plane by more than this fraction (docs/bitmask.md, "Surfaces and depth edges"); and
# consecutive samples lie on one surface where the surface's slope predicts the next one's 1/z to
# within this fraction (docs/bitmask.md, "Joining samples of one surface").
BLEND_LIMIT = 0.03
SURFACE_LIMIT = 0.02
# Continuous decisions (docs/bitmask.md, "Stability"): two fronts join by depth with a weight that
# falls from 1 to 0 as their depth step goes from (1 - JOIN_RAMP) to (1 + JOIN_RAMP) thicknesses.
# Without the surface texture (nearest reads), a slab's footprint widens its front at constant depth,
# fully once its back lies REACH_RAMP sectors' worth of cosine above the tangent plane and not at all
# where it reaches it (at constant depth a plane's own samples would occlude it), so that a slab
# crossing either threshold moves the occlusion by a fraction of a sector.
JOIN_RAMP = 0.25
REACH_RAMP = 2.0
# With the surface texture the front is widened along the surface's own slope of 1/z instead
# (docs/bitmask.md, "A slab's footprint"); the continued 1/z stays within these factors of the
# sample's (the footprint's end is moved in along the surface where it would not), so that a plane
# seen nearly edge-on is not continued to infinity.
WIDEN_LIMIT = (0.5, 2.0)
# A slab whose back comes within REACH_MARGIN sectors' worth of cosine of the tangent plane reaches
# it (becomes a horizon). Objects resting on a surface end their slabs exactly at its tangent plane,
# a tie in the scene that a threshold at the plane itself would leave to float rounding
# (docs/bitmask.md, "Stability"); the margin occludes at most 1/20 of a sector more.
REACH_MARGIN = 0.05


class SliceFrame(NamedTuple):
    """Per pixel and slice quantities of a chunk of rows. Shapes: ``(B,S,2,R,W)`` per side,
    ``(B,S,1,R,W)`` shared by both sides, ``(B,1,1,R,W)`` per pixel.

    A sample at screen distance ``t`` (pixels) along side ``±w`` has the pixel ray ``r + t e``
    (``e = ±(w_u/fx, w_v/fy, 0)``); with ``iz`` its inverse depth, ``iz (S - P) = (1 - iz z) r + t e``,
    so ``iz (S-P)·V = iz |P| - |r| + t slope`` and ``iz² |S-P|² = (iz (S-P)·V)² + t² across2``.
    """

    grid_x: torch.Tensor  # (B,S,2,R,W) screen step of each side in grid_sample units per pixel of t
    grid_y: torch.Tensor
    reach: torch.Tensor  # (B,S,1|2,R,W) screen distance of the search radius, pixels
    slope: torch.Tensor  # (B,S,2,R,W) -(e·r)/|r| of each side
    across2: torch.Tensor  # (B,S,1,R,W) |e × r|² / |r|²
    low: torch.Tensor  # (B,S,2,R,W) cosine of the hemisphere's edge (tangent plane) on each side
    neg_ray_len: torch.Tensor  # (B,1,1,R,W) -|r|
    point_len: torch.Tensor  # (B,1,1,R,W) |P|
    n_len: torch.Tensor  # (B,S,R,W) length of the normal projected into the slice
    gamma: torch.Tensor  # (B,S,R,W) its signed angle from V
    sin_g: torch.Tensor
    cos_g: torch.Tensor
    tangent: Optional[torch.Tensor]  # (B,S,3,R,W) slice tangent t (bent normals only)
    view: torch.Tensor  # (B,3,R,W) V
    measure_sin2: Optional[torch.Tensor]  # (B,S,2,R,W) the factors of side_measure (bitmask only)
    measure_arc: Optional[torch.Tensor]
    rays: torch.Tensor  # (B,3,R,W) pixel rays, unit z


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(dim=1, keepdim=True)


def _normalize(x: torch.Tensor, tiny: float) -> torch.Tensor:
    return x * torch.rsqrt(_dot(x, x) + tiny)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    ax, ay, az = a[:, 0:1], a[:, 1:2], a[:, 2:3]
    bx, by, bz = b[:, 0:1], b[:, 1:2], b[:, 2:3]
    return torch.cat([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=1)


def _tiny(dtype: torch.dtype) -> float:
    # Floor for norms and divisions: invisible in the result, and its square stays finite in gradients.
    return 1e-24 if dtype == torch.float64 else 1e-12


def slice_frame(z, normal, rays, fx, fy, dir_noise, r0: int, height: int, opts: ScanOptions) -> SliceFrame:
    """Slice geometry of rows ``r0..r0+R`` for all slices at once (Algorithm 1, lines 5-11).

    ``z (B,1,R,W)`` (background replaced by 1), ``normal (B,3,R,W)`` unit and facing the camera,
    ``rays (B,3,R,W)``, ``fx, fy (B,1,1,1)``, ``dir_noise`` the slice rotation in turns of pi.
    """
    b, _, rows, w = z.shape
    dtype, device = z.dtype, z.device
    tiny = _tiny(dtype)
    slices = opts.slices
    rx, ry = rays[:, 0:1], rays[:, 1:2]
    ray_len = torch.sqrt(rx * rx + ry * ry + 1.0)
    view = -rays / ray_len  # V: independent of the depth
    vx, vy, vz = view[:, 0:1], view[:, 1:2], view[:, 2:3]

    # Azimuth frame around V aligned with the normal: e_x is N made perpendicular to V (blended with
    # the screen x axis where N ~ V), e_y = e_x × V. Slices sit at psi = pi (k + noise) / S; with the
    # default noise 1/2 the quadrature brackets the kink of the integrand at psi = pi/2 (the slice
    # perpendicular to the normal) symmetrically instead of sampling it (docs/gtao.md, "Azimuth").
    screen_x = torch.cat([1.0 - vx * vx, -vx * vy, -vx * vz], dim=1)
    e_x = _normalize(normal - view * _dot(normal, view) + 1e-3 * _normalize(screen_x, tiny), tiny)
    e_y = _cross(e_x, view)
    slice_index = torch.arange(slices, dtype=dtype, device=device).view(1, slices, 1, 1)
    psi = math.pi * (slice_index + dir_noise) / slices  # (B|1,S,R|1,W|1)
    cos_psi, sin_psi = torch.cos(psi), torch.sin(psi)
    t_x = cos_psi * e_x[:, 0:1] + sin_psi * e_y[:, 0:1]  # slice tangent t ⟂ V, (B,S,R,W)
    t_y = cos_psi * e_x[:, 1:2] + sin_psi * e_y[:, 1:2]
    t_z = cos_psi * e_x[:, 2:3] + sin_psi * e_y[:, 2:3]

    # The image-plane direction d spanning the slice plane with V: d = t - (t_z / V_z) V; on screen
    # it moves by (fx d_x, fy d_y) pixels, normalised to the unit screen direction w of the + side.
    ratio = t_z / vz
    d_x, d_y = t_x - ratio * vx, t_y - ratio * vy
    su, sv = fx * d_x, fy * d_y
    screen_len = torch.sqrt(su * su + sv * sv + tiny)
    w_u, w_v = su / screen_len, sv / screen_len

    # The normal projected into the slice: components (N·V, N·t) in the (V, t) basis.
    x_g = _dot(normal, view)
    y_g = t_x * normal[:, 0:1] + t_y * normal[:, 1:2] + t_z * normal[:, 2:3]
    n_len = torch.sqrt(x_g * x_g + y_g * y_g + tiny)
    gamma = torch.atan2(y_g, torch.where((x_g.abs() + y_g.abs()) > 0, x_g, torch.ones_like(x_g)))
    sin_g, cos_g = y_g / n_len, x_g / n_len

    side = torch.tensor([1.0, -1.0], dtype=dtype, device=device).view(1, 1, 2, 1, 1)
    e_u, e_v = w_u / fx, w_v / fy
    along = (e_u * rx + e_v * ry) / ray_len  # (e·r)/|r| of the + side
    across2 = (e_u * e_u + e_v * e_v + (e_u * ry - e_v * rx) ** 2) / (ray_len * ray_len)
    d_len = torch.sqrt(d_x * d_x + d_y * d_y + tiny)
    # a world displacement of length l along d at depth z spans l |(fx d_x, fy d_y)| / (|d| z) pixels
    unit_px = screen_len / (d_len * z)
    if math.isinf(opts.radius):
        u = torch.arange(w, dtype=dtype, device=device).view(1, 1, 1, w)
        v = torch.arange(r0, r0 + rows, dtype=dtype, device=device).view(1, 1, rows, 1)
        reach = torch.stack([_border_distance(u, v, w_u, w_v, w, height, tiny),
                             _border_distance(u, v, -w_u, -w_v, w, height, tiny)], dim=2)
    else:
        reach = (opts.radius * unit_px).clamp(max=opts.max_radius_px).unsqueeze(2)
    tangent = torch.stack([t_x, t_y, t_z], dim=2) if opts.bent_normals or opts.slices_out else None
    low = torch.stack([-sin_g, sin_g], dim=2)  # cos of the hemisphere's edge on each side
    if opts.occlusion == "bitmask":
        measure_sin2, measure_arc = _measure_factors(gamma, sin_g, cos_g, low, opts.weighting, tiny)
    else:
        measure_sin2 = measure_arc = None
    return SliceFrame(
        grid_x=side * (w_u * (2.0 / (w + 1))).unsqueeze(2), grid_y=side * (w_v * (2.0 / (height + 1))).unsqueeze(2),
        reach=reach,
        slope=-side * along.unsqueeze(2), across2=across2.unsqueeze(2),
        low=low,
        neg_ray_len=(-ray_len).unsqueeze(2), point_len=(z * ray_len).unsqueeze(2),
        n_len=n_len, gamma=gamma, sin_g=sin_g, cos_g=cos_g, tangent=tangent, view=view, rays=rays,
        measure_sin2=measure_sin2, measure_arc=measure_arc,
    )


def _border_distance(u, v, du, dv, w: int, h: int, tiny: float) -> torch.Tensor:
    """Screen distance (pixels) from (u, v) along the unit direction (du, dv) to the last texel centres."""
    bu = torch.where(du > 0, (w - 1 - u) / du.clamp_min(tiny), u / (-du).clamp_min(tiny))
    bv = torch.where(dv > 0, (h - 1 - v) / dv.clamp_min(tiny), v / (-dv).clamp_min(tiny))
    return torch.minimum(bu, bv)


def sample_distance(frame: SliceFrame, step_noise: torch.Tensor, j: float, opts: ScanOptions) -> torch.Tensor:
    """Screen distance ``t`` (pixels) of step ``j`` on every side (Algorithm 1, lines 12-14).

    Step ``j`` sits at ``((j + offset) / steps) ** step_power`` of the reach (at least one pixel);
    ``steps="all"`` visits every pixel along the slice (``t = j + 1``). ``j`` may be fractional (the
    midpoints between steps).
    """
    if opts.all_steps:
        return torch.full((), j + 1.0, dtype=frame.reach.dtype, device=frame.reach.device)
    frac = ((j + step_noise) / opts.step_count).clamp_min(0.0)  # (B|1,1,1,R|1,W|1)
    if opts.step_power != 1.0:
        frac = frac ** opts.step_power
    return (frac * frame.reach).clamp_min(1.0)


def sample_grid(gx0, gy0, t, frame: SliceFrame, flat_reads: bool):
    """``grid_sample`` coordinates ``gx = gx0 + t step_x``, ``gy = gy0 + t step_y`` of the samples,
    and for eager reads the ``(..., 2)`` grid that holds them (``None`` for flat reads).

    Without autograd the grid's two channels are written in place (``out=``: half the memory
    traffic of stacking two tensors); ``out=`` does not support autograd, so there they are stacked.
    """
    step_x, step_y = frame.grid_x, frame.grid_y
    tracked = torch.is_grad_enabled() and any(x.requires_grad for x in (t, step_x, step_y))
    if flat_reads or tracked:
        gx, gy = torch.addcmul(gx0, t, step_x), torch.addcmul(gy0, t, step_y)
        return gx, gy, None if flat_reads else torch.stack([gx, gy], dim=-1)
    shape = torch.broadcast_shapes(gx0.shape, gy0.shape, t.shape, step_x.shape)
    grid = torch.empty(shape + (2,), dtype=t.dtype, device=t.device)
    torch.addcmul(gx0, t, step_x, out=grid[..., 0])
    torch.addcmul(gy0, t, step_y, out=grid[..., 1])
    return grid[..., 0], grid[..., 1], grid


def onto_image(texture: Texture, positions, nearest: bool):
    """Reads beyond the image's border moved onto it, for ``off_screen="extend"`` (docs/gtao.md,
    "Beyond the image's border"): each position clamped to the nearest point of the image's outer
    texel centres, and how far (pixels) the read lay beyond them along u and v (0 inside; for
    nearest reads, whole texels from the border texel to the one the read would take). The sample
    keeps its own screen position; only what it reads comes from the border, continued to it by
    :func:`continue_beyond`. Positions inside the image are returned bitwise unchanged."""
    gx, gy, grid = positions
    tw, th = texture.width, texture.height
    sx, sy = 2.0 / (tw - 1), 2.0 / (th - 1)
    # The bounds lie a few ulps outward: a read there takes a hair of the frame, which holds a copy of
    # the border (build_texture), and never a hair of the texel inside, which may be background (a
    # read with any weight on background reads none); the kernel clamps exactly in texel units.
    pad = 4.0 * torch.finfo(gx.dtype).eps
    gxc = gx.clamp(sx - 1.0 - pad, (tw - 2) * sx - 1.0 + pad)
    gyc = gy.clamp(sy - 1.0 - pad, (th - 2) * sy - 1.0 + pad)
    half_w, half_h = (tw - 1) / 2, (th - 1) / 2
    if nearest:
        off_x = torch.round((gx + 1.0) * half_w) - torch.round((gxc + 1.0) * half_w)
        off_y = torch.round((gy + 1.0) * half_h) - torch.round((gyc + 1.0) * half_h)
    else:
        off_x, off_y = (gx - gxc) * half_w, (gy - gyc) * half_h
    if grid is not None:
        grid = torch.stack([gxc, gyc], dim=-1)
    return (gxc, gyc, grid), (off_x, off_y)


def _inverse_depth(value: torch.Tensor, opts: "ScanOptions") -> torch.Tensor:
    """A depth texture's read as ``1/z``, 0 where it holds no surface (``bilinear`` textures hold z)."""
    hit = value > 0
    if opts.depth_sampling == "bilinear":
        return torch.where(hit, 1.0 / torch.where(hit, value, 1.0), 0.0)
    return value.clamp_min(0.0)


def continue_beyond(texture: Texture, iz: torch.Tensor, positions, beyond, gradient, opts: "ScanOptions") -> torch.Tensor:
    """The inverse depth of reads beyond the image's border (:func:`onto_image`): the surface at the
    border continued as a plane, ``1/z`` being affine on screen on a plane (docs/gtao.md, "Beyond the
    image's border"). ``iz``: the read at the border (0: no surface, which stays none);
    ``gradient``: the surface texture's ``(d/du, d/dv)`` there, or ``None`` for the border texels'
    outward slopes (:func:`border_slopes`), interpolated along the border as the read is (the
    same values where the texels are surfaces). A plane that reaches infinity before the read's
    position gives no surface."""
    off_x, off_y = beyond
    if gradient is None:
        gx, gy, _ = positions
        nearest = opts.depth_sampling == "nearest"
        h, w = texture.height - 2, texture.width - 2
        rows = (gy + 1.0) * ((texture.height - 1) / 2) - 1.0  # image coordinates along the borders
        cols = (gx + 1.0) * ((texture.width - 1) / 2) - 1.0
        flat = texture.border.reshape(-1)
        batch = (torch.arange(gx.shape[0], device=gx.device) * (2 * h + 2 * w)).view((-1,) + (1,) * (gx.dim() - 1))
        slope_x = _along_border(flat, batch + torch.where(off_x < 0, 0, h), rows, h, nearest)
        slope_y = _along_border(flat, batch + torch.where(off_y < 0, 2 * h, 2 * h + w), cols, w, nearest)
        extended = iz + slope_x * off_x.abs() + slope_y * off_y.abs()
    else:
        g_x, g_y = gradient
        extended = iz + g_x * off_x + g_y * off_y
    return torch.where((iz > 0) & (extended > 0), extended, 0.0)


def _along_border(flat: torch.Tensor, start: torch.Tensor, at: torch.Tensor, count: int, nearest: bool) -> torch.Tensor:
    """A border's slopes (``count`` values from flat index ``start``) at image coordinate ``at``
    along it, linearly interpolated (nearest for nearest reads), clamped onto the border."""
    at = at.clamp(0.0, count - 1.0)
    if nearest:
        return flat[start + torch.round(at).to(torch.int64)]
    i0 = at.floor().clamp(max=max(count - 2, 0))
    a = at - i0
    i0 = i0.to(torch.int64)
    return (1.0 - a) * flat[start + i0] + a * flat[start + (i0 + 1).clamp(max=count - 1)]


def read_texture(texture: Texture, gx: torch.Tensor, gy: torch.Tensor, grid: Optional[torch.Tensor], nearest: bool,
                 flat_reads: bool) -> torch.Tensor:
    """Texture values at ``grid_sample`` coordinates ``(gx, gy)`` (``align_corners=True``: -1 and 1
    are the centres of the frame's texels), bilinear or nearest; ``grid`` holds both for eager
    reads (see :func:`sample_grid`). Beyond the frame reads 0 (no surface).

    Eager mode reads with ``grid_sample``. Under ``torch.compile`` (``flat_reads``) the same
    positions are unnormalised exactly as ``grid_sample`` does, ``(g + 1) (size - 1) / 2``, and read
    by flat-index gathers that inductor fuses with the arithmetic around them (``grid_sample`` is
    lowered to materialised gathers); positions beyond the frame are clamped onto it (it reads
    negative: no surface either).
    """
    b, channels = gx.shape[0], texture.image.shape[1]
    if not flat_reads:
        value = torch.nn.functional.grid_sample(texture.image, grid.reshape(b, -1, grid.shape[-2], 2),
                                                mode="nearest" if nearest else "bilinear", padding_mode="zeros",
                                                align_corners=True)
        if channels == 1:
            return value.view(grid.shape[:-1])
        return tuple(value[:, c].reshape(grid.shape[:-1]) for c in range(channels))
    tw, th = texture.width, texture.height
    flat = texture.image.reshape(-1)
    if nearest:
        x, y, base = _unnormalised(texture, gx, gy, channels)
        xi = torch.round(x).to(torch.int64).clamp(0, tw - 1)
        yi = torch.round(y).to(torch.int64).clamp(0, th - 1)
        values = tuple(flat[base + c * th * tw + yi * tw + xi] for c in range(channels))
    else:
        i00, fx, fy = _quad(texture, gx, gy, channels)
        values = []
        for c in range(channels):
            i = i00 + c * th * tw
            t00, t01, t10, t11 = flat[i], flat[i + 1], flat[i + tw], flat[i + tw + 1]
            values.append((1.0 - fy) * ((1.0 - fx) * t00 + fx * t01) + fy * ((1.0 - fx) * t10 + fx * t11))
        values = tuple(values)
    return values[0] if channels == 1 else values


def read_surface(texture: Texture, gx: torch.Tensor, gy: torch.Tensor, grid: Optional[torch.Tensor], flat_reads: bool):
    """The nearest texel's ``1/z``, gradient and thickness plane (``None`` without one) at the read
    positions, and the offsets (pixels) from that texel's centre to them:
    ``(iz, d_u, d_v, thickness, off_u, off_v)``."""
    planes = Texture(texture.surface, texture.height, texture.width)
    # every plane is read: slicing the planes would copy them
    values = read_texture(planes, gx, gy, grid, True, flat_reads)
    x = (gx + 1.0) * ((texture.width - 1) / 2)
    y = (gy + 1.0) * ((texture.height - 1) / 2)
    return (*values[:3], values[3] if len(values) == 4 else None), x - torch.round(x), y - torch.round(y)


def plane_read(texture: Texture, gx: torch.Tensor, gy: torch.Tensor, grid: Optional[torch.Tensor], flat_reads: bool):
    """``depth_sampling="plane"``: the ``1/z`` of the nearest texel's surface at the read positions,
    its ``1/z`` continued by its gradient over the offset from its centre (exact on a plane, where
    ``1/z`` is affine on screen; docs/gtao.md, "Depth reads"), 0 where that texel holds no surface
    or the continued plane does not reach the read; with the texel's gradient ``(d/du, d/dv)`` and
    its thickness plane (``None`` without one) and its own ``1/z``: ``(iz, d_u, d_v, thickness, iz_texel)``."""
    (iz, d_u, d_v, thick), off_u, off_v = read_surface(texture, gx, gy, grid, flat_reads)
    on = torch.addcmul(torch.addcmul(iz, d_u, off_u), d_v, off_v)
    return torch.where(iz > 0, on, 0.0).clamp_min(0.0), d_u, d_v, thick, iz


def _unnormalised(texture: Texture, gx: torch.Tensor, gy: torch.Tensor, channels: int):
    """``grid_sample`` coordinates as framed texel coordinates, clamped onto the frame, and each batch
    element's offset into the flat texture of ``channels`` planes."""
    tw, th = texture.width, texture.height
    x = ((gx + 1.0) * ((tw - 1) / 2)).clamp(0.0, tw - 1.0)
    y = ((gy + 1.0) * ((th - 1) / 2)).clamp(0.0, th - 1.0)
    b = gx.shape[0]
    base = (torch.arange(b, device=gx.device) * (channels * th * tw)).view((b,) + (1,) * (gx.dim() - 1))
    return x, y, base


def _quad(texture: Texture, gx: torch.Tensor, gy: torch.Tensor, channels: int):
    """The flat index of the top-left texel of each read's bilinear quad, and the read's offsets
    ``(fx, fy)`` in [0, 1] from it."""
    tw, th = texture.width, texture.height
    x, y, base = _unnormalised(texture, gx, gy, channels)
    x0 = x.floor().clamp(max=tw - 2.0)
    y0 = y.floor().clamp(max=th - 2.0)
    i00 = base + y0.to(torch.int64).clamp(0, th - 2) * tw + x0.to(torch.int64).clamp(0, tw - 2)
    return i00, x - x0, y - y0


def blended_read(texture: Texture, iz_read: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor):
    """How far a read's ``1/z`` is off the planes of the texels it interpolates, in units of
    ``BLEND_LIMIT`` of itself: each of the four texels of the bilinear quad predicts the read by its
    ``1/z`` extended by its gradient to the read position, and the deviations are averaged with the
    bilinear weights. Above 1 the read mixes two surfaces. Exact on any plane however steep, since
    ``1/z`` is affine on screen there; and continuous in the read position (a texel enters the quad
    with weight 0), where the nearest texel alone would jump from one surface to the other halfway.
    Returns ``(off_plane, d_u, d_v, thickness)``, the gradient (weighted alike) being that of the
    surface under the read, and the thickness plane weighted alike (``None`` without one). The four
    texels are gathered by flat index, in eager and compiled runs alike."""
    tw, plane = texture.width, texture.height * texture.width
    channels = texture.surface.shape[1]
    i00, ax, ay = _quad(texture, gx, gy, channels)
    flat = texture.surface.reshape(-1)
    deviation = d_u = d_v = thick = None
    for dy, dx in ((0, 0), (0, 1), (1, 0), (1, 1)):
        w = (ax if dx else 1.0 - ax) * (ay if dy else 1.0 - ay)
        i = i00 + (dy * tw + dx)
        iz_c, gu, gv = flat[i], flat[i + plane], flat[i + 2 * plane]
        predicted = iz_c + gu * (ax - dx) + gv * (ay - dy)
        terms = (w * (iz_read - predicted).abs(), w * gu, w * gv)
        if deviation is None:
            deviation, d_u, d_v = terms
        else:
            deviation, d_u, d_v = deviation + terms[0], d_u + terms[1], d_v + terms[2]
        if channels == 4:
            thick = w * flat[i + 3 * plane] if thick is None else thick + w * flat[i + 3 * plane]
    limit = (BLEND_LIMIT * iz_read.abs()).clamp_min(torch.finfo(iz_read.dtype).tiny)
    return deviation / limit, d_u, d_v, thick


def _grid_base(texture: Texture, rows: int, w: int, r0: int, dtype, device):
    """``grid_sample`` coordinates of the chunk's pixels, ``(1,1,1,R,W)`` each:
    image texel ``(i, j)`` is framed texel ``(i + 1, j + 1)``."""
    u = torch.arange(1, w + 1, dtype=dtype, device=device).view(1, 1, 1, 1, w)
    v = torch.arange(r0 + 1, r0 + rows + 1, dtype=dtype, device=device).view(1, 1, 1, rows, 1)
    # materialised at the chunk's full (rows, W) size, so that every per-sample input has the same
    # layout and a compiled scan runs as one flat loop over pixels
    gx0 = (u * (2.0 / (texture.width - 1)) - 1.0).expand(1, 1, 1, rows, w).contiguous()
    gy0 = (v * (2.0 / (texture.height - 1)) - 1.0).expand(1, 1, 1, rows, w).contiguous()
    return gx0, gy0


class Samples(NamedTuple):
    """What the reductions need of the samples of one step, ``(B,S,2,R,W)``."""

    t: torch.Tensor  # screen distance (pixels)
    iz: torch.Tensor  # inverse depth, 0 for a miss (a point at infinity)
    hit: torch.Tensor  # the read found a surface
    cos_num: torch.Tensor  # iz (S-P)·V
    across: torch.Tensor  # iz² |S-P|² - cos_num²
    cosine: torch.Tensor  # cos of the angle between V and S - P
    inv_dist: torch.Tensor  # 1 / (iz |S-P|)
    weight: torch.Tensor  # distance falloff in [0,1] (0 for a miss or beyond the radius)
    off_plane: Optional[torch.Tensor]  # above 1: the read mixed texels across a depth edge (surface textures)
    iz_slope: Optional[torch.Tensor]  # d(iz)/dt of the surface under the sample, along the slice
    thickness: Optional[torch.Tensor] = None  # the object's thickness under the sample (a thickness plane)
    border_iz: Optional[torch.Tensor] = None  # off_screen="extend": iz as read at the border (continue_beyond)
    texel_iz: Optional[torch.Tensor] = None  # plane reads: the read texel's own 1/z, at its centre (_read_back)


def sample_cosines(frame: SliceFrame, texture: Texture, t: torch.Tensor, fxy, base, positions, opts: ScanOptions) -> Samples:
    """Read the samples at distance ``t`` and form their horizon cosines (Algorithm 1, lines 15-16).
    ``base``: the pixels' own coordinates (:func:`_grid_base`); ``positions``: the samples'
    (:func:`sample_grid` at ``t``)."""
    gx0, gy0 = base
    beyond = None
    if opts.off_screen == "extend":  # what lies beyond the border continues the border's surfaces
        positions, beyond = onto_image(texture, positions, opts.depth_sampling == "nearest")
    gx, gy, grid = positions
    nearest = opts.depth_sampling == "nearest"
    blend = iz_slope = thick = gradient = None
    texel_iz = None
    if opts.depth_sampling == "plane":  # the nearest texel's plane, on it by construction
        value, d_u, d_v, thick, texel_iz = plane_read(texture, gx, gy, grid, opts.flat_reads)
        blend = torch.zeros_like(value)
    else:
        value = read_texture(texture, gx, gy, grid, nearest, opts.flat_reads)
    if texture.surface is not None:
        if blend is None:
            iz_read = value if opts.depth_sampling != "bilinear" else 1.0 / torch.where(value > 0, value, torch.ones_like(value))
            blend, d_u, d_v, thick = blended_read(texture, iz_read, gx, gy)
        iz_slope = _along_slice(d_u, d_v, frame, texture)
        gradient = (d_u, d_v)
    iz = _inverse_depth(value, opts)  # a quad touching the background or the frame reads negative: 0
    border_iz = None
    if beyond is not None:
        border_iz = iz
        iz = continue_beyond(texture, iz, positions, beyond, gradient, opts)
    hit = iz > 0
    neg_ray_len, point_len = frame.neg_ray_len, frame.point_len
    if nearest:
        # the nearest texel's own centre is the sample (off the slice line): o = its offset on the
        # image plane, iz (S - P) = (1 - iz z) r + o (docs/gtao.md, "Sample geometry"); beyond the
        # border, the texel the read would take there
        fx, fy = fxy
        half_w, half_h = (texture.width - 1) / 2, (texture.height - 1) / 2
        o_x = (torch.round(((gx + 1.0) * half_w).clamp(0.0, texture.width - 1.0)) - (gx0 + 1.0) * half_w)
        o_y = (torch.round(((gy + 1.0) * half_h).clamp(0.0, texture.height - 1.0)) - (gy0 + 1.0) * half_h)
        if beyond is not None:
            o_x, o_y = o_x + beyond[0], o_y + beyond[1]
        o_x, o_y = o_x / fx.view(-1, 1, 1, 1, 1), o_y / fy.view(-1, 1, 1, 1, 1)
        rx, ry = frame.rays[:, 0:1].unsqueeze(2), frame.rays[:, 1:2].unsqueeze(2)
        cos_num = iz * point_len + neg_ray_len + (o_x * rx + o_y * ry) / neg_ray_len
        across = (o_x * o_x + o_y * o_y + (o_x * ry - o_y * rx) ** 2) / (neg_ray_len * neg_ray_len)
    else:
        cos_num = torch.addcmul(torch.addcmul(neg_ray_len, t, frame.slope), iz, point_len)
        across = (t * t) * frame.across2
    dist2 = torch.addcmul(across, cos_num, cos_num)  # iz² |S-P|²
    inv_dist = torch.rsqrt(dist2)
    cosine = cos_num * inv_dist
    return Samples(t, iz, hit, cos_num, across, cosine, inv_dist, falloff_weight(dist2 * inv_dist, iz, hit, opts), blend,
                   iz_slope, thick, border_iz, texel_iz)


def _along_slice(d_u: torch.Tensor, d_v: torch.Tensor, frame: SliceFrame, texture: Texture) -> torch.Tensor:
    """The derivative of ``iz`` per pixel of ``t`` along each side's screen direction."""
    return d_u * (frame.grid_x * ((texture.width - 1) / 2)) + d_v * (frame.grid_y * ((texture.height - 1) / 2))


def falloff_weight(dist: torch.Tensor, iz: torch.Tensor, hit: torch.Tensor, opts: ScanOptions) -> torch.Tensor:
    """Weight of a sample at ``|S-P| = dist / iz``: full to ``radius (1 - falloff)``, 0 at the radius."""
    dtype = dist.dtype
    if math.isinf(opts.radius):
        return hit.to(dtype)
    if opts.radius == 0:
        return torch.zeros_like(dist)
    if opts.falloff == 0:
        return ((dist <= opts.radius * iz) & hit).to(dtype)
    miss = (~hit).to(dtype)
    # a miss divides by 1 instead of 0 (0 * inf would be a NaN in the gradient) and is masked out
    weight = torch.add(1.0 / opts.falloff, dist / (iz + miss), alpha=-1.0 / (opts.falloff * opts.radius)).clamp(0.0, 1.0)
    weight = weight * (1.0 - miss)
    if opts.falloff_shape == "smooth":
        weight = weight * weight * (3.0 - 2.0 * weight)
    return weight


# ---------------------------------------------------------------------------------------------- reductions
def reduce_horizon(samples: Samples, low: torch.Tensor, best: Optional[torch.Tensor]) -> torch.Tensor:
    """Running maximum over the steps of ``weight (cos - low)``: faded samples blend toward the
    tangent-plane horizon (Algorithm 1, line 17; the falloff as XeGTAO applies it)."""
    lift = samples.weight * (samples.cosine - low)
    return lift if best is None else torch.maximum(best, lift)


def reduce_horizon_thickness(samples: Samples, frame: SliceFrame, horizon: torch.Tensor, prev_t, opts: ScanOptions):
    """The paper's §4.3 thickness heuristic: a sample below the running horizon relaxes it toward
    itself instead of being ignored. The relaxation is per screen distance, not per sample, so the
    heuristic means the same at any step count: over one search radius of samples below it, the
    horizon closes ``thickness`` of its gap. Returns the new horizon and this step's ``t``."""
    low = frame.low
    log_keep = math.log1p(-opts.thickness) / frame.reach.clamp_min(1.0)
    inside = (samples.weight > 0) & samples.hit
    candidate = low + samples.weight * (samples.cosine - low)
    gap = (samples.t - prev_t).clamp_min(0.0) if prev_t is not None else samples.t
    blend = -torch.expm1(log_keep * gap)
    updated = torch.where(candidate > horizon, candidate, horizon + blend * (candidate - horizon))
    return torch.where(inside, torch.maximum(updated, low), horizon), samples.t


def side_measure(c: torch.Tensor, frame: SliceFrame, opts: ScanOptions) -> torch.Tensor:
    """The normalised cumulative measure ``u(c)`` in [0, 1] of the directions of a side between
    ``V`` (``u = 0``) and the direction with cosine ``c`` to ``V`` (``u = 1`` at the tangent plane).

    Cosine weighting (docs/bitmask.md): with ``theta = acos c`` and ``s = ±1`` the side,
    ``A(theta) = ½ cos(gamma) sin²(theta) + ½ s sin(gamma) (theta - sin(theta) cos(theta))`` is the
    paper's inner integral from ``V`` to ``theta`` and ``u = A(theta) / A(edge)``, i.e.
    ``u = measure_sin2 sin²θ + measure_arc (θ - sinθ cosθ)`` with both factors per pixel and side
    in the frame. Uniform weighting: ``u = (1 - c) / (1 - low)``.
    """
    if opts.weighting == "uniform":  # clamped too: a slab's front widened by its footprint may pass V (c > 1)
        return ((1.0 - c) * frame.measure_sin2).clamp(0.0, 1.0)
    # the derivative of arc is -2 sin(theta), finite, but those of its two terms are infinite at
    # |c| = 1 (and their sum's NaN): keep c inside by one rounding step, which moves u by ~1e-10
    # (always, so that a call with gradients computes what one without them does)
    lim = 1.0 - torch.finfo(c.dtype).eps
    c = c.clamp(-lim, lim)
    sin2 = (1.0 - c * c).clamp_min(0.0)
    arc = torch.acos(c) - c * torch.sqrt(sin2)
    return torch.addcmul(frame.measure_sin2 * sin2, frame.measure_arc, arc).clamp(0.0, 1.0)


def _measure_factors(gamma, sin_g, cos_g, low, weighting: str, tiny: float):
    """The per-side factors of :func:`side_measure`, ``(B,S,2,R,W)`` each."""
    if weighting == "uniform":
        return 1.0 / (1.0 - low).clamp_min(tiny), torch.zeros_like(low)
    side = torch.tensor([1.0, -1.0], dtype=low.dtype, device=low.device).view(1, 1, 2, 1, 1)
    sin_g, cos_g, gamma = sin_g.unsqueeze(2), cos_g.unsqueeze(2), gamma.unsqueeze(2)
    # the open side's measure, A at the edge theta = pi/2 + s gamma: ¼ (2 cos g + (2 s gamma + pi) s sin g)
    inv_edge = 1.0 / (0.25 * (2.0 * cos_g + side * (2.0 * side * gamma + math.pi) * sin_g)).clamp_min(tiny)
    return 0.5 * cos_g * inv_edge, 0.5 * side * sin_g * inv_edge


def back_inverse_depth(iz: torch.Tensor, back: Optional[torch.Tensor], opts: ScanOptions,
                       thickness: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Inverse depth of the back point of a front at inverse depth ``iz``: the second depth layer
    where it has a surface behind the front, else the front pushed away from the camera by
    ``thickness`` (the sample's from a thickness plane) or ``object_thickness`` (view z)."""
    if thickness is not None:
        pushed = iz / (1.0 + thickness * iz)
    elif math.isinf(opts.object_thickness):
        pushed = torch.zeros_like(iz)
    else:
        pushed = iz / (1.0 + opts.object_thickness * iz)
    if back is None:
        return pushed
    return torch.where(back > 0, torch.minimum(back, iz), pushed)


class BitmaskState(NamedTuple):
    """The bitmask model's running state per side, ``(B,S,2,R,W)``."""

    lift: torch.Tensor  # max weight (cos - low) of the samples whose slab reaches the tangent plane
    sectors: torch.Tensor  # int64: OR of the sectors occluded by the thinner slabs
    front: torch.Tensor  # the previous step's front cosine, inverse depth, its slope d(iz)/dt and t
    front_iz: torch.Tensor
    iz_slope: Optional[torch.Tensor]
    t: Optional[torch.Tensor]


def _cosine_rate(frame: SliceFrame, t: torch.Tensor, cos_num: torch.Tensor, inv_dist: torch.Tensor) -> torch.Tensor:
    """``d cos / dt`` of the point at screen distance ``t`` along the slice at constant inverse depth:
    with ``c = n / D``, ``n = cos_num`` linear in ``t`` (slope ``s``) and ``D² = n² + t² a``
    (``a = across2``), ``dc/dt = t a (s t - n) / D³``."""
    inv3 = inv_dist * inv_dist * inv_dist
    return t * frame.across2 * torch.addcmul(-cos_num, frame.slope, t) * inv3


def _ramp(ratio: torch.Tensor) -> torch.Tensor:
    """1 where ``ratio <= 1 - JOIN_RAMP``, 0 where ``ratio >= 1 + JOIN_RAMP``, linear between: a
    threshold at 1 made continuous."""
    return ((1.0 + JOIN_RAMP - ratio) * (0.5 / JOIN_RAMP)).clamp(0.0, 1.0)


def _mix(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``a (1 - w) + b w``: exactly ``a`` at ``w = 0`` and ``b`` at ``w = 1`` (with or without fused
    multiply-adds), so that a continuous decision at its ends is the discrete one, to the bit."""
    return a * (1.0 - w) + b * w


def widened_front(samples: Samples, frame: SliceFrame, span: tuple) -> torch.Tensor:
    """The largest cosine of a sample's surface over its footprint ``[t - below, t + above]``
    (``span``): its own and those at the footprint's two ends, continued along the surface's slope of
    ``1/z`` (``samples.iz_slope``; exact on a plane, which therefore never occludes itself). A thin
    object that one step in ``k`` hits then occludes about what it would over ``k`` times its width,
    so that its expected occlusion is its own (docs/bitmask.md, "A slab's footprint")."""
    below, above = span
    wide = samples.cosine
    for dt in (above, -below):
        # the end moved in (staying on the surface) where 1/z would leave the limits
        change = samples.iz_slope * dt
        room = torch.where(change < 0, (1.0 - WIDEN_LIMIT[0]) * samples.iz, (WIDEN_LIMIT[1] - 1.0) * samples.iz)
        # min(room / |change|, 1) as room / max(|change|, room), 0 where there is no room; a division
        # by |change| clamped at the smallest float had a gradient of room / tiny^2 (inf) times the
        # clamp's zero, NaN
        limit = torch.maximum(change.abs(), room)
        scale = room / torch.where(room > 0, limit, torch.ones_like(limit))
        at = samples.t + dt * scale
        iz_at = samples.iz + change * scale
        cos_num = torch.addcmul(torch.addcmul(frame.neg_ray_len, at, frame.slope), iz_at, frame.point_len)
        wide = torch.maximum(wide, cos_num * torch.rsqrt(at * at * frame.across2 + cos_num * cos_num))
    return wide


def reduce_bitmask(samples: Samples, frame: SliceFrame, back: Optional[torch.Tensor], state: BitmaskState,
                   span: tuple, opts: ScanOptions) -> BitmaskState:
    """Add one step's samples to the bitmask state (docs/bitmask.md).

    A sample is a slab that occludes the directions between its front (cosine ``c_f`` to ``V``) and
    its back (``c_b <= c_f``), clipped to the hemisphere. Where the fronts of two consecutive steps
    lie within ``object_thickness`` of each other in depth they belong to one surface, and the
    surface between them occludes too: the slab is extended to the previous step's front (without
    this, a wall sampled at a few steps would let light through between its samples).

    A slab whose back reaches the tangent plane occludes everything from its front down, exactly as
    in the horizon model: it lowers the running horizon (held as the horizon model's lift
    ``weight (c_f - low)``, so there is no quantisation, and an infinitely thick scene gives the
    horizon model). A thinner slab stands for the screen interval ``span = (below, above)`` pixels
    around it, to the midpoints to its neighbouring steps (its footprint: a thin object hit by one sample in
    ``k`` spans about ``k`` times the object, so the occluded measure is right on average instead
    of shrinking with the sample spacing); it sets the sectors that the footprint's front-to-back
    parallelogram covers: sector ``k`` spans ``u`` in ``[k/N, (k+1)/N]`` of the side's
    cosine-weighted measure (every sector weighs the same), set when the slab covers its centre.
    The falloff weight shrinks a slab toward its back, as it blends a horizon toward the tangent plane.
    """
    low = frame.low
    # A read that blended a near and a far texel is no surface: it neither occludes nor joins (the
    # previous sample stays the one the next may join); the slab fades out over the threshold.
    if samples.off_plane is None:
        solid, surface = samples.hit, None
    else:
        surface = _ramp(samples.off_plane)
        solid = samples.hit & (surface > 0)
    weight = samples.weight * solid if surface is None else samples.weight * solid * surface
    iz_back = back_inverse_depth(samples.iz, back, opts, samples.thickness)
    cos_num_back = samples.cos_num + (iz_back - samples.iz) * frame.point_len
    inv_back = torch.rsqrt(samples.across + cos_num_back * cos_num_back)
    cos_back = cos_num_back * inv_back
    # One surface: this and the previous front lie within object_thickness of each other in depth,
    # or the surface's own slope carries one onto the other (1/z is affine in screen space on a
    # plane, so this joins a plane seen at any angle and never a depth edge); the surface between
    # them then extends this slab to the previous front, on either side of it.
    known = solid & (state.front_iz > 0)
    zero = torch.zeros((), dtype=low.dtype, device=low.device)
    if math.isinf(opts.object_thickness):
        join = known.to(low.dtype)
    elif samples.thickness is not None or back is not None:
        # each sample's own thickness (the extent model, a second layer): fronts join along the
        # surface's slope only; a depth tolerance of object_thickness would join a thin object to
        # what lies up to that far behind it, the constant slab again (docs/bitmask.md)
        join = torch.zeros_like(low)
    else:
        # the depth step between the fronts in thicknesses: |1/iz - 1/front_iz| / tol
        steps_apart = (samples.iz - state.front_iz).abs() / (opts.object_thickness * samples.iz * state.front_iz).clamp_min(
            torch.finfo(low.dtype).tiny)
        join = torch.where(known, _ramp(steps_apart), zero)
    if samples.iz_slope is not None:
        step = samples.t - state.t
        predicted = state.front_iz + 0.5 * (state.iz_slope + samples.iz_slope) * step
        along = (samples.iz - predicted).abs() / (SURFACE_LIMIT * torch.maximum(samples.iz, state.front_iz)).clamp_min(
            torch.finfo(low.dtype).tiny)
        join = torch.where(known, torch.maximum(join, _ramp(along)), zero)
    if surface is not None:
        join = join * surface
    back_c = _mix(cos_back, torch.minimum(cos_back, state.front), join)
    reaches = back_c <= low + (1.0 - low) * (REACH_MARGIN / opts.sectors)
    # the slab over its footprint [t - below, t + above]: its front along its surface's slope, a
    # horizon's too (a board that one step in k hits stands for k times its width)
    below, above = span
    wide = None if samples.iz_slope is None else widened_front(samples, frame, span)
    lift = weight * (torch.maximum(samples.cosine if wide is None else wide, low) - low) * reaches
    front = _mix(samples.cosine, torch.maximum(samples.cosine, state.front), join)
    if wide is not None:
        front = torch.maximum(front, wide)
    else:  # no slopes (nearest reads): at constant depth, to first order, fading out toward the tangent plane
        rate = _cosine_rate(frame, samples.t, samples.cos_num, samples.inv_dist)
        fade = ((back_c - low) * (opts.sectors / REACH_RAMP) / (1.0 - low).clamp_min(torch.finfo(low.dtype).tiny)).clamp(0.0, 1.0)
        front = front + fade * torch.maximum(rate * above, -rate * below)
    # the back at constant depth: the cosine along such a line is monotone in t, so its extremes
    # are at the ends, here to first order
    rate = _cosine_rate(frame, samples.t, cos_num_back, inv_back)
    back_c = torch.minimum(back_c, cos_back + torch.minimum(rate * above, -rate * below))
    front = torch.maximum(front, low)
    back_c = torch.minimum(torch.maximum(back_c, low), front)
    front = back_c + weight * (front - back_c)
    n = opts.sectors
    first = torch.floor(side_measure(front, frame, opts) * n + 0.5).to(torch.int64)
    last = torch.maximum(torch.floor(side_measure(back_c, frame, opts) * n + 0.5).to(torch.int64), first)
    one = torch.ones((), dtype=torch.int64, device=first.device)
    bits = (torch.bitwise_left_shift(one, last) - torch.bitwise_left_shift(one, first)) * (solid & ~reaches)  # first..last-1
    if samples.off_plane is None:
        return BitmaskState(torch.maximum(state.lift, lift), state.sectors | bits, samples.cosine, samples.iz, None, None)
    # the previous sample stays where the read is off its plane, the new one takes over where it is
    # on it, and between the two the state moves continuously from one to the other
    keep = 1.0 - surface

    def kept(previous, current):
        return _mix(current, previous, keep)

    return BitmaskState(torch.maximum(state.lift, lift), state.sectors | bits, kept(state.front, samples.cosine),
                        kept(state.front_iz, samples.iz), kept(state.iz_slope, samples.iz_slope),
                        kept(state.t, samples.t.expand_as(samples.iz)))


def bitmask_start(frame: SliceFrame, texture: Texture, base, opts: ScanOptions) -> BitmaskState:
    """The state before the first step: nothing occluded, and the pixel itself as the "previous
    sample", at the tangent plane: a first sample on the pixel's own surface occludes down to the
    tangent plane, as the heightfield does (contact occlusion)."""
    iz_pixel = (-frame.neg_ray_len / frame.point_len).expand_as(frame.low)  # 1/z
    slope = t = None
    if texture.surface is not None:  # the pixel's own gradient, at its texel
        zero = torch.zeros((), dtype=iz_pixel.dtype, device=iz_pixel.device)
        (_, d_u, d_v, _), _, _ = read_surface(texture, *sample_grid(*base, zero, frame, opts.flat_reads), opts.flat_reads)
        slope, t = _along_slice(d_u, d_v, frame, texture), torch.zeros_like(frame.low)
    return BitmaskState(torch.zeros_like(frame.low), torch.zeros(frame.low.shape, dtype=torch.int64, device=frame.low.device),
                        frame.low, iz_pixel, slope, t)


def popcount(x: torch.Tensor) -> torch.Tensor:
    """Number of set bits of non-negative int64 values below 2^62 (SWAR, no multiplication)."""
    x = x - ((x >> 1) & 0x5555555555555555)
    x = (x & 0x3333333333333333) + ((x >> 2) & 0x3333333333333333)
    x = (x + (x >> 4)) & 0x0F0F0F0F0F0F0F0F
    x = x + (x >> 8)
    x = x + (x >> 16)
    x = x + (x >> 32)
    return x & 0x7F


# ---------------------------------------------------------------------------------------------- integrals
def _arc(h: torch.Tensor, frame: SliceFrame) -> torch.Tensor:
    # Paper Eq. 7 (per side): ∫_0^h cos(θ-γ)|sin θ| dθ = ¼(−cos(2h−γ) + cos γ + 2h sin γ).
    return 0.25 * (-torch.cos(2.0 * h - frame.gamma) + frame.cos_g + 2.0 * h * frame.sin_g)


def _open_sides(frame: SliceFrame):
    # The unoccluded sides, arc(γ ± π/2) = ¼(2 cos γ + (2γ ± π) sin γ).
    open_pos = 0.25 * (2.0 * frame.cos_g + (2.0 * frame.gamma + math.pi) * frame.sin_g)
    open_neg = 0.25 * (2.0 * frame.cos_g + (2.0 * frame.gamma - math.pi) * frame.sin_g)
    return open_pos, open_neg


def bent_slice(h0: torch.Tensor, h1: torch.Tensor, n: torch.Tensor):
    """Paper Algorithm 2 (as in XeGTAO): components of ∫ ω cos(θ−n)|sin θ| dθ over ``[h0, h1]``
    (``h0 <= 0 <= h1``) along the slice tangent (t0) and along V (t1)."""
    t0 = (
        6 * torch.sin(h0 - n) - torch.sin(3 * h0 - n) + 6 * torch.sin(h1 - n) - torch.sin(3 * h1 - n)
        + 16 * torch.sin(n) - 3 * (torch.sin(h0 + n) + torch.sin(h1 + n))
    ) / 12
    t1 = (-torch.cos(3 * h0 - n) - torch.cos(3 * h1 - n) + 8 * torch.cos(n) - 3 * (torch.cos(h0 + n) + torch.cos(h1 + n))) / 12
    return t0, t1


def _finish(occluded: torch.Tensor, bent_t: Optional[torch.Tensor], bent_v: Optional[torch.Tensor], frame: SliceFrame,
            normal: torch.Tensor, valid: torch.Tensor, opts: ScanOptions):
    """Average the slices: visibility = 1 - mean occlusion (the open slice integrates to exactly 1
    over the azimuth, so an unoccluded pixel is exactly 1), and the normalised bent normal."""
    visibility = 1.0 - occluded.sum(dim=1, keepdim=True) / opts.slices
    if opts.clamp:
        visibility = visibility.clamp(0.0, 1.0)
    visibility = torch.where(valid, visibility, torch.ones_like(visibility))
    if bent_t is None:
        return visibility, None
    total = (frame.n_len.unsqueeze(2) * (bent_t.unsqueeze(2) * frame.tangent)).sum(dim=1) \
        + (frame.n_len * bent_v).sum(dim=1, keepdim=True) * frame.view
    length2 = _dot(total, total)
    bent = total * torch.rsqrt(length2 + _tiny(total.dtype))
    return visibility, torch.where((length2 > _tiny(total.dtype)) & valid, bent, normal)


def integrate_horizon(horizon: torch.Tensor, frame: SliceFrame, normal, valid, opts: ScanOptions,
                      extra: Optional[torch.Tensor] = None, bent_extra=None):
    """Slice integral of the horizon model (Algorithm 1, lines 18-26) as occlusion: per side,
    ``arc(open) - arc(h)``, exactly 0 where no sample rose above the tangent plane. ``extra``: more
    occlusion per slice (the bitmask's thin slabs) and ``bent_extra`` its sectors."""
    acos_eps = 1e-7 if horizon.dtype == torch.float64 else 1e-6
    c_pos, c_neg = horizon[:, :, 0], horizon[:, :, 1]
    low_pos, low_neg = frame.low[:, :, 0], frame.low[:, :, 1]
    raised_pos, raised_neg = c_pos > low_pos, c_neg > low_neg
    h_pos = torch.acos(c_pos.clamp(-1 + acos_eps, 1 - acos_eps))
    h_neg = -torch.acos(c_neg.clamp(-1 + acos_eps, 1 - acos_eps))
    if opts.weighting == "cosine":
        open_pos, open_neg = _open_sides(frame)
        occluded = frame.n_len * (torch.where(raised_pos, open_pos - _arc(h_pos, frame), 0.0)
                                  + torch.where(raised_neg, open_neg - _arc(h_neg, frame), 0.0))
    else:  # uniform: ½(1 − cos h) per side, so the occluded part is ½(cos h − cos h_open)
        occluded = 0.5 * (torch.where(raised_pos, c_pos - low_pos, 0.0) + torch.where(raised_neg, c_neg - low_neg, 0.0))
    if extra is not None:
        occluded = occluded + extra
    bent_t = bent_v = None
    if opts.bent_normals:
        bent_t, bent_v = bent_slice(h_neg, h_pos, frame.gamma)
        if bent_extra is not None:  # the bitmask's occluded sectors above the horizon
            bent_t, bent_v = bent_t - bent_extra[0], bent_v - bent_extra[1]
    return _finish(occluded, bent_t, bent_v, frame, normal, valid, opts)


def integrate_bitmask(state: BitmaskState, frame: SliceFrame, normal, valid, opts: ScanOptions,
                      directions: Optional[torch.Tensor] = None):
    """Slice integral of the bitmask model: the horizon model's closed form for the horizon that the
    reaching slabs left, plus the sectors the thin slabs set in the visible part above it. Every
    sector carries ``1/N`` of its side's open measure; the sector the horizon cuts counts with its
    part above the horizon. ``directions``: :func:`sector_directions`, for the bent normal."""
    low = frame.low
    horizon = low + state.lift
    edge = side_measure(horizon, frame, opts)  # u of the horizon: the sectors below it are visible
    n = opts.sectors
    cut = torch.floor(edge * n).to(torch.int64).clamp(max=n)
    one = torch.ones((), dtype=torch.int64, device=cut.device)
    below = state.sectors & (torch.bitwise_left_shift(one, cut) - 1)
    straddle = ((state.sectors >> cut) & 1).to(edge.dtype) * (edge - cut.to(edge.dtype) / n)
    extra = popcount(below).to(edge.dtype) / n + straddle  # occluded measure above the horizon, in u
    if opts.weighting == "cosine":
        open_pos, open_neg = _open_sides(frame)
        extra = frame.n_len * (open_pos * extra[:, :, 0] + open_neg * extra[:, :, 1])
    else:
        extra = 0.5 * ((1.0 - low[:, :, 0]) * extra[:, :, 0] + (1.0 - low[:, :, 1]) * extra[:, :, 1])
    bent_extra = None
    if opts.bent_normals:
        bent_extra = _sectors_bent(below, cut, straddle * n, frame, directions, opts)
    return integrate_horizon(horizon, frame, normal, valid, opts, extra=extra, bent_extra=bent_extra)


_TABLE_GAMMAS = 1025


@lru_cache(maxsize=16)
def sector_angles(sectors: int, weighting: str) -> torch.Tensor:
    """``(G, sectors + 1)`` float64 on the CPU: the angles ``θ_k`` from ``V`` of the + side's sector
    boundaries, ``u(θ_k) = k / N`` (the weighting's measure), for ``G`` values of gamma in
    ``[-π/2, π/2]``; solved by bisection, once per process and sector count. The − side is the + side
    of ``-gamma``."""
    gamma = torch.linspace(-math.pi / 2, math.pi / 2, _TABLE_GAMMAS, dtype=torch.float64).view(-1, 1)
    sin_g, cos_g = torch.sin(gamma), torch.cos(gamma)
    edge = math.pi / 2 + gamma

    def measure(theta):
        if weighting == "uniform":
            return 1.0 - torch.cos(theta)
        return 0.5 * cos_g * torch.sin(theta) ** 2 + 0.5 * sin_g * (theta - torch.sin(theta) * torch.cos(theta))

    target = measure(edge) * torch.arange(sectors + 1, dtype=torch.float64).view(1, -1) / sectors
    lo, hi = torch.zeros_like(target), edge.expand_as(target).clone()
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = measure(mid) < target
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    return 0.5 * (lo + hi)


@lru_cache(maxsize=16)
def _sector_directions_cpu(sectors: int, weighting: str) -> torch.Tensor:
    gamma = torch.linspace(-math.pi / 2, math.pi / 2, _TABLE_GAMMAS, dtype=torch.float64).view(-1, 1)
    sin_g, cos_g = torch.sin(gamma), torch.cos(gamma)
    theta = sector_angles(sectors, weighting)
    s, c = torch.sin(theta), torch.cos(theta)
    g_t = cos_g * s ** 3 / 3 + sin_g * (c ** 3 / 3 - c)
    g_v = -cos_g * c ** 3 / 3 + sin_g * s ** 3 / 3
    return torch.stack([g_t.diff(dim=1), g_v.diff(dim=1)], dim=-1)


def sector_directions(sectors: int, weighting: str, dtype, device) -> torch.Tensor:
    """``(G, sectors, 2)``: per sector of the + side, the integral of ``(sin θ, cos θ) cos(θ-γ) sin θ``
    (the bent normal's integrand, as in Algorithm 2) over the sector, for ``G`` values of gamma in
    ``[-π/2, π/2]`` (docs/bitmask.md); the − side is the + side of ``-gamma``, mirrored.

    Sector boundaries are :func:`sector_angles`; the integrals are closed forms:
    ``∫ sin²θ cos(θ-γ) = cos γ sin³θ/3 + sin γ (cos³θ/3 - cos θ)`` and
    ``∫ sinθ cosθ cos(θ-γ) = -cos γ cos³θ/3 + sin γ sin³θ/3``.
    """
    return _sector_directions_cpu(sectors, weighting).to(device=device, dtype=dtype)


def _sectors_bent(below: torch.Tensor, cut: torch.Tensor, straddle: torch.Tensor, frame: SliceFrame,
                  table: torch.Tensor, opts: ScanOptions):
    """Bent-normal components ``(t0, t1)`` of the occluded sectors above the horizon (the sector the
    horizon cuts counts with the fraction ``straddle`` of its integral)."""
    dtype = frame.gamma.dtype
    table = torch.cat([table, torch.zeros_like(table[:, :1])], dim=1)  # a zero sector N (no cut)
    g = table.shape[0] - 1
    k = torch.arange(opts.sectors, device=below.device)
    bits = ((below.unsqueeze(-1) >> k) & 1).to(dtype)  # (B,S,2,R,W,N)
    t0 = t1 = 0.0
    for s, sign in ((0, 1.0), (1, -1.0)):
        pos = ((sign * frame.gamma) / math.pi + 0.5).clamp(0.0, 1.0) * g
        i = pos.floor().clamp(max=g - 1)
        f = (pos - i).unsqueeze(-1).unsqueeze(-1)
        i = i.to(torch.int64)
        rows = table[i] + f * (table[i + 1] - table[i])  # (B,S,R,W,N+1,2)
        part = (bits[:, :, s].unsqueeze(-1) * rows[..., :-1, :]).sum(dim=-2)
        cut_row = rows.gather(-2, cut[:, :, s].unsqueeze(-1).unsqueeze(-1).expand(*cut[:, :, s].shape, 1, 2)).squeeze(-2)
        part = part + straddle[:, :, s].unsqueeze(-1) * cut_row
        t0 = t0 + sign * part[..., 0]
        t1 = t1 + part[..., 1]
    return t0, t1


# ---------------------------------------------------------------------------------------------- one chunk
def run_chunk(texture: Texture, back: Optional[Texture], z, normal, valid, k, dir_noise, step_noise, r0: int,
              height: int, block_rows: Optional[int], opts: ScanOptions, directions: Optional[torch.Tensor] = None):
    """Visibility ``(B,1,R,W)`` and bent normal (or ``None``) of rows ``r0..r0+R``:
    :func:`chunk_frame` then :func:`scan_chunk`.

    ``z, normal, valid`` are those rows; ``dir_noise, step_noise`` broadcast to them;
    ``directions`` is :func:`sector_directions` (the bitmask's bent normal).
    """
    frame = chunk_frame(z, normal, k, dir_noise, r0, height, opts)
    return scan_chunk(texture, back, frame, k, normal, valid, step_noise, r0, block_rows, opts, directions)


def chunk_frame(z, normal, k, dir_noise, r0: int, height: int, opts: ScanOptions) -> SliceFrame:
    """The slice geometry of rows ``r0..r0+R`` (one pass over the chunk's pixels and slices)."""
    b, _, rows, w = z.shape
    fx, fy = k[:, 0, 0].view(b, 1, 1, 1), k[:, 1, 1].view(b, 1, 1, 1)
    rays = pixel_rays(k, height, w, rows=(r0, r0 + rows))
    return slice_frame(z, normal, rays, fx, fy, dir_noise, r0, height, opts)


def scan_chunk(texture: Texture, back: Optional[Texture], frame: SliceFrame, k, normal, valid, step_noise, r0: int,
               block_rows: Optional[int], opts: ScanOptions, directions: Optional[torch.Tensor] = None):
    """The horizon search and the slice integral of a chunk. The scan runs over blocks of
    ``block_rows`` rows (``None``: all at once), which bounds the size of every per-sample temporary
    in eager mode."""
    b, _, rows, _ = normal.shape
    fxy = (k[:, 0, 0].view(b, 1, 1, 1), k[:, 1, 1].view(b, 1, 1, 1))
    step_noise = step_noise.unsqueeze(2)  # (B|1,1,1,R|1,W|1)
    if block_rows is None:  # (compiled: no Python control flow on the chunk's size)
        state = scan_rows(texture, back, frame, step_noise, fxy, r0, opts)
    else:
        states = []
        for q0 in range(0, rows, block_rows):
            q1 = min(q0 + block_rows, rows)
            states.append(scan_rows(texture, back, _narrow_rows(frame, q0, q1, rows), _narrow_rows(step_noise, q0, q1, rows),
                                    fxy, r0 + q0, opts))
        state = states[0] if len(states) == 1 else _cat_rows(states)
    if opts.occlusion == "bitmask":
        visibility, bent = integrate_bitmask(state, frame, normal, valid, opts, directions)
        if opts.slices_out:
            return ChunkOutput(visibility, bent, *slice_record(frame, frame.low + state.lift, state.sectors, opts))
        return ChunkOutput(visibility, bent)
    horizon = state if opts.thickness > 0 else frame.low + state.clamp_min(0.0)
    visibility, bent = integrate_horizon(horizon, frame, normal, valid, opts)
    if opts.slices_out:
        return ChunkOutput(visibility, bent, *slice_record(frame, horizon, None, opts))
    return ChunkOutput(visibility, bent)


class ChunkOutput(NamedTuple):
    """What a chunk of rows yields: its visibility ``(B,1,R,W)`` and bent normal (or ``None``), and
    with ``opts.slices_out`` its slice record (:func:`slice_record`)."""

    visibility: torch.Tensor
    bent_normal: Optional[torch.Tensor]
    tangent: Optional[torch.Tensor] = None
    horizon: Optional[torch.Tensor] = None
    sectors: Optional[torch.Tensor] = None
    transfer: Optional[torch.Tensor] = None  # (B,9,R,W), the kernel's (``opts.transfer``)


def slice_record(frame: SliceFrame, horizon: torch.Tensor, sectors: Optional[torch.Tensor], opts: ScanOptions) -> tuple:
    """``(tangent, horizon, sectors)`` (the fields :class:`ChunkOutput` names): each slice's visibility as :class:`torchocc.gtao.SliceVisibility` holds it (docs/gtso.md,
    "Specular occlusion from the slices"): the first slice's tangent ``(B,3,R,W)``, then per half
    slice ``(B,2S,R,W)``, the + sides of slices ``0..S-1`` followed by their − sides (in azimuth
    order around V): the horizon as its cumulative measure :func:`side_measure` (1 where nothing
    rose above the tangent plane) and, for the bitmask, the occupied sectors."""
    if frame.measure_sin2 is None:  # the horizon model: the measure's factors, as the bitmask has them
        factors = _measure_factors(frame.gamma, frame.sin_g, frame.cos_g, frame.low, opts.weighting, _tiny(horizon.dtype))
        frame = frame._replace(measure_sin2=factors[0], measure_arc=factors[1])
    edge = torch.where(horizon > frame.low, side_measure(horizon, frame, opts), torch.ones_like(horizon))

    def halves(x):
        return None if x is None else x.transpose(1, 2).flatten(1, 2)

    return frame.tangent[:, 0], halves(edge), halves(sectors)


def _cat_rows(states: list):
    """Concatenate per-block scan states (tensors or :class:`BitmaskState`) along the rows."""
    if isinstance(states[0], BitmaskState):
        return BitmaskState(*(None if parts[0] is None else torch.cat(parts, dim=-2) for parts in zip(*states)))
    return torch.cat(states, dim=-2)


def _narrow_rows(x, q0: int, q1: int, rows: int):
    """Rows ``q0..q1`` of every per-row tensor of a :class:`SliceFrame` (or of one tensor)."""
    if isinstance(x, SliceFrame):
        return SliceFrame(*(_narrow_rows(t, q0, q1, rows) for t in x))
    if x is None or x.shape[-2] != rows or (q0 == 0 and q1 == rows):
        return x
    return x.narrow(-2, q0, q1 - q0)


def scan_rows(texture: Texture, back: Optional[Texture], frame: SliceFrame, step_noise, fxy, r0: int,
              opts: ScanOptions) -> torch.Tensor:
    """The horizon search of the rows of ``frame`` (starting at image row ``r0``), one step at a time
    on every pixel, slice and side (Algorithm 1, lines 12-17), reduced to the horizon model's
    ``max weight (cos - low)`` (or its thickness-relaxed horizon), or to the bitmask."""
    state, prev_t = None, None
    rows, w = frame.reach.shape[-2:]
    # the pixels' coordinates, shared by every step and by both layers (framed alike)
    base = _grid_base(texture, rows, w, r0, frame.reach.dtype, frame.reach.device)
    if opts.occlusion == "horizon" and opts.thickness > 0:
        state = frame.low
    if opts.occlusion == "bitmask":
        state = bitmask_start(frame, texture, base, opts)
    for j in range(opts.step_count):
        t = sample_distance(frame, step_noise, j, opts)
        positions = sample_grid(*base, t, frame, opts.flat_reads)
        samples = sample_cosines(frame, texture, t, fxy, base, positions, opts)
        if opts.occlusion == "bitmask":
            back_iz = _read_back(back, positions, opts, samples) if back is not None else None
            state = reduce_bitmask(samples, frame, back_iz, state, footprint(frame, step_noise, j, t, opts), opts)
        elif opts.thickness > 0:
            state, prev_t = reduce_horizon_thickness(samples, frame, state, prev_t, opts)
        else:
            state = reduce_horizon(samples, frame.low, state)
    return state


def footprint(frame: SliceFrame, step_noise: torch.Tensor, j: int, t: torch.Tensor, opts: ScanOptions) -> tuple:
    """The screen interval ``(below, above)`` pixels around step ``j`` (at distance ``t``) that its
    slab stands for: from the midpoint to the previous step (never back over the pixel itself) to
    the midpoint to the next (:func:`reduce_bitmask`'s ``span``)."""
    below = (t - sample_distance(frame, step_noise, j - 0.5, opts)).clamp(0.0, None).minimum(t - 1.0).clamp_min(0.0)
    return below, sample_distance(frame, step_noise, j + 0.5, opts) - t


def _read_back(back: Texture, positions, opts: ScanOptions, samples: Optional[Samples] = None) -> torch.Tensor:
    """The second layer's inverse depth at the samples' ``positions`` (:func:`sample_grid`; the two
    layers are framed alike), <= 0 where it has no surface. Beyond the image's border
    (``off_screen="extend"``) it is read at the border, and with the ``samples`` continued there
    (:func:`sample_cosines`), it keeps the border's depth gap (view z) behind the continued front.
    Plane reads (``depth_sampling="plane"``) take the layer at the front's texel and keep its gap
    behind the front there, inside the image too."""
    beyond = None
    if opts.off_screen == "extend":
        positions, beyond = onto_image(back, positions, opts.depth_sampling == "nearest")
    # (plane reads take the second layer's nearest texel, the one whose front they read)
    value = read_texture(back, *positions, opts.depth_sampling in ("nearest", "plane"), opts.flat_reads)
    if opts.depth_sampling == "bilinear":
        value = torch.where(value > 0, 1.0 / torch.where(value > 0, value, 1.0), -1.0)
    plane = samples is not None and samples.texel_iz is not None
    if plane or (samples is not None and samples.border_iz is not None):
        # the layer's depth gap behind the continued front: plane reads take it at the read texel's
        # centre (a plane and a layer parallel to it stay so at every read, beyond the border too),
        # the others at the border for the reads beyond it
        ref = samples.texel_iz if plane else samples.border_iz
        keep = (value > 0) & (ref > 0) & (samples.iz > 0)
        if not plane:
            keep = keep & ((beyond[0] != 0) | (beyond[1] != 0))
        one = torch.ones_like(value)
        gap = 1.0 / torch.where(keep, value, one) - 1.0 / torch.where(keep, ref, one)
        value = torch.where(keep, 1.0 / (1.0 / torch.where(keep, samples.iz, one) + gap), value)
    return value
