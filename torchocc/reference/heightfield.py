"""Heightfield Monte Carlo reference: cosine-weighted rays marched through the depth buffer.

An independent code path (it shares only the camera conventions with the estimator): it
samples the hemisphere around each pixel's normal with rays and marches each one in screen
space, so it checks the horizon estimator without sharing any of its logic.

The depth buffer as a surface (the "heightfield"; docs/ground_truth.md):

* Inside a quad of four texel centres that all hold a surface, the surface's inverse depth is
  the bilinear interpolant of the four texels' ``1/z`` (exact for planes, whose ``1/z`` is
  affine in screen space). A quad with a background corner holds no surface.
* Everything behind the surface is solid (infinite thickness); a ray is blocked as soon as it
  is farther from the camera than the surface at the same screen position.
* ``radius`` bounds the occluders, as the horizon search does: a ray is blocked only by a
  surface point within ``radius`` of the pixel's point that lies in front of it. (Counting
  instead any solid reached within ``radius`` along the ray would let the infinitely thick
  column behind a distant foreground object occlude nearby pixels, which no horizon method
  models; the mesh ray tracer measures real occlusion within a radius.)
* A ray that leaves the texel-centre rectangle ``[0,W-1] x [0,H-1]`` or reaches its vanishing
  point escapes.

A ray's screen projection is a straight line along which ``1/z`` is affine, so each ray is
marched in equal screen steps of ``step_px`` with its inverse depth updated exactly.
"""

from __future__ import annotations

import math

import torch

from .._checks import InputError, check_depth_values, check_shape, check_tensor
from ..camera import batch_intrinsics, pixel_rays, prepare_normals, valid_depth
from .sampling import cosine_directions, sobol_uniforms

__all__ = ["heightfield_ao"]


def _surface_inverse_depth(iz: torch.Tensor, u: torch.Tensor, v: torch.Tensor, batch: torch.Tensor):
    """Interpolated inverse depth and a 'surface present' mask at screen points ``(u, v)``."""
    _, h, w = iz.shape
    x0 = torch.floor(u).clamp(0, max(w - 2, 0))
    y0 = torch.floor(v).clamp(0, max(h - 2, 0))
    ax = (u - x0).clamp(0, 1)
    ay = (v - y0).clamp(0, 1)
    xi, yi = x0.long(), y0.long()
    xj, yj = (xi + 1).clamp(max=w - 1), (yi + 1).clamp(max=h - 1)
    c00, c10 = iz[batch, yi, xi], iz[batch, yi, xj]
    c01, c11 = iz[batch, yj, xi], iz[batch, yj, xj]
    present = (c00 > 0) & (c10 > 0) & (c01 > 0) & (c11 > 0)
    value = (1 - ay) * ((1 - ax) * c00 + ax * c10) + ay * ((1 - ax) * c01 + ax * c11)
    return value, present


