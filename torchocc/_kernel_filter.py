"""The 4x4 edge-aware filter (:func:`torchocc.resample.tile_filter`) as one per-pixel Dr.Jit kernel
(docs/kernel.md, "The 4x4 filter").

One lane a pixel, lanes in row-major order, so that a tap's reads of neighbouring lanes fall on
neighbouring addresses. Each tap reads its pixel's depth and normal in one packet gather from a
texel-interleaved guide ``(z, nx, ny, nz)`` (``z = -1`` off the surfaces), computes the joint
bilateral weight once, and adds it times each channel's value, gathered from the values' own
planes. Taps beyond the image read a clamped pixel and weigh nothing. The results are scattered
into a torch buffer that Dr.Jit maps. :func:`torchocc.resample._tile_filter_rows`, the tensor-op
version, stays the reference and the differentiable path (tests/test_pipeline.py holds the two
equal).
"""

from __future__ import annotations

from typing import Optional

import torch

from ._kernel import _backend, _run
from .camera import valid_depth

__all__ = ["tile_filter_rows"]


def tile_filter_rows(values: torch.Tensor, depth: torch.Tensor, normal: Optional[torch.Tensor], size: int,
                     depth_sigma: float, normal_power: float, lo: int) -> torch.Tensor:
    """What :func:`torchocc.resample._tile_filter_rows` computes (the same arguments; ``values``,
    ``depth`` and ``normal`` of one float dtype, float32 or float64), in the kernel."""
    dr, tp = _backend(values.device, values.dtype)
    b, c, h, w = values.shape
    valid = valid_depth(depth)
    guide = values.new_empty(b, h, w, 4)
    guide[..., 0].copy_(torch.where(valid, depth, -1.0)[:, 0])
    if normal is not None:
        guide[..., 1:].copy_(normal.permute(0, 2, 3, 1))
    else:
        guide[..., 1:].zero_()
    flat_values = values.contiguous().reshape(-1)
    out = values.new_empty(c, b, h, w)
    if values.device.type == "cuda":  # the buffers were written on torch's stream; Dr.Jit has its own
        torch.cuda.current_stream(values.device).synchronize()
    targets = [tp.F(out[i].reshape(-1)) for i in range(c)]
    args = dict(guide=tp.F(guide.reshape(-1)), values=tp.F(flat_values), w=w, h=h, c=c, size=size, lo=lo,
                sigma=float(depth_sigma), power=float(normal_power), with_normal=normal is not None)
    _run(dr, lambda: _kernel(dr, tp, args, targets, b * h * w), targets)
    return out.permute(1, 0, 2, 3)


def _power(dr, x, exponent: float):
    """``x ** exponent``, by repeated squaring for small integer exponents in the order that
    :func:`torchocc.resample._power` multiplies (the same rounding), else ``dr.power``."""
    if float(exponent).is_integer() and 0 <= exponent <= 64:
        n, result, base = int(exponent), None, x
        while n:
            if n & 1:
                result = base if result is None else result * base
            n >>= 1
            if n:
                base = base * base
        return result
    return dr.power(x, exponent)


def _kernel(dr, tp, a: dict, targets: list, n_lanes: int) -> None:
    F, U = tp.F, tp.U
    I32 = dr.int32_array_t(U)
    size, lo = a["size"], a["lo"]
    width = dr.opaque(U, a["w"])
    plane = dr.opaque(U, a["w"] * a["h"])
    wi, hi = dr.opaque(I32, a["w"]), dr.opaque(I32, a["h"])
    idx = dr.arange(U, n_lanes)
    bi = idx // plane
    rest = idx - bi * plane
    y = rest // width
    x = rest - y * width
    yi, xi = I32(y), I32(x)
    guide, values = a["guide"], a["values"]
    # the image's first guide texel and first value (of channel 0): the values are (B, C, H, W)
    guide_base, value_base = bi * plane, bi * (plane * a["c"])
    centre = dr.gather(tp.F4, guide, idx)
    zc = centre.x
    inv_scale = dr.rcp(dr.opaque(F, a["sigma"]) * dr.maximum(zc, 1e-12))
    # each window row's first texel index and whether it is inside the image, each column's likewise
    rows, row_in = [], []
    for dy in range(size):
        yy = yi + (dy - lo)
        row_in.append((yy >= 0) & (yy < hi))
        rows.append(U(dr.clip(yy, 0, hi - 1)) * width)
    cols, col_in = [], []
    for dx in range(size):
        xx = xi + (dx - lo)
        col_in.append((xx >= 0) & (xx < wi))
        cols.append(U(dr.clip(xx, 0, wi - 1)))
    acc = [F(0.0) for _ in range(a["c"])]
    weight_sum = F(0.0)
    for dy in range(size):
        for dx in range(size):
            tap = rest if dy == lo and dx == lo else rows[dy] + cols[dx]  # the pixel in its image
            if dy == lo and dx == lo:
                g, inside = centre, None
            else:
                g = dr.gather(tp.F4, guide, guide_base + tap)
                inside = row_in[dy] & col_in[dx]
            t = (g.x - zc) * inv_scale
            weight = dr.exp(-(t * t))
            if a["with_normal"] and a["power"] != 0:
                cos = dr.maximum(centre.y * g.y + centre.z * g.z + centre.w * g.w, 0.0)
                weight = weight * _power(dr, cos, a["power"])
            on_surface = g.x > 0
            weight = dr.select(on_surface if inside is None else inside & on_surface, weight, 0.0)
            weight_sum += weight
            for ch in range(a["c"]):
                acc[ch] = dr.fma(weight, dr.gather(F, values, value_base + tap + ch * plane), acc[ch])
    keep = (weight_sum > 1e-12) & (zc > 0)
    weight_sum = dr.maximum(weight_sum, 1e-12)
    for ch, target in enumerate(targets):
        own = dr.gather(F, values, value_base + rest + ch * plane)
        # a division, as the tensor ops divide: a constant image then stays that constant to the bit
        dr.scatter(target, dr.select(keep, acc[ch] / weight_sum, own), idx)
