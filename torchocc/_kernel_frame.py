"""The frame's per-pixel passes before the scan as Dr.Jit kernels (docs/kernel.md, "The frame's
checks and normals"): the input checks' figures and the normal policy.

Both are a handful of comparisons and multiply-adds per pixel, which the tensor ops spend a
full-size pass each on (about two dozen passes for the checks, a dozen for the normals). Here one
lane a pixel reads the depth and the three normal components once.

- :func:`frame_check` counts, per batch element, what :func:`torchocc._checks.frame_figures`
  measures (surface pixels, zero and non-finite normals, normals facing the camera, normals off
  unit length) and what the depth checks look for (NaN or negative depth, +inf holes inside
  surfaces), and turns the counts into the same figures. Where a count says something is wrong,
  or a figure lies near its limit (a pixel on a threshold may round the other way), it returns
  ``None`` and the tensor ops decide, and name the pixel: the kernel only ever clears a frame
  that is clearly good.
- :func:`unit_normals` is :func:`torchocc.camera.prepare_normals` for frames whose surface pixels
  all have a normal: normalised, back-facing ones flipped, the view vector where the normal is
  missing (the background); with the surface mask (``camera.valid_depth``) on request. Where a
  surface pixel lacks its normal it returns ``None``: the rebuild from depth is the tensor ops'
  (kornia's gradient).

The tensor ops stay the reference (tests/test_kernel.py holds the two equal on every built-in
scene and on the bad-input cases).
"""

from __future__ import annotations

import math
from typing import Optional

import torch

from ._checks import FRAME_LIMITS
from ._kernel import _backend, _camera, _flat, _run

__all__ = ["frame_check", "unit_normals", "runs"]

# the counts frame_check takes per batch element, in this order
_COUNTS = ("surface", "bad_depth", "holes", "zero_normal", "nonfinite_normal", "with_normal", "facing", "off_unit")
# A pixel whose decision sits on a threshold (n . ray ~ 0, | |n| - 1 | ~ the limit) may decide the
# other way here than in the tensor ops by rounding; a figure this close to its limit (in pixels:
# a thousandth of the pixels it counts, and one) is left to the tensor ops.
_SLACK = 1e-3
_LANES = 1 << 15  # about the lanes of the counting kernel: whole rows of them (_counts)


def runs(backend: str, x: torch.Tensor) -> bool:
    """Whether these kernels run for the ``backend`` option and a tensor of the frame (its device
    and dtype; no warning: the scan's choice warns). Gradients do not matter here: the checks read
    detached values, and :func:`unit_normals` hands normals that require grad to the tensor ops."""
    from ._checks import _is_compiling, compute_dtype
    from ._kernel import unavailable_reason

    return backend != "torch" and not _is_compiling() and unavailable_reason(x.device, compute_dtype(x.dtype)) is None


def _supported(*tensors) -> bool:
    dtypes = {t.dtype for t in tensors}
    return len(dtypes) == 1 and dtypes <= {torch.float32, torch.float64}


def _rays(dr, F, U, k, bi, x, y):
    """The pixel ray's x and y (camera._ray_axes: ``(u - cx) / fx``, ``(v - cy) / fy``)."""
    fx, fy = dr.gather(F, k, bi * 4), dr.gather(F, k, bi * 4 + 1)
    cx, cy = dr.gather(F, k, bi * 4 + 2), dr.gather(F, k, bi * 4 + 3)
    return (F(x) - cx) / fx, (F(y) - cy) / fy


# The tensor ops' orders of operations: ``n0 * n0`` then ``addcmul_`` of ``n1 * n1`` and ``n2 * n2``
# (which this torch build fuses into multiply-adds), and ``(n0 * rx).addcmul_(n1, ry).add_(n2)``.
def _length2(dr, n0, n1, n2):
    return dr.fma(n2, n2, dr.fma(n1, n1, n0 * n0))


def _toward_ray(dr, n0, n1, n2, rx, ry):
    """``n . (rx, ry, 1)``: negative where the normal faces the camera."""
    return dr.fma(n1, ry, n0 * rx) + n2