@torch.no_grad()
def heightfield_ao(
    depth: torch.Tensor,
    normal: torch.Tensor,
    intrinsics: torch.Tensor,
    *,
    radius: float = math.inf,
    spp: int = 1024,
    seed: int = 0,
    step_px: float = 0.5,
    chunk_rays: int = 1 << 18,
    weighting: str = "cosine",
    return_bent_normal: bool = False,
):
    """Monte Carlo ambient occlusion of the depth buffer's heightfield, ``(B,1,H,W)`` in [0,1].

    Args:
        depth, normal, intrinsics: as for :func:`torchocc.gtao` (docs/conventions.md).
        radius: only surface points within this distance of the pixel's point occlude
            (see the module notes); ``math.inf`` for no bound.
        spp: rays per pixel (cosine-weighted around the normal, scrambled Sobol).
        seed: random seed (results are deterministic for a given seed).
        step_px: screen-space march step in pixels.
        chunk_rays: rays traced at once (memory bound).
        weighting: ``"cosine"`` (AO) or ``"uniform"`` (uniform hemisphere, for the HBAO baseline).
        return_bent_normal: also return the bent normal ``(B,3,H,W)``: the normalised mean of the
            escaped cosine-distributed directions, i.e. of ``∫ V(ω) ω (n·ω) dω`` (the normal where
            nothing escapes or at background).

    Returns:
        visibility ``(B,1,H,W)``, or ``(visibility, bent_normal)``. Background pixels are 1.
        Computed in float64, returned in the input dtype.
    """
    check_tensor(depth, "depth")
    check_tensor(normal, "normal")
    check_shape(depth, ["B", "1", "H", "W"], "depth")
    check_shape(normal, ["B", "3", "H", "W"], "normal")
    check_depth_values(depth, "depth")
    if spp < 1:
        raise InputError(f"spp: expected >= 1 rays per pixel, got {spp}")
    if not radius >= 0:
        raise InputError(f"radius: expected >= 0, got {radius}")
    if weighting not in ("cosine", "uniform"):
        raise InputError(f"weighting: expected 'cosine' or 'uniform', got {weighting!r}")
    out_dtype, device = depth.dtype, depth.device
    f64 = torch.float64
    b, _, h, w = depth.shape
    k = batch_intrinsics(intrinsics, b).to(device=device, dtype=f64)
    z = depth.to(f64)
    valid = valid_depth(z)
    z0 = torch.where(valid, z, torch.ones_like(z))
    n = prepare_normals(normal.to(f64), z, k)
    iz_buffer = torch.where(valid, 1.0 / z0, torch.zeros_like(z0))[:, 0]  # (B,H,W)
    points = pixel_rays(k, h, w) * z0

    idx = valid[:, 0].nonzero(as_tuple=False)  # (M,3): batch, row, col
    result = torch.ones(b, h, w, dtype=f64, device=device)
    bent_out = n.clone()
    if idx.numel() == 0 or radius == 0:
        vis = result[:, None].to(out_dtype)
        return (vis, bent_out.to(out_dtype)) if return_bent_normal else vis
    bi, yi, xi = idx[:, 0], idx[:, 1], idx[:, 2]
    p_all = points[bi, :, yi, xi]
    n_all = n[bi, :, yi, xi]
    fx_all, fy_all = k[bi, 0, 0], k[bi, 1, 1]
    cx_all, cy_all = k[bi, 0, 2], k[bi, 1, 2]

    u1, u2, u3 = sobol_uniforms(len(idx), spp, seed, dims=3, dtype=f64, device=device)
    if weighting == "uniform":
        u1 = 1.0 - (1.0 - u1) ** 2  # uniform hemisphere: cos(theta) = 1 - u, i.e. r^2 = 1 - (1-u)^2
    pixels_per_chunk = max(1, chunk_rays // spp)
    visible = torch.empty(len(idx), dtype=f64, device=device)
    bent = torch.empty(len(idx), 3, dtype=f64, device=device)
    for start in range(0, len(idx), pixels_per_chunk):
        sl = slice(start, start + pixels_per_chunk)
        dirs = cosine_directions(n_all[sl], u1[sl], u2[sl])  # (m,S,3)
        m = dirs.shape[0]
        p = p_all[sl, None, :].expand(m, spp, 3)
        fx, fy = fx_all[sl, None], fy_all[sl, None]
        cx, cy = cx_all[sl, None], cy_all[sl, None]
        escaped = _march(
            p.reshape(-1, 3), dirs.reshape(-1, 3),
            fx.expand(m, spp).reshape(-1), fy.expand(m, spp).reshape(-1),
            cx.expand(m, spp).reshape(-1), cy.expand(m, spp).reshape(-1),
            bi[sl, None].expand(m, spp).reshape(-1), iz_buffer, radius, step_px, u3[sl].reshape(-1),
        )
        escaped = escaped.reshape(m, spp).to(f64)
        visible[sl] = escaped.mean(dim=1)
        bent[sl] = (escaped[..., None] * dirs).sum(dim=1)
    result[bi, yi, xi] = visible
    vis = result[:, None].to(out_dtype)
    if not return_bent_normal:
        return vis
    length = bent.norm(dim=1, keepdim=True)
    bent = torch.where(length > 0, bent / length.clamp_min(1e-300), n_all)
    bent_out = bent_out.permute(0, 2, 3, 1).clone()
    bent_out[bi, yi, xi] = bent
    return vis, bent_out.permute(0, 3, 1, 2).contiguous().to(out_dtype)


def _march(p, d, fx, fy, cx, cy, batch, iz_buffer, radius, step_px, jitter) -> torch.Tensor:
    """March rays ``p + t d`` through the heightfield; return a bool 'escaped' per ray."""
    _, h, w = iz_buffer.shape
    pz = p[:, 2]
    u0 = fx * p[:, 0] / pz + cx
    v0 = fy * p[:, 1] / pz + cy
    # screen velocity at t = 0 and the (constant) rate of change of 1/z per screen pixel
    du = fx * (d[:, 0] * pz - p[:, 0] * d[:, 2]) / (pz * pz)
    dv = fy * (d[:, 1] * pz - p[:, 1] * d[:, 2]) / (pz * pz)
    speed = torch.sqrt(du * du + dv * dv)
    still = speed < 1e-12
    speed = torch.where(still, torch.ones_like(speed), speed)
    wu, wv = du / speed, dv / speed
    iz0 = 1.0 / pz
    diz = (-d[:, 2] / (pz * pz)) / speed  # d(1/z)/ds
    # limits along the screen line: border of texel centres, vanishing point, radius
    inf = torch.full_like(u0, math.inf)
    bu = torch.where(wu > 0, (w - 1 - u0) / wu, torch.where(wu < 0, u0 / -wu, inf))
    bv = torch.where(wv > 0, (h - 1 - v0) / wv, torch.where(wv < 0, v0 / -wv, inf))
    s_max = torch.minimum(bu, bv)
    s_vanish = torch.where(diz < 0, iz0 / -diz, inf)
    s_max = torch.minimum(s_max, s_vanish)
    # a ray along the pixel's own view ray: toward the camera it escapes, away it is blocked
    blocked = still & (d[:, 2] > 0)
    active = ~still
    n_steps = int(math.ceil(math.hypot(w, h) / step_px)) + 2
    s = step_px * jitter
    for i in range(n_steps):
        live = active & (s < s_max)
        if i % 16 == 0 and not bool(live.any()):
            break
        u = u0 + s * wu
        v = v0 + s * wv
        iz_ray = iz0 + s * diz
        iz_surf, present = _surface_inverse_depth(iz_buffer, u, v, batch)
        if math.isfinite(radius):
            # surface point S at (u, v): S - P ∝ r_q - iz P (times iz), so |S-P| <= R without dividing
            qx = (u - cx) / fx - iz_surf * p[:, 0]
            qy = (v - cy) / fy - iz_surf * p[:, 1]
            qz = 1.0 - iz_surf * p[:, 2]
            present = present & (qx * qx + qy * qy + qz * qz <= (radius * iz_surf) ** 2)
        # behind the surface (farther from the camera), with a relative tolerance for round-off
        hit = live & present & (iz_ray < iz_surf * (1.0 - 1e-7))
        blocked = blocked | hit
        active = active & ~hit
        s = s + step_px
    return ~blocked
