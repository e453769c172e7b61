"""Specular occlusion from the slices (``gtso(method="bitmask")``) as one per-pixel Dr.Jit kernel
(docs/kernel.md, "GTSO from the slices").

Per pixel (one lane each): the GGX lobe's frame and the view in it, then a loop over the lobe
samples that reflects the view about a sampled visible normal (Heitz 2018, "Sampling the GGX
Distribution of Visible Normals"), places the reflected direction in its own half slice by its
azimuth about ``V`` and its cumulative measure ``u``, and reads that half slice's horizon and
sector bits from the slice record (or the incidence slice's, where it is nearer in azimuth). It
computes what :func:`torchocc.gtso._slices_chunk` computes, sample for sample; that tensor-op
version stays the reference and the differentiable path (tests/test_gtso.py holds the two equal).
"""

from __future__ import annotations

import math
from typing import Optional

import torch

from ._kernel import SelectMinMax, _backend, _camera, _flat, _run
from .ggx import MIN_ALPHA

__all__ = ["slices_so"]


def slices_so(tangent: torch.Tensor, horizon: torch.Tensor, sectors: Optional[torch.Tensor],
              incidence_horizon: Optional[torch.Tensor], incidence_sectors: Optional[torch.Tensor], count: int,
              weighting: str, n: torch.Tensor, k: torch.Tensor, rough: torch.Tensor, depth: torch.Tensor,
              points: torch.Tensor) -> torch.Tensor:
    """``(B,1,H,W)``: ``S = sum w V / sum w`` over the lobe samples ``points (K,2)`` at every pixel
    (1 off the surfaces of ``depth (B,1,H,W)``, or where no sample is above the horizon). The
    record's fields as :class:`torchocc.gtao.SliceVisibility` holds them, ``(B,C,H,W)``; ``n`` the
    view-space unit normal, ``k (B,3,3)``, ``rough`` the perceptual roughness as given (NaN read as
    0.5, clamped into [0, 1], as gtso._usable), all in one float dtype. The view vector is
    camera.view_vectors' at each pixel."""
    dr, tp = _backend(n.device, n.dtype)
    b, halves, h, w = horizon.shape
    F, U = tp.F, tp.U

    def bits(x):  # int64 sector masks as Dr.Jit's uint64
        return None if x is None else tp.U64(x.detach().contiguous().reshape(-1).view(torch.uint64))

    out = dr.zeros(F, b * h * w)
    dr.make_opaque(out)
    args = dict(
        tangent=_flat(tangent, F), horizon=_flat(horizon, F), sectors=bits(sectors),
        inc_horizon=None if incidence_horizon is None else _flat(incidence_horizon, F),
        inc_sectors=bits(incidence_sectors), n=_flat(n, F), k=_camera(k, b, n, F), rough=_flat(rough, F),
        depth=_flat(depth, F), disk=_flat(_disk_points(points.to(n.dtype)), F),
    )
    prm = dict(hw=dr.opaque(U, h * w), w=dr.opaque(U, w), halves=dr.opaque(U, halves), inv_halves=dr.opaque(F, 1.0 / halves),
               count=dr.opaque(U, max(count, 1)), samples=dr.opaque(U, points.shape[0]))
    _run(dr, lambda: _kernel(dr, tp, args, out, prm, weighting, b * h * w, halves), [out])
    result = out.torch() if n.device.type == "cpu" else out.torch().to(n.device)
    return result.reshape(b, 1, h, w)


def _disk_points(points: torch.Tensor) -> torch.Tensor:
    """``(K, 3)``: per lobe sample ``(u1, u2)``, the parts of ggx.sample_vndf's disk point that do
    not depend on the pixel: ``sqrt(u1) cos(2 pi u2)``, ``sqrt(u1) sin(2 pi u2)`` and
    ``sqrt(1 - p1^2)``, each computed once instead of per pixel (the same operations as
    sample_vndf's, so the two paths agree to the bit on them)."""
    r = torch.sqrt(points[:, 0])
    phi = 2.0 * math.pi * points[:, 1]
    p1 = r * torch.cos(phi)
    return torch.stack([p1, r * torch.sin(phi), torch.sqrt((1.0 - p1 * p1).clamp_min(0.0))], dim=1).contiguous()


# Up to this many half slices, a pixel's horizons and sector bits are read once, before the loop
# over the lobe samples, and each sample selects its half's among them (a select is far cheaper than
# a gather, and a pixel's record is the same for all its samples); more are gathered per sample.
_HALVES_HELD = 8


