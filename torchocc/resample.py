"""Resolution and spatial-filter stages of the production path (paper §6): depth-aware
downsample, the 4x4 edge-aware filter over the noise tile, and the depth-aware upsample back to
full resolution.

Why custom kernels and not ``kornia.filters.joint_bilateral_blur``: kornia's bilateral filters
require odd, centred kernels, and a 4x4 noise tile is gathered exactly once only by an even
4x4 window (any 4x4 window holds each of the 16 tile positions once; a 5x5 window double-counts
9 of them, biasing toward those directions). The weights are those of a joint bilateral
filter: a spatial term and a depth (and normal) similarity term.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ._blocks import in_row_blocks
from ._checks import InputError, _is_compiling
from ._kernel import use_kernel
from .camera import channel_norm, scale_intrinsics, valid_depth
from .options import DOWNSAMPLE_MODES, GTAO_OPTIONS, PIPELINE_OPTIONS, defaults

_P = defaults(PIPELINE_OPTIONS)  # every default of this module is the options table's
_BACKEND = GTAO_OPTIONS["backend"]  # tile_filter's backend is gtao's option of that name

__all__ = ["DOWNSAMPLE_MODES", "downsample_gbuffer_tensors", "downsample_back_depth", "downsample_roughness", "tile_filter", "depth_aware_upsample"]



def _blocks(x: torch.Tensor, factor: int) -> torch.Tensor:
    """(B,C,H,W) -> (B,C,h,w,factor*factor) blocks (cropping rows/columns that do not fill a block)."""
    b, c, h, w = x.shape
    hh, ww = h // factor, w // factor
    x = x[:, :, : hh * factor, : ww * factor]
    x = x.reshape(b, c, hh, factor, ww, factor).permute(0, 1, 2, 4, 3, 5)
    return x.reshape(b, c, hh, ww, factor * factor)


def downsample_gbuffer_tensors(depth: torch.Tensor, normal: torch.Tensor, intrinsics: torch.Tensor, factor: int,
                               mode: str = _P["downsample"]):
    """Downsample depth, normals and intrinsics by an integer ``factor``.

    Modes (compared against the mesh ground truth in ``scripts/pipeline_report.py``):

    * ``nearest``: the texel nearest each low-resolution pixel centre (its top-left for even
      factors); the intrinsics are shifted so that texel's position is exact.
    * ``mean_inv``: the mean of ``1/z`` over the block's surface texels (planes stay exact at
      the block centre) and the normalised mean normal; background only when the block has none.
    * ``min`` / ``max``: the nearest / farthest texel of each block (and its normal), placed at
      the block centre (an error of up to half a full-resolution pixel).

    Returns ``(depth, normal, intrinsics)`` at ``(H // factor, W // factor)``.
    """
    PIPELINE_OPTIONS["downsample"].check(mode, "downsample")
    PIPELINE_OPTIONS["resolution"].check(factor, "resolution")
    if factor == 1:
        return depth, normal, intrinsics
    k_low = scale_intrinsics(intrinsics, factor)
    if mode == "nearest":
        o = (factor - 1) // 2
        # the chosen texel sits at u = j*factor + o (full res) = j + (o + 0.5)/factor - 0.5 (low res)
        shift = (o + 0.5) / factor - 0.5
        k_low = k_low.clone()
        k_low[..., 0, 2] = k_low[..., 0, 2] - shift
        k_low[..., 1, 2] = k_low[..., 1, 2] - shift
        return _centre_texels(depth, factor), _centre_texels(normal, factor), k_low
    valid = valid_depth(depth)
    z = torch.where(valid, depth, torch.zeros_like(depth))
    zb = _blocks(z, factor)
    vb = _blocks(valid.to(depth.dtype), factor)
    nb = _blocks(normal, factor)
    any_valid = vb.sum(-1) > 0
    if mode == "mean_inv":
        d = _mean_inverse_depth(zb, vb)
        n = (nb * vb).sum(-1)
        n = n / channel_norm(n).clamp_min(1e-12)
        return d, n, k_low
    big = torch.finfo(depth.dtype).max
    key = torch.where(vb > 0, zb, torch.full_like(zb, big if mode == "min" else -1.0))
    idx = key.argmin(-1, keepdim=True) if mode == "min" else key.argmax(-1, keepdim=True)
    d = torch.gather(zb, -1, idx)[..., 0]
    d = torch.where(any_valid, d, torch.zeros_like(d))
    n = torch.gather(nb, -1, idx.expand(-1, 3, -1, -1, -1))[..., 0]
    return d, n, k_low


def downsample_back_depth(back_depth: torch.Tensor, factor: int, mode: str = _P["downsample"]) -> torch.Tensor:
    """Downsample a second depth layer (``GBuffer.back_depth``) like :func:`downsample_gbuffer_tensors`
    does the first: the same texel for ``nearest``; otherwise the mean of ``1/z`` over the block's
    texels that have a second surface (0 where none has). GTAO keeps a second layer only where it
    lies behind the first, so a block whose layers disagree falls back to the object thickness."""
    if factor == 1:
        return back_depth
    if mode == "nearest":
        return _centre_texels(back_depth, factor)
    valid = valid_depth(back_depth)
    zb = _blocks(torch.where(valid, back_depth, torch.zeros_like(back_depth)), factor)
    return _mean_inverse_depth(zb, _blocks(valid.to(back_depth.dtype), factor))


def _centre_texels(x: torch.Tensor, factor: int) -> torch.Tensor:
    """Per block of ``factor x factor`` texels, the one nearest its centre (index ``(factor-1)//2``)."""
    o = (factor - 1) // 2
    return x[:, :, o::factor, o::factor][:, :, : x.shape[2] // factor, : x.shape[3] // factor].contiguous()


def downsample_roughness(roughness: torch.Tensor, depth: torch.Tensor, factor: int) -> torch.Tensor:
    """The mean roughness of each block's surface texels (0.5 where the block has none: background,
    where nothing reads it)."""
    if factor == 1:
        return roughness
    vb = _blocks(valid_depth(depth).to(roughness.dtype), factor)
    total = (_blocks(roughness, factor) * vb).sum(-1)
    count = vb.sum(-1)
    return torch.where(count > 0, total / count.clamp_min(1), torch.full_like(total, 0.5))


def _mean_inverse_depth(zb: torch.Tensor, vb: torch.Tensor) -> torch.Tensor:
    """Depth of the mean ``1/z`` over each block's surface texels (``zb`` depths and ``vb`` 0/1
    surface flags per block, :func:`_blocks`); 0 (background) where the block has none."""
    inv = torch.where(vb > 0, 1.0 / torch.where(vb > 0, zb, torch.ones_like(zb)), torch.zeros_like(zb))
    mean_inv = inv.sum(-1) / vb.sum(-1).clamp_min(1)
    return torch.where(vb.sum(-1) > 0, 1.0 / mean_inv.clamp_min(1e-30), torch.zeros_like(mean_inv))


def _power(x: torch.Tensor, exponent: float, in_place: bool = True) -> torch.Tensor:
    """``x ** exponent`` in place (``in_place=False``: the same products out of place, for autograd),
    by repeated squaring for small integer exponents (the filter's default 8 is three squarings
    instead of a pow per pixel)."""
    if float(exponent).is_integer() and 0 <= exponent <= 64:
        n = int(exponent)
        if n == 0:
            return x.fill_(1.0) if in_place else torch.ones_like(x)
        result = None
        base = x
        while n:
            if n & 1:  # the first factor is taken as it is (x itself, or a square made below)
                result = base if result is None else (result.mul_(base) if in_place else result * base)
            n >>= 1
            if n:
                base = base * base
        return result
    return x.pow_(exponent) if in_place else x.pow(exponent)


def tile_filter(
    values: torch.Tensor,
    depth: torch.Tensor,
    normal: torch.Tensor | None = None,
    *,
    size: int = 4,
    depth_sigma: float = _P["spatial_depth_sigma"],
    normal_power: float = _P["spatial_normal_power"],
    shift: int | torch.Tensor = 0,
    backend: str = _BACKEND.default,
) -> torch.Tensor:
    """Edge-aware ``size x size`` average (joint bilateral with depth and normal guidance).

    Each output pixel averages the ``size x size`` window starting ``size//2 - shift`` pixels up
    and left of it (``shift`` alternates the window's placement, as the paper does every other
    frame; an int, or a ``(B,)`` tensor with one shift per batch element). Weights:
    ``exp(-(Δz / (depth_sigma z))^2) * max(n·n', 0)^normal_power``; pixels off the image or on
    background get weight 0. ``values`` is ``(B,C,H,W)``. ``backend`` chooses what computes it, as
    gtao's option of that name does (float32 and float64 values in the kernel; values that require
    grad on the torch path).
    """
    _BACKEND.check(backend, "backend", "tile_filter: ")
    if isinstance(shift, torch.Tensor):
        shifts = shift.reshape(-1).long().tolist()
        if len(shifts) not in (1, values.shape[0]):
            raise InputError(f"tile_filter: shift has {len(shifts)} values for a batch of {values.shape[0]}")
        if len(set(shifts)) == 1:
            shift = shifts[0]
        else:  # one filter per distinct shift, each batch element taking its own
            out = values.clone()
            for s in sorted(set(shifts)):
                idx = torch.tensor([i for i, v in enumerate(shifts) if v == s], device=values.device)
                out[idx] = tile_filter(values[idx], depth[idx], None if normal is None else normal[idx], size=size,
                                       depth_sigma=depth_sigma, normal_power=normal_power, shift=s, backend=backend)
            return out
    b, c, h, w = values.shape
    lo = size // 2 - shift
    kernel = _filter_in_kernel(backend, values, depth, normal)
    if kernel:
        from . import _kernel_filter

        depth = depth.to(values.dtype)
        normal = None if normal is None else normal.to(values.dtype)
    rows_fn = _kernel_filter.tile_filter_rows if kernel else _tile_filter_rows

    def rows_of(a: int, e: int) -> torch.Tensor:
        return rows_fn(values[:, :, a:e], depth[:, :, a:e], None if normal is None else normal[:, :, a:e],
                       size, depth_sigma, normal_power, lo)

    # the torch path in blocks of rows, each with the window's rows above and below it: the per-tap
    # temporaries then stay in cache (faster) and small (at 3840x2160 each would be 33 MB a plane);
    # traced, in one block (the loop would unroll into the graph); the kernel has no temporaries
    rows = h if _is_compiling() or kernel else _FILTER_BLOCK // max(b * w, 1)
    return in_row_blocks(rows_of, h, rows, lo, size - 1 - lo, like=values)


def tile_filter_parts(parts: list, depth: torch.Tensor, normal: torch.Tensor | None = None, *, size: int = 4,
                      shift: int | torch.Tensor = 0, backend: str = _BACKEND.default, clamp_first: bool = False) -> list:
    """:func:`tile_filter` of several ``(B, C_i, H, W)`` tensors of one dtype as if concatenated
    along the channels (the window's weights are the same for all), at the default sigma and power:
    their filtered tensors. The kernel reads each where it is; the torch path concatenates them.
    ``clamp_first``: the first filtered tensor clamped into [0, 1] (in the kernel, as it is written)."""
    if isinstance(shift, torch.Tensor) and len(set(shift.reshape(-1).tolist())) == 1:
        shift = int(shift.reshape(-1)[0])
    if isinstance(shift, int) and _filter_in_kernel(backend, parts[0], depth, normal):
        from . import _kernel_filter

        return _kernel_filter.tile_filter_parts(
            list(parts), depth.to(parts[0].dtype), None if normal is None else normal.to(parts[0].dtype), size,
            _P["spatial_depth_sigma"], _P["spatial_normal_power"], size // 2 - shift, clamp_first=clamp_first)
    values = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
    values = tile_filter(values, depth, normal, size=size, shift=shift, backend=backend)
    out = list(torch.split(values, [x.shape[1] for x in parts], dim=1))
    if clamp_first:
        out[0] = out[0].clamp(0.0, 1.0)
    return out


# pixels (of the whole batch) per block of rows of tile_filter's torch path
_FILTER_BLOCK = 1 << 18


def _filter_in_kernel(backend: str, values: torch.Tensor, depth: torch.Tensor, normal) -> bool:
    """Whether :func:`tile_filter` runs in its kernel: float32 or float64 values, the guides on
    their device, and what gtao's ``backend`` decides for them (docs/kernel.md)."""
    if backend == "torch" or values.numel() == 0:
        return False
    if values.dtype not in (torch.float32, torch.float64):
        if backend == "kernel":
            raise InputError(f"tile_filter: backend='kernel' filters float32 or float64 values, not {values.dtype}")
        return False
    if any(x is not None and x.device != values.device for x in (depth, normal)):
        return False
    return use_kernel(backend, False, values, depth, normal, caller="tile_filter", what="the 4x4 filter")


def _tile_filter_rows(values, depth, normal, size: int, depth_sigma: float, normal_power: float, lo: int) -> torch.Tensor:
    """:func:`tile_filter` of the given rows, the rows beyond them off the image."""
    b, c, h, w = values.shape
    valid = valid_depth(depth)
    z = torch.where(valid, depth, torch.zeros_like(depth))
    hi = size - 1 - lo
    pad = (lo, hi, lo, hi)
    vp = F.pad(values, pad)
    zp = F.pad(z, pad)
    okp = F.pad(valid.to(values.dtype), pad)
    np_ = F.pad(normal, pad) if normal is not None else None
    acc = torch.zeros_like(values)
    wsum = torch.zeros_like(z)
    inv_scale = 1.0 / (depth_sigma * z.clamp_min(1e-12))
    # where autograd records (an input requires grad), the same arithmetic out of place: in place,
    # the weights overwrote what their backward needs
    tracked = torch.is_grad_enabled() and any(x is not None and x.requires_grad for x in (values, depth, normal))
    for dy in range(size):
        for dx in range(size):
            zs = zp[:, :, dy : dy + h, dx : dx + w]
            ok = okp[:, :, dy : dy + h, dx : dx + w]
            if tracked:
                t = (zs - z) * inv_scale
                wgt = torch.exp(-(t * t)) * ok
            else:
                t = (zs - z).mul_(inv_scale)
                wgt = t.mul_(t).neg_().exp_().mul_(ok)
            if np_ is not None:
                ns = np_[:, :, dy : dy + h, dx : dx + w]
                cos = torch.addcmul(torch.addcmul(normal[:, 0:1] * ns[:, 0:1], normal[:, 1:2], ns[:, 1:2]),
                                    normal[:, 2:3], ns[:, 2:3])
                if tracked:
                    wgt = wgt * _power(cos.clamp_min(0.0), normal_power, in_place=False)
                else:
                    wgt.mul_(_power(cos.clamp_min_(0.0), normal_power))
            if tracked:
                acc = torch.addcmul(acc, wgt, vp[:, :, dy : dy + h, dx : dx + w])
                wsum = wsum + wgt
            else:
                acc.addcmul_(wgt, vp[:, :, dy : dy + h, dx : dx + w])
                wsum.add_(wgt)
    out = acc / wsum.clamp_min(1e-12)
    return torch.where((wsum > 1e-12) & valid, out, values)


def depth_aware_upsample(
    values: torch.Tensor,
    depth_low: torch.Tensor,
    depth_full: torch.Tensor,
    factor: int,
    *,
    depth_sigma: float = _P["upsample_depth_sigma"],
) -> torch.Tensor:
    """Upsample ``(B,C,h,w)`` low-resolution values to the full-resolution depth's size.

    Each full-resolution pixel blends its 2x2 nearest low-resolution pixels with bilinear
    weights times a depth similarity ``exp(-(Δz / (depth_sigma z))^2)``; where all four differ
    in depth (a thin feature lost by the downsample) it takes the closest-depth one.
    """
    if factor == 1:
        return values
    b, c, h, w = values.shape
    H, W = depth_full.shape[2], depth_full.shape[3]
    dtype, device = values.dtype, values.device
    # low-resolution coordinates of the full-resolution pixel centres
    u = (torch.arange(W, device=device, dtype=dtype) + 0.5) / factor - 0.5
    v = (torch.arange(H, device=device, dtype=dtype) + 0.5) / factor - 0.5
    u = u.clamp(0, w - 1)
    v = v.clamp(0, h - 1)
    x0 = torch.floor(u).clamp(max=max(w - 2, 0)).long()
    y0 = torch.floor(v).clamp(max=max(h - 2, 0)).long()
    fx = (u - x0.to(dtype)).view(1, 1, 1, W)
    fy = (v - y0.to(dtype)).view(1, 1, H, 1)
    x1 = (x0 + 1).clamp(max=w - 1)
    y1 = (y0 + 1).clamp(max=h - 1)
    zf = torch.where(valid_depth(depth_full), depth_full, torch.zeros_like(depth_full))
    zl = torch.where(valid_depth(depth_low), depth_low, torch.zeros_like(depth_low))
    acc = torch.zeros(b, c, H, W, dtype=dtype, device=device)
    wsum = torch.zeros(b, 1, H, W, dtype=dtype, device=device)
    best = torch.zeros(b, c, H, W, dtype=dtype, device=device)
    best_err = torch.full((b, 1, H, W), float("inf"), dtype=dtype, device=device)
    for yi, wy in ((y0, 1 - fy), (y1, fy)):
        for xi, wx in ((x0, 1 - fx), (x1, fx)):
            vals = values[:, :, yi][:, :, :, xi]
            zs = zl[:, :, yi][:, :, :, xi]
            rel = (zs - zf).abs() / zf.clamp_min(1e-12)
            wgt = wx * wy * torch.exp(-(rel / depth_sigma) ** 2) * (zs > 0).to(dtype)
            acc = acc + wgt * vals
            wsum = wsum + wgt
            closer = (rel < best_err) & (zs > 0)
            best = torch.where(closer, vals, best)
            best_err = torch.where(closer, rel, best_err)
    out = torch.where(wsum > 1e-6, acc / wsum.clamp_min(1e-12), best)
    # background pixels: plain bilinear (their value is 1 for visibility anyway)
    bilinear = F.interpolate(values, size=(H, W), mode="bilinear", align_corners=False)
    return torch.where(zf > 0, out, bilinear)
