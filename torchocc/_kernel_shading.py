"""The prefiltered specular lookup of :meth:`torchocc.shading.EnvironmentLight.specular` as one
Dr.Jit kernel (docs/shading.md, "Cost").

One lane a pixel: the reflection direction's lat-long coordinates, the two roughness levels around
the pixel's roughness, and in each a bilinear read of four texels (one packet gather each, RGB
padded to four floats) from the levels stored one after another. The tensor-op version
(``shading._bilinear_at``) stays the reference and the differentiable path (tests/test_shading.py
holds the two equal).
"""

from __future__ import annotations

import math

import torch

from ._kernel import _backend, _run

__all__ = ["specular_lookup"]


def specular_lookup(flat: torch.Tensor, sizes: torch.Tensor, offsets: torch.Tensor, reflection: torch.Tensor,
                    roughness: torch.Tensor, levels: int) -> torch.Tensor:
    """``(..., 3)``: what ``EnvironmentLight.specular`` computes, from the levels ``flat (N, 3)``
    of ``sizes (L, 2)`` at ``offsets (L,)``, along ``reflection (..., 3)`` at ``roughness (...)``."""
    dr, tp = _backend(reflection.device, reflection.dtype)
    shape = reflection.shape[:-1]
    n = int(math.prod(shape))
    texels = flat.new_zeros(flat.shape[0], 4)
    texels[:, :3] = flat
    direction = reflection.reshape(n, 3).contiguous()
    rough = roughness.reshape(n).to(reflection.dtype).contiguous()
    out = reflection.new_empty(3, n)
    if reflection.device.type == "cuda":  # torch wrote the inputs on its stream; Dr.Jit runs on its own
        torch.cuda.current_stream(reflection.device).synchronize()
    targets = [tp.F(out[c]) for c in range(3)]
    args = dict(texels=tp.F(texels.reshape(-1)), direction=tp.F(direction.reshape(-1)), rough=tp.F(rough),
                sizes=tp.U(sizes.to(torch.int32).reshape(-1).contiguous()),
                offsets=tp.U(offsets.to(torch.int32).contiguous()), levels=levels,
                last=dr.opaque(tp.U, flat.shape[0] - 1))
    _run(dr, lambda: _kernel(dr, tp, args, targets, n), targets)
    return out.movedim(0, -1).reshape(*shape, 3)


def _kernel(dr, tp, a: dict, targets: list, n_lanes: int) -> None:
    F, U = tp.F, tp.U
    I32 = dr.int32_array_t(U)
    idx = dr.arange(U, n_lanes)
    dx, dy, dz = (dr.gather(F, a["direction"], idx * 3 + k) for k in range(3))
    # directions_to_latlong
    mz = -dz
    # atan2 of two zeros (straight up or down) as IEEE and torch give it: +-pi where x is -0 (the sign
    # of y), which Dr.Jit's atan2 returns as 0; 1/x tells -0 from +0
    angle = dr.select((dx == 0) & (mz == 0) & (dr.rcp(mz) < 0), dr.select(dr.rcp(dx) < 0, -math.pi, math.pi),
                      dr.atan2(dx, mz))
    u = (angle + math.pi) * (1.0 / (2.0 * math.pi))
    v = dr.acos(dr.clip(dy, -1.0, 1.0)) * (1.0 / math.pi)
    levels = a["levels"]
    x = dr.clip(dr.gather(F, a["rough"], idx), 0.0, 1.0) * (levels - 1)
    lo = dr.minimum(dr.floor(x), float(levels - 2))
    frac = x - lo
    lo = dr.minimum(U(dr.maximum(lo, 0.0)), levels - 2)  # (NaN roughness: some level, not a crash)

    def read(level):
        """``shading._bilinear_at`` in the level's own image: wrapping in azimuth, clamped at the poles."""
        h_i = I32(dr.gather(U, a["sizes"], level * 2))
        w_i = I32(dr.gather(U, a["sizes"], level * 2 + 1))
        offset = dr.gather(U, a["offsets"], level)
        hf, wf = F(h_i), F(w_i)
        fx = u * wf - 0.5
        fy = dr.minimum(dr.maximum(v * hf - 0.5, 0.0), hf - 1.0)
        x0, y0 = dr.floor(fx), dr.minimum(dr.floor(fy), dr.maximum(hf - 2.0, 0.0))
        ax, ay = fx - x0, fy - y0
        x0i, y0i = I32(x0), I32(y0)
        x1i, y1i = x0i + 1, dr.minimum(y0i + 1, h_i - 1)
        # wrapped as torch's % wraps them: fx lies in [-1/2, w - 1/2], so x0 in [-1, w - 1] and x1 in
        # [0, w] (no integer remainder: Dr.Jit's SIMD lanes beyond the array would divide by zero)
        x0i = dr.select(x0i < 0, x0i + w_i, x0i)
        x1i = dr.select(x1i >= w_i, x1i - w_i, x1i)

        def at(yy, xx):
            # every index clamped into the buffer: a NaN direction gives an arbitrary integer, and an
            # out-of-bounds gather would crash the process
            return dr.gather(tp.F4, a["texels"], dr.minimum(offset + U(yy * w_i + xx), a["last"]))

        t00, t01, t10, t11 = at(y0i, x0i), at(y0i, x1i), at(y1i, x0i), at(y1i, x1i)
        return [(1 - ay) * ((1 - ax) * t00[c] + ax * t01[c]) + ay * ((1 - ax) * t10[c] + ax * t11[c]) for c in range(3)]

    lower, upper = read(lo), read(lo + 1)
    for c, target in enumerate(targets):
        dr.scatter(target, (1 - frac) * lower[c] + frac * upper[c], idx)
