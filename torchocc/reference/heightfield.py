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

With ``thickness`` or ``back_depth`` the solid behind the surface is a *slab* instead, the model
of the visibility bitmask (docs/ground_truth.md, "Slabs"): each texel's cell of the screen holds a
patch of its tangent plane (from the G-buffer normal), from the front the camera sees to a back
``thickness`` (or the second layer) farther in view z, and a ray is blocked only while it is
inside a slab (within ``radius`` of the pixel's point along the ray). Neighbouring patches of one
surface meet at their common edge; nothing joins them across a depth edge.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Union

import torch
import torch.nn.functional as F

from .._checks import InputError, check_depth_values, check_same, check_shape, check_tensor
from ..camera import _ray_axes, batch_intrinsics, pixel_rays, prepare_normals, valid_depth
from .sampling import cosine_directions, progress_bar, sobol_uniforms

__all__ = ["heightfield_ao"]


@torch.no_grad()
def _trace_pixels(p_all, n_all, camera, bi, iz_buffer, spp: int, seed: int, weighting: str, radius: float,
                  step_px: float, skip_empty: bool, chunk_rays: int, progress, slabs=None):
    """March ``spp`` hemisphere rays of every surface pixel through the depth buffer, in chunks:
    the fraction that escapes and the sum of the escaping directions, per pixel."""
    f64, device = torch.float64, p_all.device
    fx_all, fy_all, cx_all, cy_all = camera
    u1, u2, u3 = sobol_uniforms(len(p_all), spp, seed, dims=3, dtype=f64, device=device)
    if weighting == "uniform":
        u1 = 1.0 - (1.0 - u1) ** 2  # uniform hemisphere: cos(theta) = 1 - u, i.e. r^2 = 1 - (1-u)^2
    pixels_per_chunk = max(1, chunk_rays // spp)
    visible = torch.empty(len(p_all), dtype=f64, device=device)
    bent = torch.empty(len(p_all), 3, dtype=f64, device=device)
    bar = progress_bar(len(p_all), progress, "heightfield_ao")
    for start in range(0, len(p_all), pixels_per_chunk):
        sl = slice(start, start + pixels_per_chunk)
        dirs = cosine_directions(n_all[sl], u1[sl], u2[sl])  # (m,S,3)
        m = dirs.shape[0]

        def per_ray(x, sl=sl, m=m):
            return x[sl, None].expand(m, spp).reshape(-1)

        escaped = _march(
            p_all[sl, None, :].expand(m, spp, 3).reshape(-1, 3), dirs.reshape(-1, 3),
            per_ray(fx_all), per_ray(fy_all), per_ray(cx_all), per_ray(cy_all), per_ray(bi),
            iz_buffer, radius, step_px, u3[sl].reshape(-1), skip_empty, slabs,
        )
        escaped = escaped.reshape(m, spp).to(f64)
        visible[sl] = escaped.mean(dim=1)
        bent[sl] = (escaped[..., None] * dirs).sum(dim=1)
        if bar is not None:
            bar.update(m)
    if bar is not None:
        bar.close()
    return visible, bent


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
    progress: Optional[bool] = None,
    skip_empty: bool = True,
    thickness: Union[float, torch.Tensor, None] = None,
    back_depth: Optional[torch.Tensor] = None,
    off_screen: str = "empty",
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
        progress: show a tqdm bar over the pixels (default: when stderr is a terminal).
        skip_empty: skip the stretches of a ray that cannot be blocked (docs/ground_truth.md);
            ``False`` visits every sample, for checking that the skipping changes nothing.
        thickness: with it (or ``back_depth``) the solid is a slab behind each pixel's tangent
            plane instead of everything behind the bilinear surface (the module notes): a float
            >= 0 or a ``(B,1,H,W)`` tensor (e.g. :func:`torchocc.thickness.extent_thickness`), in
            view z; ``math.inf`` is an unbounded slab. Default ``None``: infinite where
            ``back_depth`` has no back.
        back_depth: the second depth layer ``(B,1,H,W)`` (view z where each pixel ray leaves its
            object, as ``GBuffer.back_depth``); where it is not finite and behind the depth, the
            thickness applies.
        off_screen: with slabs, ``"extend"`` continues the border texels' patches beyond the image
            (as GTAO's ``off_screen="extend"`` continues the border's surface), up to the image's
            diagonal from the pixel; ``"empty"`` (the default) lets a ray that leaves the image
            escape. At an infinite radius a ray always escapes there.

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
    if off_screen not in ("empty", "extend"):
        raise InputError(f"off_screen: expected 'empty' or 'extend', got {off_screen!r}")
    if off_screen == "extend" and thickness is None and back_depth is None:
        raise InputError("off_screen: 'extend' continues the slabs' patches; pass thickness= or back_depth= with it")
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

    slabs = None
    if thickness is not None or back_depth is not None:
        slabs = _slab_patches(z, z0, valid, n, k, thickness, back_depth, step_px,
                              beyond=off_screen == "extend" and math.isfinite(radius))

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

    visible, bent = _trace_pixels(p_all, n_all, (fx_all, fy_all, cx_all, cy_all), bi, iz_buffer, spp, seed, weighting,
                                  radius, step_px, skip_empty, chunk_rays, progress, slabs)
    result[bi, yi, xi] = visible
    vis = result[:, None].to(out_dtype)
    if not return_bent_normal:
        return vis
    length = bent.norm(dim=1, keepdim=True)
    bent = torch.where(length > 0, bent / length.clamp_min(1e-300), n_all)
    bent_out = bent_out.permute(0, 2, 3, 1).clone()
    bent_out[bi, yi, xi] = bent
    return vis, bent_out.permute(0, 3, 1, 2).contiguous().to(out_dtype)


# The march visits the ray's samples in segments of 16 steps, and those in sub-segments of 4. A
# (sub-)segment is sampled only where it may hit: every surface texel that its samples can read lies
# in a window around its midpoint, and a ray that stays nearer the camera than the nearest surface
# of that window (1/z above the window's largest 1/z) cannot be behind the surface anywhere along
# it. So the result is the same as marching every step, at a fraction of the cost
# (docs/ground_truth.md).
_LEVELS = (16, 4)
_GATHER_BELOW = 0.75  # gather the rays of a stretch when fewer than this fraction of them work on it


def _window_max(iz_buffer: torch.Tensor, steps: int, step_px: float) -> torch.Tensor:
    """Flat ``(B*H*W,)`` largest 1/z within the reach of a ``steps``-sample stretch centred on each texel."""
    reach = int(math.ceil((steps - 1) * step_px / 2)) + 1  # the stretch's half-length, and the bilinear quad
    return F.max_pool2d(iz_buffer[:, None], 2 * reach + 1, stride=1, padding=reach).reshape(-1)


def _may_hit(rows, first: int, steps: int, window_max, h: int, w: int, step_px: float, lead: float = 0.0) -> torch.Tensor:
    """Per ray of ``rows``: whether samples ``first .. first + steps - 1`` can be blocked (False also
    where the ray has ended before them). ``lead``: the stretch starts that much earlier on the ray
    (the slabs' test reads the segment from the sample before)."""
    u0, v0, wu, wv, iz0, diz, s_max, jit, base = rows[:9]
    s_first = step_px * (jit + first)
    s_lo = s_first - lead
    length = (steps - 1) * step_px + lead
    mid = s_lo + 0.5 * length
    mu = (u0 + mid * wu).round().clamp(0, w - 1)
    mv = (v0 + mid * wv).round().clamp(0, h - 1)
    at = (base + mv * w + mu).long()
    if isinstance(window_max, tuple):
        # reads beyond the border: the border patch's plane that far out, its slope times the distance
        nearest, slope_u, slope_v, cap = (a.index_select(0, at) for a in window_max)
        ua, ub = u0 + s_lo * wu, u0 + (s_lo + length) * wu
        va, vb = v0 + s_lo * wv, v0 + (s_lo + length) * wv
        out_u = torch.maximum(-torch.minimum(ua, ub), torch.maximum(ua, ub) - (w - 1)).clamp_min(0.0)
        out_v = torch.maximum(-torch.minimum(va, vb), torch.maximum(va, vb) - (h - 1)).clamp_min(0.0)
        nearest_surface = torch.minimum(nearest + out_u * slope_u + out_v * slope_v, cap)
    else:
        nearest_surface = window_max.index_select(0, at)
    ray_far = torch.minimum(iz0 + s_lo * diz, iz0 + (s_lo + length) * diz)  # 1/z is affine in s
    return (s_first < s_max) & (ray_far < nearest_surface)


def _march(p, d, fx, fy, cx, cy, batch, iz_buffer, radius, step_px, jitter, skip: bool = True,
           slabs=None) -> torch.Tensor:
    """March rays ``p + t d`` through the heightfield (or the slabs of :func:`_slab_patches`);
    return a bool 'escaped' per ray."""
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
    s_max = torch.where(diz < 0, iz0 / -diz, inf)  # the vanishing point
    if slabs is None or not slabs.beyond:
        s_max = torch.minimum(s_max, _box_exit(u0, v0, wu, wv, 0.0, w - 1.0, 0.0, h - 1.0))
    if math.isfinite(radius) and skip:
        s_max = torch.minimum(s_max, _radius_limit(p, u0, v0, wu, wv, fx, fy, cx, cy, radius, step_px))
    # a ray along the pixel's own view ray: toward the camera it escapes, away it is blocked
    blocked = still & (d[:, 2] > 0)
    n_steps = int(math.ceil(math.hypot(w, h) / step_px)) + 2
    if skip:
        # the largest front 1/z a read can meet: a texel's (bilinear quads) or its patch's where it is read
        if slabs is None:
            windows = [_window_max(iz_buffer, n, step_px) for n in _LEVELS]
        elif not slabs.beyond:  # a stretch's slab test also reads the sample before it
            windows = [_window_max(slabs.nearest, n + 1, step_px) for n in _LEVELS]
        else:  # and reads beyond the border extend the border patches: their slopes bound them there
            windows = [tuple(_window_max(a, n + 1, step_px) for a in (slabs.nearest, *slabs.slopes)) for n in _LEVELS]
    else:  # every stretch may hit: every sample is visited
        windows = [torch.full((iz_buffer.numel(),), math.inf, dtype=iz_buffer.dtype, device=iz_buffer.device)] * len(_LEVELS)
    quads = _quads(iz_buffer) if slabs is None else slabs
    lead = 0.0 if slabs is None else step_px
    base = batch.to(torch.float64) * (h * w)
    # the rays still marching: a list of per-ray quantities, each a contiguous 1-D tensor (compacted as
    # rays end; gathering 1-D tensors one by one is several times faster than the columns of a 2-D one,
    # and the elementwise ops run much faster on contiguous rows than on strided columns)
    rows = [u0, v0, wu, wv, iz0, diz, s_max, jitter, base, fx, fy, cx, cy, p[:, 0], p[:, 1], p[:, 2]]
    ids = (~still).nonzero()[:, 0]
    rows = _gather(rows, ids)
    alive = torch.ones_like(ids, dtype=torch.bool)
    coarse = _LEVELS[0]
    for first in range(0, n_steps, coarse):
        if ids.numel() == 0:
            break
        going = alive & (step_px * (rows[7] + first) < rows[6])
        maybe = alive & _may_hit(rows, first, coarse, windows[0], h, w, step_px, lead)
        hit = _descend(rows, maybe, first, 0, windows, quads, h, w, radius, step_px, lead)
        blocked[ids[hit]] = True
        alive = going & ~hit
        if int(alive.sum()) < 0.75 * alive.numel():  # compact (16 gathers) once enough rays have ended
            keep = alive.nonzero()[:, 0]
            ids, rows = ids[keep], _gather(rows, keep)
            alive = torch.ones_like(ids, dtype=torch.bool)
    return ~blocked


def _descend(rows, maybe, first, level, windows, quads, h, w, radius, step_px, lead) -> torch.Tensor:
    """Per ray of ``rows``: blocked within the ``_LEVELS[level]`` samples from ``first``, given that
    only the rays of ``maybe`` can be; each stretch is split into the next level's and those that
    may hit are descended into, down to the samples."""
    hit = torch.zeros_like(maybe)
    part, part_of = _subset(rows, maybe)
    if part is None:
        return hit
    steps = _LEVELS[level]
    if level == len(_LEVELS) - 1:
        part_hit = _march_steps(part, first, steps, quads, h, w, radius, step_px)
    else:
        sub = _LEVELS[level + 1]
        part_hit = torch.zeros(part[0].shape[0], dtype=torch.bool, device=maybe.device)
        for start in range(first, first + steps, sub):
            todo = ~part_hit & _may_hit(part, start, sub, windows[level + 1], h, w, step_px, lead)
            if part_of is None:
                todo = todo & maybe
            part_hit |= _descend(part, todo, start, level + 1, windows, quads, h, w, radius, step_px, lead)
    if part_of is None:
        return part_hit & maybe
    hit[part_of] = part_hit
    return hit


def _gather(rows: list, index: torch.Tensor) -> list:
    return [r.index_select(0, index) for r in rows]


def _subset(rows: list, mask: torch.Tensor):
    """The rays of ``mask`` for a stretch of work: ``(None, None)`` when there are none; all of
    ``rows`` and ``None`` when most are in it (the work is then masked, which costs less than
    gathering 16 rows); else the gathered columns and their indices."""
    count = int(mask.sum())
    if count == 0:
        return None, None
    if count > _GATHER_BELOW * mask.numel():
        return rows, None
    index = mask.nonzero()[:, 0]
    return _gather(rows, index), index


def _quads(iz_buffer: torch.Tensor) -> torch.Tensor:
    """``(B*H*W, 4)``: the 1/z of the quad of texel centres whose top-left texel is each texel (its right,
    lower and lower-right neighbours, clamped at the image's edge), and -1 at all four corners of a
    quad with a background corner (no surface there: -1 is below any ray's 1/z, so nothing is hit).
    One row per texel, so a sample reads its quad in one gather."""
    _, h, w = iz_buffer.shape
    right = (torch.arange(w, device=iz_buffer.device) + 1).clamp(max=w - 1)
    down = (torch.arange(h, device=iz_buffer.device) + 1).clamp(max=h - 1)
    below = iz_buffer[:, down]
    quad = torch.stack([iz_buffer, iz_buffer[:, :, right], below, below[:, :, right]], dim=-1).reshape(-1, 4)
    return torch.where((quad > 0).all(1, keepdim=True), quad, torch.full_like(quad, -1.0))


def _march_steps(rows, first, steps, quads, h, w, radius, step_px) -> torch.Tensor:
    """Samples ``first .. first + steps - 1`` of the rays ``rows``; True where one is blocked.
    ``quads`` is the heightfield's table (:func:`_quads`) or the slabs' (:class:`_Patches`)."""
    u0, v0, wu, wv, iz0, diz, s_max, jit, base, fx, fy, cx, cy, px, py, pz = rows
    hit = torch.zeros(u0.shape[0], dtype=torch.bool, device=u0.device)
    patches = quads if isinstance(quads, _Patches) else None
    for i in range(first, first + steps):
        s = step_px * (jit + i)
        live = s < s_max
        u = u0 + s * wu
        v = v0 + s * wv
        iz_ray = iz0 + s * diz
        if patches is None:
            # the surface's inverse depth: bilinear in the quad of texel centres around (u, v)
            x0 = torch.floor(u).clamp(0, max(w - 2, 0))
            y0 = torch.floor(v).clamp(0, max(h - 2, 0))
            ax = (u - x0).clamp(0, 1)
            ay = (v - y0).clamp(0, 1)
            c00, c10, c01, c11 = quads.index_select(0, (base + y0 * w + x0).long()).unbind(1)
            iz_surf = (1 - ay) * ((1 - ax) * c00 + ax * c10) + ay * ((1 - ax) * c01 + ax * c11)
            # behind the surface (farther from the camera), with a relative tolerance for round-off; a
            # quad without a surface reads -1, below every ray
            blocked = live & (iz_ray < iz_surf * (1.0 - 1e-7))
        else:
            # the tangent-plane patch of the texel whose cell holds (u, v), and its slab
            xt = torch.round(u).clamp(0, w - 1)
            yt = torch.round(v).clamp(0, h - 1)
            row = patches.table.index_select(0, (base + yt * w + xt).long())
            iz_t, gu, gv, depth_gap = row[:, :4].unbind(1)
            # the neighbours across the cell's nearer edges, where they continue the surface (see _Patches)
            side_u = torch.sign(u - xt)
            side_v = torch.sign(v - yt)
            join_u = torch.where(side_u > 0, row[:, 5], row[:, 4]) * side_u.abs()
            join_v = torch.where(side_v > 0, row[:, 7], row[:, 6]) * side_v.abs()
            n_u = patches.table[:, :3].index_select(0, (base + yt * w + (xt + side_u).clamp(0, w - 1)).long())
            n_v = patches.table[:, :3].index_select(0, (base + (yt + side_v).clamp(0, h - 1) * w + xt).long())
            # the ray's segment from the sample before (or its start) to this one against the patch's
            # plane, both ends on the same plane: it is in the slab somewhere when it is behind the front
            # at one end and not behind the back at one end (1/z is affine along both, so a ray that
            # crossed the whole slab within one step is caught too, from either side)
            s_before = (s - step_px).clamp_min(0.0)
            ends = []
            for t, iz_at in ((s, iz_ray), (s_before, iz0 + s_before * diz)):
                ut, vt = u0 + t * wu - xt, v0 + t * wv - yt  # offsets from the texel's centre
                front = iz_t + gu * ut + gv * vt
                for join, nb, du, dv in ((join_u, n_u, ut - side_u, vt), (join_v, n_v, ut, vt - side_v)):
                    other = nb[:, 0] + nb[:, 1] * du + nb[:, 2] * dv
                    front = torch.where(join < 0, torch.minimum(front, other), torch.where(join > 0, torch.maximum(front, other), front))
                front = torch.minimum(front, _PATCH_REACH * iz_t)
                back = front / (1.0 + depth_gap * front.clamp_min(0.0))
                # a texel without a surface (iz_t = -1), or beyond where its plane reaches infinity, holds nothing
                ends.append((front, front > 0, iz_at < front * (1.0 - 1e-7), iz_at < back))
            (iz_surf, surf, behind_front, behind_back), (_, surf_b, behind_front_b, behind_back_b) = ends
            # the ray's start lies on its own patch, not in front of or behind a neighbour's: a neighbour's
            # plane a rounding error above the pixel's point would otherwise stop every ray entering it
            behind_front_b = behind_front_b & (s_before > 0)
            blocked = live & surf & surf_b & (behind_front | behind_front_b) & ~(behind_back & behind_back_b)
        if math.isfinite(radius):
            # surface point S at (u, v): S - P ∝ r_q - iz P (times iz), so |S-P| <= R without dividing;
            # in a slab the ray's own point at the sample instead: there the ray meets its occluder, which
            # is what the mesh's ray length bounds
            iz_at = iz_surf if patches is None else iz_ray
            qx = (u - cx) / fx - iz_at * px
            qy = (v - cy) / fy - iz_at * py
            qz = 1.0 - iz_at * pz
            blocked = blocked & (qx * qx + qy * qy + qz * qz <= (radius * iz_at) ** 2)
        hit = hit | blocked
    return hit


class _Patches(NamedTuple):
    """The slabs of :func:`heightfield_ao` with a thickness: per texel (flat ``B*H*W`` rows) its
    ``1/z``, the tangent plane's gradient of ``1/z`` per pixel along u and v, and the slab's depth
    (view z from front to back, ``inf`` unbounded); ``-1, 0, 0, 0`` without a surface. Then how the
    patch meets its left, right, upper and lower neighbour: ``-1`` at a convex edge (the surface is
    the farther of the two planes there, so neither overhangs the other), ``+1`` at a concave crease
    (the nearer, which fills the crease), ``0`` where the two are not one surface (a depth edge). ``nearest``:
    ``(B,H,W)``, the largest front ``1/z`` a read of each texel's patch can meet (for the skipping);
    ``beyond``: reads beyond the image's border read the border texel's patch, extended; ``slopes``
    then bound those reads (each texel's ``|g_u|``, ``|g_v|`` and its largest ``1/z``)."""

    table: torch.Tensor
    nearest: torch.Tensor
    beyond: bool = False  # the border's patches continue beyond the image (off_screen="extend")
    slopes: tuple = ()  # with beyond: (B,H,W) |g_u|, |g_v| and the cap of 1/z, per texel


# A patch's 1/z is at most this many times its texel's: a plane seen so nearly edge-on that half a
# pixel brings it twice as close to the camera is cut off there.
_PATCH_REACH = 2.0


def _like_depth(x: torch.Tensor, z: torch.Tensor, name: str) -> torch.Tensor:
    """``x`` checked to be a ``(B,1,H,W)`` tensor of ``z``'s sizes, in float64 on its device."""
    check_tensor(x, name)
    check_same(check_shape(z, ["B", "1", "H", "W"], "depth"), check_shape(x, ["B", "1", "H", "W"], name), name, "depth")
    return x.to(device=z.device, dtype=torch.float64)


def _slab_patches(z, z0, valid, n, k, thickness, back_depth, step_px: float, beyond: bool) -> _Patches:
    """The table of :class:`_Patches` from the depth, its normals and the slab thickness."""
    b, _, h, w = z.shape
    if thickness is None:
        gap = torch.full_like(z, math.inf)
    elif isinstance(thickness, torch.Tensor):
        gap = _like_depth(thickness, z, "thickness")
        if bool((gap[valid] < 0).any()) or bool(torch.isnan(gap[valid]).any()):
            raise InputError("thickness: expected values >= 0 at every pixel with a surface")
    else:
        if not float(thickness) >= 0:
            raise InputError(f"thickness: expected >= 0, got {thickness}")
        gap = torch.full_like(z, float(thickness))
    if back_depth is not None:
        zb = _like_depth(back_depth, z, "back_depth")
        has_back = torch.isfinite(zb) & (zb > z0) & valid
        gap = torch.where(has_back, zb - z0, gap)
    # the tangent plane through P = z r with normal n: 1/z(u, v) = (n . r(u, v)) / (n . P), affine in
    # (u, v) with the gradient (n_x / f_x, n_y / f_y) / (n . P)
    x, y = _ray_axes(k, h, w)
    n_dot_p = z0 * (n[:, 0:1] * x + n[:, 1:2] * y + n[:, 2:3])
    facing = valid & (n_dot_p < 0)
    safe = torch.where(facing, n_dot_p, -torch.ones_like(n_dot_p))
    gu = torch.where(facing, n[:, 0:1] / (k[:, 0, 0].view(b, 1, 1, 1) * safe), 0.0)
    gv = torch.where(facing, n[:, 1:2] / (k[:, 1, 1].view(b, 1, 1, 1) * safe), 0.0)
    iz = torch.where(valid, 1.0 / z0, -torch.ones_like(z0))
    gap = torch.where(valid, gap, torch.zeros_like(gap))
    joins = [_join(iz, gu, gv, valid, dim, side) for dim, side in ((3, -1), (3, 1), (2, -1), (2, 1))]
    table = torch.cat([iz, gu, gv, gap, *joins], dim=1).permute(0, 2, 3, 1).reshape(-1, 8).contiguous()
    # a patch is read up to half a texel from its centre, its plane at the sample before up to one step
    # farther, and a neighbour's plane one texel farther still: each texel's bound, then the largest of
    # it and its neighbours'
    nearest = torch.minimum(iz + (1.5 + step_px) * (gu.abs() + gv.abs()), _PATCH_REACH * iz)
    nearest = F.max_pool2d(torch.where(valid, nearest, torch.zeros_like(nearest)), 3, stride=1, padding=1)
    nearest = nearest[:, 0]
    if not beyond:
        return _Patches(table, nearest)
    slopes = tuple(F.max_pool2d(torch.where(valid, a, 0.0), 3, stride=1, padding=1)[:, 0]
                   for a in (gu.abs(), gv.abs(), _PATCH_REACH * iz))
    return _Patches(table, nearest, True, slopes)


# Two neighbouring patches are one surface where their planes agree at the edge between their cells
# to within this fraction of 1/z (a crease; a depth edge differs by far more).
_JOIN_TOLERANCE = 0.05


def _join(iz, gu, gv, valid, dim: int, side: int) -> torch.Tensor:
    """``(B,1,H,W)``: how each texel's patch meets its neighbour ``side`` (-1, +1) along ``dim`` (3: u,
    2: v), as :class:`_Patches` codes it; 0 at the image's border."""
    g = gu if dim == 3 else gv

    def neighbour(a):
        shifted = torch.roll(a, shifts=-side, dims=dim)
        edge = [slice(None)] * 4
        edge[dim] = -1 if side > 0 else 0
        shifted[tuple(edge)] = 0 if a.dtype == torch.bool else -1.0
        return shifted

    iz_n, g_n, ok_n = neighbour(iz), neighbour(g), neighbour(valid)
    mine = iz + 0.5 * side * g  # both planes at the midpoint of the shared edge
    theirs = iz_n - 0.5 * side * g_n
    one = valid & ok_n & (mine > 0) & (theirs > 0) & ((mine - theirs).abs() <= _JOIN_TOLERANCE * torch.maximum(mine, theirs))
    # convex where the neighbour's point lies beyond this plane (farther from the camera)
    convex = iz_n < iz + side * g
    return torch.where(one, torch.where(convex, -1.0, 1.0), 0.0)


def _radius_limit(p, u0, v0, wu, wv, fx, fy, cx, cy, radius, step_px) -> torch.Tensor:
    """Screen distance along each ray beyond which no surface point within ``radius`` of ``p`` can
    lie: such a point projects inside the screen box of the cube ``p ± radius`` (where that cube is
    in front of the camera; elsewhere there is no limit). One step of margin against round-off."""
    inf = torch.full_like(u0, math.inf)
    zs = (p[:, 2] - radius, p[:, 2] + radius)
    ok = zs[0] > 0
    safe = [torch.where(ok, z, torch.ones_like(z)) for z in zs]
    xs = torch.stack([(p[:, 0] + sx * radius) / z for sx in (-1, 1) for z in safe], dim=1)
    ys = torch.stack([(p[:, 1] + sy * radius) / z for sy in (-1, 1) for z in safe], dim=1)
    u_lo, u_hi = fx * xs.min(1).values + cx, fx * xs.max(1).values + cx
    v_lo, v_hi = fy * ys.min(1).values + cy, fy * ys.max(1).values + cy
    return torch.where(ok, _box_exit(u0, v0, wu, wv, u_lo, u_hi, v_lo, v_hi) + step_px, inf)


def _box_exit(u0, v0, wu, wv, u_lo, u_hi, v_lo, v_hi) -> torch.Tensor:
    """Screen distance from ``(u0, v0)`` along the unit direction ``(wu, wv)`` to where the line
    leaves the box ``[u_lo, u_hi] x [v_lo, v_hi]`` (inf along an axis it does not move on)."""
    inf = torch.full_like(u0, math.inf)
    su = torch.where(wu > 0, (u_hi - u0) / wu, torch.where(wu < 0, (u_lo - u0) / wu, inf))
    sv = torch.where(wv > 0, (v_hi - v0) / wv, torch.where(wv < 0, (v_lo - v0) / wv, inf))
    return torch.minimum(su, sv)