def frame_check(depth: torch.Tensor, normal: torch.Tensor, intrinsics: torch.Tensor) -> Optional[dict]:
    """The figures of :func:`torchocc._checks.frame_figures` (``exact=False``) for a frame whose
    depth values are clean, or ``None`` where the tensor ops must judge it (a bad depth value, a
    hole, a non-finite normal, a figure within rounding of its limit, a median to measure, or a
    dtype the kernel does not take). ``depth (B,1,H,W)``, ``normal (B,3,H,W)`` of one dtype,
    float32 or float64; ``intrinsics (B,3,3)``."""
    if not _supported(depth, normal) or depth.numel() == 0:
        return None
    counts = _counts(depth, normal, intrinsics)
    c = {name: counts[:, i] for i, name in enumerate(_COUNTS)}
    if int(c["bad_depth"].sum()) or int(c["holes"].sum()) or int(c["nonfinite_normal"].sum()):
        return None  # the tensor ops count and locate them for the message

    def near(part, whole, limit):
        return bool(((part - limit * whole).abs() <= _SLACK * whole + 1).any())

    figures: dict = {"surface_fraction": float(c["surface"].sum()) / depth.numel(), "nonfinite_normals": 0}
    surface = c["surface"] > 0
    if bool(surface.any()):
        zero, count = c["zero_normal"][surface].double(), c["surface"][surface].double()
        if near(zero, count, FRAME_LIMITS["zero_normal_fraction"]):
            return None
        figures["zero_normal_fraction"] = float((zero / count).max())
    ok = c["with_normal"] > 0
    if bool(ok.any()):
        per, facing, off = (c[n][ok].double() for n in ("with_normal", "facing", "off_unit"))
        if near(facing, per, FRAME_LIMITS["facing_fraction"]) or near(off, per, 0.5) or bool((2 * off > per).any()):
            return None  # near a limit, or the median deviation must be measured
        figures["facing_fraction"] = float((facing / per).min())
    return figures


