"""The SH transfer vector from the slices: ``T_i = ∫ V(w) max(0, n.w) Y_i(w) dw`` per pixel
(``gtao(..., transfer="sh2")``; docs/shading.md, "Directional visibility").

Each half slice ``j`` (azimuth ``psi_j = j pi / S`` about ``V``, tangent ``t_j``) holds the
directions ``w = cos(theta) V + sin(theta) t_j`` from ``V`` (``theta = 0``) to the tangent plane
(``theta_max = pi/2 + gamma``); the azimuth quadrature gives each half the wedge ``pi / S``, as the
AO's does. On the half slice ``n.w = a cos + b sin`` and the basis ``g.w + w^T Q w`` are
trigonometric polynomials of ``theta``, so the integrand ``(n.w) Y sin(theta)`` is a sum of seven
monomials ``cos^p sin^q`` with closed-form antiderivatives: the integral over the visible part of
the half slice is exact once the ends of its visible runs are known. The slice record places
those ends by their cumulative measure ``u``; :func:`angle_of_measure` inverts ``u(theta)``
(closed form for ``weighting="uniform"``, a safeguarded Newton iteration for the cosine).
"""

from __future__ import annotations

import math

import torch

from .sh import COEFFICIENTS, COSINE_BANDS, band_of, basis, linear_quadratic

__all__ = ["angle_of_measure", "transfer_rows"]

_NEWTON = 12  # iterations; the bracket halves at least every other one (measured: 1e-7 worst in float32)


def _antiderivatives(theta: torch.Tensor) -> torch.Tensor:
    """``(..., 7)``: antiderivatives of ``c^2 s, c s^2, s^3, c^3 s, c^2 s^2, c s^3, s^4`` (``c, s`` the
    cosine and sine of ``theta``)."""
    c, s = torch.cos(theta), torch.sin(theta)
    c2, s2 = c * c, s * s
    s4t = torch.sin(4.0 * theta)
    return torch.stack([
        -c2 * c / 3.0,
        s2 * s / 3.0,
        -c + c2 * c / 3.0,
        -c2 * c2 / 4.0,
        theta / 8.0 - s4t / 32.0,
        s2 * s2 / 4.0,
        0.375 * theta - 0.25 * torch.sin(2.0 * theta) + s4t / 32.0,
    ], dim=-1)


def _theta_minus_sin_cos(theta: torch.Tensor) -> torch.Tensor:
    """``theta - sin(theta) cos(theta) = (x - sin x) / 2`` for ``x = 2 theta``, without the
    cancellation of small angles (a series below ``x = 0.5``: its next term is under 1e-9)."""
    x = 2.0 * theta
    x2 = x * x
    series = x * x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0 * (1.0 - x2 / 72.0)))
    return 0.5 * torch.where(x < 0.5, series, x - torch.sin(x))


def angle_of_measure(u: torch.Tensor, cos_g: torch.Tensor, sin_g: torch.Tensor, weighting: str) -> torch.Tensor:
    """The angle ``theta`` from ``V`` of the direction at cumulative measure ``u`` in [0,1] of a half
    slice whose projected normal is at signed angle ``gamma`` (``cos_g, sin_g``; the inverse of
    ``u(theta)``, docs/gtso.md). ``u = 0`` gives 0 and ``u = 1`` the tangent plane, exactly."""
    theta_max = 0.5 * math.pi + torch.atan2(sin_g, cos_g)
    if weighting == "uniform":
        # u = (1 - cos theta) / (1 + sin gamma)
        theta = torch.acos((1.0 - u * (1.0 + sin_g)).clamp(-1.0, 1.0))
    else:
        # covered(theta) = cos_g sin^2 / 2 + sin_g (theta - sin cos) / 2, increasing on [0, theta_max]
        # with derivative sin(theta) cos(theta - gamma)
        s_max = torch.sin(theta_max)
        edge = 0.5 * cos_g * s_max * s_max + 0.5 * sin_g * _theta_minus_sin_cos(theta_max)
        target = u * edge
        lo, hi = torch.zeros_like(u), theta_max.clone()
        theta = torch.asin(torch.sqrt(u.clamp(0.0, 1.0))) * (theta_max / (0.5 * math.pi))  # exact for gamma = 0
        for _ in range(_NEWTON):
            s, c = torch.sin(theta), torch.cos(theta)
            f = 0.5 * cos_g * s * s + 0.5 * sin_g * _theta_minus_sin_cos(theta) - target
            lo = torch.where(f < 0, theta, lo)
            hi = torch.where(f >= 0, theta, hi)
            slope = s * (c * cos_g + s * sin_g)
            step = theta - f / torch.where(slope > 1e-12, slope, torch.ones_like(slope))
            inside = (slope > 1e-12) & (step >= lo) & (step <= hi)
            theta = torch.where(inside, step, 0.5 * (lo + hi))
    theta = torch.where(u <= 0, torch.zeros_like(theta), theta)
    return torch.where(u >= 1, theta_max, theta.clamp(max=theta_max))