def _kernel(dr, tp, a: dict, out, prm: dict, weighting: str, n_lanes: int, halves: int) -> None:
    dr = SelectMinMax(dr)
    F, U = tp.F, tp.U
    double = F.__name__.endswith("64")
    tiny = 1e-24 if double else 1e-12
    edge_guard = torch.finfo(torch.float64 if double else torch.float32).tiny  # gtso._own_measure's clamp
    pi = math.pi
    lane = dr.arange(U, n_lanes)
    bi = lane // prm["hw"]
    p = lane - bi * prm["hw"]

    def vec(array, channels=3):
        base = bi * (channels * prm["hw"]) + p
        return [dr.gather(F, array, base + c * prm["hw"]) for c in range(channels)]

    def dot(x, y):
        return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]

    def cross(x, y):
        return [x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0]]

    def unit(x):
        inv = dr.rsqrt(dr.maximum(dot(x, x), tiny * tiny))
        return [c * inv for c in x]

    n, t0 = vec(a["n"]), vec(a["tangent"])
    # camera.view_vectors: the pixel ray (u - cx) / fx, (v - cy) / fy, 1 times -1 / its length
    y = p // prm["w"]
    x = p - y * prm["w"]
    fx, fy = dr.gather(F, a["k"], bi * 4), dr.gather(F, a["k"], bi * 4 + 1)
    cx, cy = dr.gather(F, a["k"], bi * 4 + 2), dr.gather(F, a["k"], bi * 4 + 3)
    ray = [(F(x) - cx) / fx, (F(y) - cy) / fy, F(1.0)]
    scale = -dr.rsqrt((ray[0] * ray[0] + ray[1] * ray[1]) + 1.0)
    v = [c * scale for c in ray]
    rough = dr.gather(F, a["rough"], lane)
    rough = dr.select(dr.isnan(rough), 0.5, dr.clip(rough, 0.0, 1.0))  # gtso._usable
    z = dr.gather(F, a["depth"], lane)
    valid = (z > 0) & (z < math.inf)  # camera.valid_depth
    alpha = dr.maximum(rough * rough, MIN_ALPHA)  # ggx.alpha_from_roughness
    alpha2 = alpha * alpha
    # the lobe's frame (ggx.orthonormal_basis: Duff et al. 2017) and the view in it
    sign = dr.select(n[2] >= 0, F(1.0), F(-1.0))
    inv_z = -1.0 / (sign + n[2])
    xy = n[0] * n[1] * inv_z
    t1 = [1.0 + sign * n[0] * n[0] * inv_z, sign * xy, -sign * n[0]]
    t2 = [xy, sign + n[1] * n[1] * inv_z, -n[1]]
    ndv = dot(n, v)
    v_loc = unit([dot(v, t1), dot(v, t2), dr.maximum(ndv, 1e-4)])

    def smith_lambda(cos):  # ggx.smith_lambda
        c2 = dr.clip(cos * cos, 1e-12, 1.0)
        return 0.5 * (-1.0 + dr.sqrt(1.0 + alpha2 * (1.0 - c2) / c2))

    lambda_v = smith_lambda(v_loc[2])
    # ggx.sample_vndf's per-pixel part: the stretched view and the frame of its projected disk
    vh = unit([alpha * v_loc[0], alpha * v_loc[1], v_loc[2]])
    lensq = vh[0] * vh[0] + vh[1] * vh[1]
    inv = dr.rsqrt(dr.maximum(lensq, 1e-24))
    has = lensq > 1e-12
    d1 = [dr.select(has, -vh[1] * inv, F(1.0)), dr.select(has, vh[0] * inv, F(0.0)), F(0.0)]
    d2 = cross(vh, d1)
    blend = 0.5 * (1.0 + vh[2])
    # the axes each reflected direction is measured against (gtso._slices_chunk): V, t_0, t_0 turned
    # by +90 degrees of azimuth, the incidence slice's e_x (N made perpendicular to V) and e_y
    t0_side = cross(t0, v)
    e_x = unit([n[c] - ndv * v[c] for c in range(3)])
    e_side = cross(e_x, v)
    incidence = a["inc_horizon"] is not None
    sectors = a["sectors"] is not None
    n_sec = F(prm["count"])

    def own_measure(c, n_dot_l):  # gtso._own_measure
        sin_t = dr.sqrt(dr.maximum(1.0 - c * c, 0.0))
        if weighting == "uniform":
            y_g = (n_dot_l - c * ndv) / dr.maximum(sin_t, 1e-12)
            sin_g = y_g / dr.maximum(dr.sqrt(ndv * ndv + y_g * y_g), 1e-12)
            return dr.clip((1.0 - c) / dr.maximum(1.0 + sin_g, 1e-12), 0.0, 1.0)
        x, y = ndv * sin_t, n_dot_l - c * ndv  # the normal's slice components times sin_t |n_s|
        gamma = dr.atan2(y, x)
        theta = dr.acos(dr.clip(c, -1.0, 1.0))
        covered = 0.5 * x * sin_t * sin_t + 0.5 * y * (theta - sin_t * c)
        edge = 0.25 * (2.0 * x + (2.0 * gamma + pi) * y)
        return dr.clip(covered / dr.maximum(edge, edge_guard), 0.0, 1.0)

    def held(horizons, masks, count):
        """A pixel's ``count`` half slices' horizons and sector bits, read once (or ``None``: gathered
        per sample)."""
        if count > _HALVES_HELD:
            return None
        at = [(bi * count + i) * prm["hw"] + p for i in range(count)]
        return ([dr.gather(F, horizons, i) for i in at],
                None if masks is None else [dr.gather(tp.U64, masks, i) for i in at])

    record = held(a["horizon"], a["sectors"] if sectors else None, halves)
    incidence_record = held(a["inc_horizon"], a["inc_sectors"], 2) if incidence else None

    def pick(values, index):
        """``values[index]`` per lane, by selects."""
        chosen = values[-1]
        for i in range(len(values) - 2, -1, -1):
            chosen = dr.select(index == i, values[i], chosen)
        return chosen

    def sees(horizons, masks, index, u, kept=None):  # gtso._slice_visible of one half slice
        if kept is not None:
            hz = pick(kept[0], index[0])
            bits = None if kept[1] is None else pick(kept[1], index[0])
        else:
            at = (bi * index[1] + index[0]) * prm["hw"] + p
            hz = dr.gather(F, horizons, at)
            bits = None if masks is None else dr.gather(tp.U64, masks, at)
        visible = (u < hz) | (hz >= 1.0)
        if bits is not None:
            bit = dr.minimum(U(dr.maximum(dr.floor(u * n_sec), 0.0)), prm["count"] - 1)
            visible = visible & (((bits >> tp.U64(bit)) & tp.U64(1)) == tp.U64(0))
        return visible

    def sample(k, total, seen):
        # the sample's disk point (the same for every pixel: _disk_points), warped toward the view
        p1, p2, rim = (dr.gather(F, a["disk"], 3 * k + c) for c in range(3))
        p2 = (1.0 - blend) * rim + blend * p2
        pz = dr.sqrt(dr.maximum(1.0 - p1 * p1 - p2 * p2, 0.0))
        nh = [p1 * d1[c] + p2 * d2[c] + pz * vh[c] for c in range(3)]
        m = unit([alpha * nh[0], alpha * nh[1], dr.maximum(nh[2], 0.0)])
        vm = dot(v_loc, m)
        light = [2.0 * vm * m[c] - v_loc[c] for c in range(3)]  # ggx.reflect
        # ggx.reflected_samples: f cos / pdf = G2(l, v) / G1(v), zero below the horizon
        weight = dr.select(light[2] > 0, (1.0 + lambda_v) / (1.0 + smith_lambda(light[2]) + lambda_v), 0.0)
        world = [light[0] * t1[c] + light[1] * t2[c] + light[2] * n[c] for c in range(3)]
        c = dot(world, v)
        u = own_measure(c, light[2])
        psi = dr.atan2(dot(world, t0_side), dot(world, t0))
        x = dr.select(psi < 0, psi + 2.0 * pi, psi) * (F(prm["halves"]) * (0.5 / pi))
        j = dr.round(x)
        jj = U(j)
        jj = dr.select(jj >= prm["halves"], jj - prm["halves"], jj)
        visible = sees(a["horizon"], a["sectors"] if sectors else None, (jj, prm["halves"]), u, record)
        if incidence:
            psi_i = dr.abs(dr.atan2(dot(world, e_side), dot(world, e_x)))
            far = psi_i > 0.5 * pi
            nearer = dr.select(far, pi - psi_i, psi_i) < dr.abs(x - j) * (2.0 * pi * prm["inv_halves"])
            plane = sees(a["inc_horizon"], a["inc_sectors"], (dr.select(far, U(1), U(0)), U(2)), u, incidence_record)
            visible = dr.select(nearer, plane, visible)
        return k + 1, total + weight, seen + dr.select(visible, weight, 0.0)

    # (pixels off the surfaces sample nothing: a packet of them, the sky, skips the loop)
    _, total, seen = dr.while_loop((U(0), F(0.0), F(0.0)), lambda k, *_: (k < prm["samples"]) & valid, sample)
    so = dr.select(total > 0, seen / dr.maximum(total, 1e-30), 1.0)
    dr.scatter(out, dr.select(valid, so, 1.0), lane)
