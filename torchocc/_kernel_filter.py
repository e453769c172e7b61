"""The 4x4 edge-aware filter (:func:`torchocc.resample.tile_filter`) as one Dr.Jit kernel
(docs/kernel.md, "The 4x4 filter").

One lane filters four horizontally adjacent pixels (a *quad*, starting at a column that is a
multiple of four). The window rows of a quad span a few aligned quads of each plane, so a lane
reads every plane it needs (the depth, the three normal components, each value channel) by packet
gathers of four floats straight from the tensors' own ``(B, C, H, W)`` memory, which Dr.Jit maps
without a copy: no interleaved or padded copy of the image exists. Which of a packet's floats is a
given tap of a given pixel of the quad is known when the kernel is traced, so picking them costs
nothing. Per window row, the lane computes the joint bilateral weights of its four pixels once and
adds them times each channel's values; the results leave as one packet scatter per channel. Taps
beyond the image read a clamped quad and weigh nothing.

:func:`torchocc.resample._tile_filter_rows`, the tensor-op version, stays the reference and the
differentiable path (tests/test_kernel.py holds the two equal).
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F

from ._kernel import _backend, _run

__all__ = ["tile_filter_rows"]

QUAD = 4  # pixels a lane filters (the packet width)


def tile_filter_rows(values: torch.Tensor, depth: torch.Tensor, normal: Optional[torch.Tensor], size: int,
                     depth_sigma: float, normal_power: float, lo: int) -> torch.Tensor:
    """What :func:`torchocc.resample._tile_filter_rows` computes (the same arguments; ``values``,
    ``depth`` and ``normal`` of one float dtype, float32 or float64), in the kernel."""
    return tile_filter_parts([values], depth, normal, size, depth_sigma, normal_power, lo)[0]


def tile_filter_parts(parts: list, depth: torch.Tensor, normal: Optional[torch.Tensor], size: int,
                      depth_sigma: float, normal_power: float, lo: int, clamp_first: bool = False) -> list:
    """:func:`tile_filter_rows` of several ``(B, C_i, H, W)`` tensors at once, as if concatenated
    along the channels (one set of weights), without the concatenated copy: their filtered tensors.
    ``clamp_first``: the first part's channels clamped into [0, 1] as they are written (what a
    ``clamp(0, 1)`` of that output gives, with no torch pass after the kernel)."""
    dr, tp = _backend(depth.device, parts[0].dtype)
    b, _, h, w = depth.shape
    w4 = -(-w // QUAD) * QUAD
    planes = list(parts) + [depth] + ([normal] if normal is not None else [])
    if w4 != w:  # rows of whole quads: pad with pixels off the surfaces (depth 0), which weigh nothing
        planes = [F.pad(x, (0, w4 - w)) for x in planes]
    planes = [x.contiguous() for x in planes]
    outs = [x.new_empty(x.shape[1], b, h, w4) for x in parts]
    if depth.device.type == "cuda":  # torch wrote the inputs on its stream; Dr.Jit runs on its own
        torch.cuda.current_stream(depth.device).synchronize()
    targets = [tp.F(out[i].reshape(-1)) for out in outs for i in range(out.shape[0])]
    # each channel as (its tensor's array, its plane in that tensor, that tensor's planes per image)
    arrays = [tp.F(x.reshape(-1)) for x in planes[:len(parts)]]
    channels = [(arrays[j], i, x.shape[1]) for j, x in enumerate(parts) for i in range(x.shape[1])]
    args = dict(channels=channels, depth=tp.F(planes[len(parts)].reshape(-1)),
                normal=tp.F(planes[len(parts) + 1].reshape(-1)) if normal is not None else None,
                h=h, w=w4, size=size, lo=lo, sigma=float(depth_sigma), power=float(normal_power),
                clamped=parts[0].shape[1] if clamp_first else 0)
    _run(dr, lambda: _kernel(dr, tp, args, targets, b * h * (w4 // QUAD)), targets)
    outs = [out.permute(1, 0, 2, 3) for out in outs]
    return outs if w4 == w else [out[..., :w] for out in outs]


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
    Fl, U = tp.F, tp.U
    I32 = dr.int32_array_t(U)
    size, lo, c = a["size"], a["lo"], len(a["channels"])
    h, quads = a["h"], a["w"] // QUAD
    h_u, quads_u = dr.opaque(U, h), dr.opaque(U, quads)
    h_i, quads_i = dr.opaque(I32, h), dr.opaque(I32, quads)
    idx = dr.arange(U, n_lanes)
    row = idx // quads_u  # (image, row) of the quad
    q = idx - row * quads_u
    bi = row // h_u
    y = row - bi * h_u
    yi, qi = I32(y), I32(q)
    # the window of a quad's pixel i covers the columns x0 + i - lo ... x0 + i - lo + size - 1 (x0 =
    # QUAD q): the quads from q + first to q + last; column offset o from x0 is element o - QUAD first
    first, last = (-lo) // QUAD, (QUAD - 1 + size - 1 - lo) // QUAD
    spans = [qi + k for k in range(first, last + 1)]
    span_quads = [U(dr.clip(s, 0, quads_i - 1)) for s in spans]

    def row_of(array, plane: int, planes_per_image: int, yy):
        """The floats of image rows ``yy`` of ``plane`` (of ``planes_per_image`` per image) over the
        quads the windows span, as one list (column offset o at index o - QUAD * first)."""
        base = ((bi * planes_per_image + plane) * h_u + yy) * quads_u
        packets = [dr.gather(tp.F4, array, base + s) for s in span_quads]
        return [p[k] for p in packets for k in range(QUAD)]

    def at(offset: int) -> int:
        return offset - QUAD * first

    # the columns inside the image, per column offset from x0
    col_in = {o: (qi * QUAD + o >= 0) & (qi * QUAD + o < quads_i * QUAD)
              for o in range(-lo, QUAD - 1 + size - lo)}
    with_normal = a["normal"] is not None and a["power"] != 0

    def on_surface(z):
        return (z > 0) & (z < float("inf"))

    own_z = row_of(a["depth"], 0, 1, y)
    zc = [own_z[at(i)] for i in range(QUAD)]
    if with_normal:
        own_n = [row_of(a["normal"], k, 3, y) for k in range(3)]
        nc = [[own_n[k][at(i)] for k in range(3)] for i in range(QUAD)]
    inv_scale = [dr.rcp(dr.opaque(Fl, a["sigma"]) * dr.maximum(z, 1e-12)) for z in zc]
    # the pixel's own values (kept where its window weighs nothing)
    own_values = [[None] * c for _ in range(QUAD)]
    for ch, (array, plane, planes) in enumerate(a["channels"]):
        vs = row_of(array, plane, planes, y)
        for i in range(QUAD):
            own_values[i][ch] = vs[at(i)]

    def window_row(dy, *state):
        """One row of the windows (a symbolic loop over the rows: the trace holds one row, not
        ``size``; docs/kernel.md, "The fixed cost of a call"): its weights and weighted values
        added to the quad's sums (``state``: the QUAD x c sums, then the QUAD weight sums)."""
        acc = [list(state[i * c:(i + 1) * c]) for i in range(QUAD)]
        weight_sum = list(state[QUAD * c:])
        yy = yi + (I32(dy) - lo)
        row_in = (yy >= 0) & (yy < h_i)
        yy = U(dr.clip(yy, 0, h_i - 1))
        zs = row_of(a["depth"], 0, 1, yy)
        ns = [row_of(a["normal"], k, 3, yy) for k in range(3)] if with_normal else None
        weights = {}  # (pixel of the quad, dx): its weight
        for i in range(QUAD):
            for dx in range(size):
                o = i - lo + dx
                zt = zs[at(o)]
                t = (zt - zc[i]) * inv_scale[i]
                weight = dr.exp(-(t * t))
                if with_normal:
                    cos = dr.maximum(nc[i][0] * ns[0][at(o)] + nc[i][1] * ns[1][at(o)] + nc[i][2] * ns[2][at(o)], 0.0)
                    weight = weight * _power(dr, cos, a["power"])
                weight = dr.select(row_in & col_in[o] & on_surface(zt), weight, 0.0)
                weights[i, dx] = weight
                weight_sum[i] = weight_sum[i] + weight
        for ch, (array, plane, planes) in enumerate(a["channels"]):
            vs = row_of(array, plane, planes, yy)
            for i in range(QUAD):
                for dx in range(size):
                    acc[i][ch] = dr.fma(weights[i, dx], vs[at(i - lo + dx)], acc[i][ch])
        return (dy + 1, *[v for row in acc for v in row], *weight_sum)

    start = (U(0), *[Fl(0.0) for _ in range(QUAD * c)], *[Fl(0.0) for _ in range(QUAD)])
    _, *state = dr.while_loop(start, lambda dy, *_: dy < size, window_row)
    acc = [state[i * c:(i + 1) * c] for i in range(QUAD)]
    weight_sum = state[QUAD * c:]
    keep = [(s > 1e-12) & on_surface(z) for s, z in zip(weight_sum, zc)]
    sums = [dr.maximum(s, 1e-12) for s in weight_sum]
    for ch, target in enumerate(targets):
        # a division, as the tensor ops divide: a constant image then stays that constant to the bit
        quad = tp.F4(*(dr.select(keep[i], acc[i][ch] / sums[i], own_values[i][ch]) for i in range(QUAD)))
        if ch < a["clamped"]:
            quad = dr.clip(quad, 0.0, 1.0)
        dr.scatter(target, quad, idx)  # (lane idx is quad idx of each (B, H, W) output plane)