def _ends(horizon: torch.Tensor, sectors, count: int):
    """The visible runs of each half slice ``(P, 2S)`` as signed ends ``(index, u, sign)``: +1 where a
    run ends, -1 where one starts (the integral over the runs is ``sum sign G(theta(u))``)."""
    cut = torch.where(horizon >= 1.0, torch.ones_like(horizon), horizon.clamp_min(0.0)).reshape(-1)
    if sectors is None:
        some = cut > 0
        idx = torch.nonzero(some).squeeze(1)
        zeros = torch.zeros_like(cut[idx])
        return (torch.cat([idx, idx]), torch.cat([zeros, cut[idx]]),
                torch.cat([-torch.ones_like(zeros), torch.ones_like(zeros)]))
    bits = sectors.reshape(-1, 1)
    k = torch.arange(count, device=bits.device)
    free = ((bits >> k) & 1) == 0  # (M, N)
    u_k = torch.arange(count + 1, device=cut.device, dtype=cut.dtype) / count  # (N+1,)
    no = torch.zeros_like(free[:, :1])
    left = torch.cat([no, free], dim=1) & (u_k <= cut[:, None])
    right = torch.cat([free, no], dim=1) & (u_k < cut[:, None])
    start, end = right & ~left, left & ~right
    cell = torch.floor(cut * count).long().clamp(0, count - 1)
    inside = (cut > cell.to(cut.dtype) / count) & (cut < 1.0) & free.gather(1, cell[:, None]).squeeze(1)
    i_s, k_s = torch.nonzero(start, as_tuple=True)
    i_e, k_e = torch.nonzero(end, as_tuple=True)
    i_h = torch.nonzero(inside).squeeze(1)
    idx = torch.cat([i_s, i_e, i_h])
    u = torch.cat([u_k[k_s], u_k[k_e], cut[i_h]])
    sign = torch.cat([-torch.ones_like(u_k[k_s]), torch.ones_like(u_k[k_e]), torch.ones_like(cut[i_h])])
    return idx, u, sign


def transfer_rows(tangent: torch.Tensor, horizon: torch.Tensor, sectors, count: int, weighting: str, n: torch.Tensor,
                  view: torch.Tensor, open_exact: bool = True) -> torch.Tensor:
    """``(P, 9)`` transfer of pixels given as rows: the slice record's ``tangent (P,3)``, ``horizon
    (P,2S)``, ``sectors (P,2S)`` int64 or ``None`` (``count`` sectors), the normal and ``V (P,3)``.
    ``open_exact``: the open hemisphere's part in closed form, the slices' for the blocked part."""
    p, halves = horizon.shape
    dtype = n.dtype
    psi = torch.arange(halves, device=n.device, dtype=dtype) * (2.0 * math.pi / halves)
    side = torch.linalg.cross(tangent, view, dim=-1)
    t = torch.cos(psi)[None, :, None] * tangent[:, None] + torch.sin(psi)[None, :, None] * side[:, None]  # (P,2S,3)
    a = (n * view).sum(-1, keepdim=True).expand(p, halves)
    b = (t * n[:, None]).sum(-1)
    r = torch.sqrt(a * a + b * b).clamp_min(1e-30)
    idx, u, sign = _ends(horizon, sectors, count)
    cos_g, sin_g = (a / r).reshape(-1)[idx], (b / r).reshape(-1)[idx]
    theta = angle_of_measure(u, cos_g, sin_g, weighting)
    moments = torch.zeros(p * halves, 7, device=n.device, dtype=dtype)
    moments.index_add_(0, idx, sign[:, None] * _antiderivatives(theta))
    moments = moments.reshape(p, halves, 7)
    if open_exact:
        # T = T_open - (quadrature of the open half slices - quadrature of their visible part): the
        # closed-form open value (Funk-Hecke) carries the azimuth quadrature's error of the blocked
        # directions only, so an unoccluded pixel is exact at any slice count (still unbiased under
        # rotated slices: the correction averages to zero)
        theta_max = 0.5 * math.pi + torch.atan2(b, a)
        moments = moments - (_antiderivatives(theta_max) - _antiderivatives(torch.zeros_like(theta_max)))
    g, q = linear_quadratic(n.device, dtype)
    v = view[:, None].expand(p, halves, 3)
    l_c, l_s = view @ g.T, torch.einsum("phk,ik->phi", t, g)  # (P,9), (P,2S,9)
    l_c = l_c[:, None].expand(p, halves, COEFFICIENTS)
    q_cc = torch.einsum("phj,ijk,phk->phi", v, q, v)
    q_cs = 2.0 * torch.einsum("phj,ijk,phk->phi", v, q, t)
    q_ss = torch.einsum("phj,ijk,phk->phi", t, q, t)
    a, b = a[..., None], b[..., None]
    m = moments[..., None, :]  # (P,2S,1,7)
    per_half = (a * l_c * m[..., 0] + (a * l_s + b * l_c) * m[..., 1] + b * l_s * m[..., 2]
                + a * q_cc * m[..., 3] + (a * q_cs + b * q_cc) * m[..., 4] + (a * q_ss + b * q_cs) * m[..., 5]
                + b * q_ss * m[..., 6])
    out = per_half.sum(1) * (2.0 * math.pi / halves)
    if open_exact:
        bands = torch.tensor([COSINE_BANDS[band_of(i)] for i in range(COEFFICIENTS)], device=n.device, dtype=dtype)
        out = out + basis(n) * bands
    return out