def _counts(depth: torch.Tensor, normal: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """``(B, len(_COUNTS))`` int64: the counts of :func:`frame_check`, one kernel an element. Each
    lane counts in registers down one column over every ``groups``-th row (a SIMD packet reads
    consecutive pixels of a row) and adds its counts to the totals once: an atomic add per pixel and
    count took longer than the tensor ops."""
    dr, tp = _backend(depth.device, depth.dtype)
    F, U = tp.F, tp.U
    I32 = dr.int32_array_t(U)
    b, _, h, w = depth.shape
    if depth.device.type == "cuda":
        torch.cuda.current_stream(depth.device).synchronize()
    kf = _camera(intrinsics, b, depth, F)
    n_counts = len(_COUNTS)
    target = dr.zeros(U, b * n_counts)
    dr.make_opaque(target)
    groups = max(1, min(h, _LANES // w))  # lane (g, x) counts column x of rows g, g + groups, ...
    wo, ho, groups_u = dr.opaque(U, w), dr.opaque(U, h), dr.opaque(U, groups)
    unit_limit = float(FRAME_LIMITS["unit_deviation"])
    depth, normal = depth.detach().contiguous(), normal.detach().contiguous()
    for e in range(b):
        zf, nf = _flat(depth[e], F), [_flat(normal[e, c], F) for c in range(3)]

        def pixel(x, y, e=e, zf=zf, nf=nf):
            p = y * wo + x
            z = dr.gather(F, zf, p)
            surface = (z > 0) & (z < math.inf)  # (false for NaN)
            bad = dr.isnan(z) | (z < 0)
            # +inf inside a surface: every one of the 8 neighbours a surface (the tensor checks' 3x3
            # windows: at the border a window has fewer than 8 neighbours, and never counts)
            # (in a conditional that a SIMD packet without such a pixel skips: the gathers were most
            # of the kernel's time)
            def around(hole):
                for dy in (-1, 0, 1):
                    for dx in (-1, 0, 1):
                        if dy or dx:
                            zq = dr.gather(F, zf, U(I32(p) + (dy * I32(wo) + dx)), hole)
                            hole = hole & (zq > 0) & (zq < math.inf)
                return hole

            hole = (z == math.inf) & (x > 0) & (y > 0) & (x + 1 < wo) & (y + 1 < ho)
            hole = dr.if_stmt((hole,), hole, around, lambda hole: hole)
            n0, n1, n2 = (dr.gather(F, c, p) for c in nf)
            length2 = _length2(dr, n0, n1, n2)  # NaN or inf wherever a component is
            finite = dr.isfinite(length2)
            present = length2 > 1e-12
            has = surface & present & finite
            rx, ry = _rays(dr, F, U, kf, U(e), x, y)
            facing = has & (_toward_ray(dr, n0, n1, n2, rx, ry) < 0)
            off = has & (dr.abs(dr.sqrt(length2) - 1.0) > unit_limit)
            return (surface, bad, hole, surface & finite & ~present, surface & ~finite, has, facing, off)

        def step(x, y, *counts):
            flags = pixel(x, y)
            return (x, y + groups_u, *(c + dr.select(f, U(1), U(0)) for c, f in zip(counts, flags)))

        def trace(e=e):
            lane = dr.arange(U, groups * w)
            y0 = lane // wo
            _, _, *counts = dr.while_loop((lane - y0 * wo, y0, *(U(0) for _ in range(n_counts))),
                                          lambda x, y, *_: y < ho, step)
            for i, count in enumerate(counts):
                dr.scatter_reduce(dr.ReduceOp.Add, target, count, U(e * n_counts + i), mode=dr.ReduceMode.Local)

        _run(dr, trace, [target])
    return target.torch().to(device="cpu", dtype=torch.int64).reshape(b, n_counts)


def unit_normals(normal: torch.Tensor, depth: torch.Tensor, intrinsics: torch.Tensor, with_valid: bool = False):
    """:func:`torchocc.camera.prepare_normals` (``eps`` 1e-12) where every surface pixel of
    ``depth`` has a finite normal longer than ``sqrt(eps)``; ``None`` where one lacks it (the tensor
    ops rebuild it from depth), for normals that require grad (the tensor ops are the differentiable
    path) or for a dtype the kernel does not take. ``normal (B,3,H,W)``,
    ``depth (B,1,H,W)`` of one dtype, float32 or float64; ``intrinsics (B,3,3)``. ``with_valid``:
    ``(unit normals, camera.valid_depth(depth))``, the mask written by the same kernel."""
    if not _supported(depth, normal) or depth.numel() == 0 or (torch.is_grad_enabled() and normal.requires_grad):
        return None
    dr, tp = _backend(depth.device, depth.dtype)
    F, U = tp.F, tp.U
    b, _, h, w = depth.shape
    out = torch.empty(b, 3, h, w, dtype=normal.dtype, device=normal.device)
    mask = torch.empty(b, 1, h, w, dtype=torch.bool, device=normal.device) if with_valid else None
    if depth.device.type == "cuda":
        torch.cuda.current_stream(depth.device).synchronize()
    kf = _camera(intrinsics, b, depth, F)
    missing = dr.zeros(U, b)
    dr.make_opaque(missing)
    wo = dr.opaque(U, w)
    depth, normal = depth.detach().contiguous(), normal.detach().contiguous()
    for e in range(b):  # one kernel an element: its three output planes are flat arrays (one scatter each)
        zf, nf = _flat(depth[e], F), [_flat(normal[e, c], F) for c in range(3)]
        planes = [F(out[e, c].reshape(-1)) for c in range(3)]
        surface_out = None if mask is None else tp.B(mask[e, 0].reshape(-1))

        def trace(e=e, zf=zf, nf=nf, planes=planes, surface_out=surface_out):
            idx = dr.arange(U, h * w)
            y = idx // wo
            x = idx - y * wo
            z = dr.gather(F, zf, idx)
            surface = (z > 0) & (z < math.inf)
            n = [dr.gather(F, c, idx) for c in nf]
            finite = dr.isfinite(n[0]) & dr.isfinite(n[1]) & dr.isfinite(n[2])
            n = [dr.select(finite, c, 0.0) for c in n]  # (prepare_normals zeroes non-finite components)
            length2 = _length2(dr, *n)
            degenerate = ~(length2 > 1e-12) | ~finite
            rx, ry = _rays(dr, F, U, kf, U(e), x, y)
            away = _toward_ray(dr, *n, rx, ry) > 0  # n . V < 0 with V = -ray / |ray|
            scale = (1.0 / dr.sqrt(dr.select(degenerate, 1.0, length2))) * dr.select(away, -1.0, 1.0)
            inv = -(1.0 / dr.sqrt(rx * rx + ry * ry + 1.0))  # the view vector where the normal is missing
            view = (rx * inv, ry * inv, inv)
            for c in range(3):
                dr.scatter(planes[c], dr.select(degenerate, view[c], n[c] * scale), idx)
            dr.scatter_reduce(dr.ReduceOp.Add, missing, U(1), U(e), degenerate & surface, mode=dr.ReduceMode.Expand)
            if surface_out is not None:
                dr.scatter(surface_out, surface, idx)  # (camera.valid_depth: 0 < z < inf)

        _run(dr, trace, planes + [missing] + ([] if surface_out is None else [surface_out]))
    if int(missing.torch().sum()):
        return None
    return (out, mask) if with_valid else out
