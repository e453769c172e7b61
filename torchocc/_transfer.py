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

Band 3 (``transfer="sh3"``, sixteen coefficients) takes a second route to the same exact integral,
:func:`_fourier_rows`: on a half slice the integrand is a trigonometric polynomial of degree at most
``order + 2`` in ``theta``, so it is known exactly from ``N = 2 order + 6`` equally spaced samples on
the whole circle, and so is its antiderivative: ``∫ f = sum_k f(theta_k) W_k(theta)`` with the
weights ``W_k`` of :func:`_fourier_weights` (docs/shading.md, "Band 3").
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch

from .sh import COEFFICIENTS, basis, coefficient_count, cosine_lobe, linear_quadratic

__all__ = ["angle_of_measure", "transfer_rows"]

_NEWTON = 8  # iterations from the first guess below: float32's precision (measured 3.5e-6 worst in u, as with 12)
# a horizon within this of the tangent plane is open: the float32 rounding of a half slice that
# nothing blocks (40% of the inversions of a frame were such, each worth under 1e-6 of a half slice)
_OPEN = 1.0 - 1e-6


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
        # first guess: the better of the gamma = 0 solution, scaled, and either end's quadratic: covered ~ cos(gamma) theta^2 / 2 near V, and
        # edge - covered ~ cos(gamma) (theta_max - theta)^2 / 2 near the tangent plane (the slope
        # vanishes at both ends, where a plain Newton start converges slowly)
        k = 2.0 * edge / cos_g.clamp_min(1e-6)
        near_v = torch.sqrt(k * u.clamp(0.0, 1.0))
        near_plane = theta_max - torch.sqrt(k * (1.0 - u).clamp(0.0, 1.0))
        ends = torch.where(u < 0.5, near_v, near_plane).clamp(torch.zeros_like(theta_max), theta_max)
        scaled = torch.asin(torch.sqrt(u.clamp(0.0, 1.0))) * (theta_max / (0.5 * math.pi))  # exact for gamma = 0

        def excess(x):  # covered(x) - target
            sx = torch.sin(x)
            return 0.5 * cos_g * sx * sx + 0.5 * sin_g * _theta_minus_sin_cos(x) - target

        # the closer of the two; within 5% of an end the quadratic (float32 residuals cannot tell there)
        theta = torch.where((excess(ends).abs() < excess(scaled).abs()) | (u < 0.05) | (u > 0.95), ends, scaled)
        for _ in range(_NEWTON):
            s, c = torch.sin(theta), torch.cos(theta)
            f = excess(theta)
            lo = torch.where(f < 0, theta, lo)
            hi = torch.where(f >= 0, theta, hi)
            slope = s * (c * cos_g + s * sin_g)
            step = theta - f / torch.where(slope > 1e-12, slope, torch.ones_like(slope))
            inside = (slope > 1e-12) & (step >= lo) & (step <= hi)
            theta = torch.where(inside, step, 0.5 * (lo + hi))
    theta = torch.where(u <= 0, torch.zeros_like(theta), theta)
    return torch.where(u >= 1, theta_max, theta.clamp(max=theta_max))


@lru_cache(maxsize=4)
def _byte_bits(device) -> torch.Tensor:
    # (256, 8) bool: bit i of byte value b
    b = torch.arange(256, device=device)
    return ((b[:, None] >> torch.arange(8, device=device)) & 1).bool()


def _bits(x: torch.Tensor, count: int) -> torch.Tensor:
    """``(A, count)`` bool: the low ``count`` bits of int64 ``x (A,)``, bit ``k`` in column ``k`` (a byte
    table read: far cheaper than ``count`` shifts of int64)."""
    byte = torch.stack([(x >> (8 * i)) & 255 for i in range((count + 7) // 8)], dim=1)  # (A, bytes), low first
    return _byte_bits(x.device)[byte].reshape(x.shape[0], -1)[:, :count]


def _ends(horizon: torch.Tensor, sectors, count: int):
    """The visible runs of each half slice (``horizon (A,)``, ``sectors (A,)`` int64 or ``None``) as
    signed ends ``(index, u, sign)``: +1 where a run ends, -1 where one starts (the integral over
    the runs is ``sum sign G(theta(u))``). Bit ``k`` of a mask is cell ``[k/N, (k+1)/N)``."""
    cut = torch.where(horizon >= _OPEN, torch.ones_like(horizon), horizon.clamp_min(0.0))
    if sectors is None:
        idx = torch.nonzero(cut > 0).squeeze(1)
        zeros = torch.zeros_like(cut[idx])
        return (torch.cat([idx, idx]), torch.cat([zeros, cut[idx]]),
                torch.cat([-torch.ones_like(zeros), torch.ones_like(zeros)]))
    one = torch.ones((), dtype=torch.int64, device=sectors.device)
    free = ~sectors & ((one << count) - 1)
    # the cells wholly below the horizon, and the one it cuts (visible up to the horizon if free)
    cell = torch.floor(cut * count).long().clamp(0, count)
    below = free & ((one << cell) - 1)
    partial = (cell < count) & (cut > cell.to(cut.dtype) / count) & (((free >> cell.clamp(max=count - 1)) & 1) == 1)
    runs = below | torch.where(partial, one << cell.clamp(max=count - 1), torch.zeros_like(below))
    starts = runs & ~(runs << 1)
    ends = runs & ~(runs >> 1)
    i_s, k_s = torch.nonzero(_bits(starts, count), as_tuple=True)
    i_e, k_e = torch.nonzero(_bits(ends, count), as_tuple=True)
    u_s = k_s.to(cut.dtype) / count
    # a run ends at its last cell's top, or at the horizon in the cell that the horizon cuts
    u_e = torch.where(partial[i_e] & (k_e == cell[i_e]), cut[i_e], (k_e + 1).to(cut.dtype) / count)
    return (torch.cat([i_s, i_e]), torch.cat([u_s, u_e]),
            torch.cat([-torch.ones_like(u_s), torch.ones_like(u_e)]))


def _fourier_nodes(order: int, like: torch.Tensor) -> torch.Tensor:
    """``(N,)``: the ``N = 2 order + 6`` equally spaced angles ``theta_k = 2 pi k / N`` on which
    :func:`_fourier_rows` samples an integrand of degree ``order + 2``."""
    n = 2 * (order + 2) + 2
    return torch.arange(n, device=like.device, dtype=like.dtype) * (2.0 * math.pi / n)


def _fourier_weights(theta: torch.Tensor, order: int) -> torch.Tensor:
    """``(..., N)``: ``W_k(theta) = (theta + sum_{m=1..M} (2/m) sin(m (theta - theta_k))) / N`` for the
    ``N = 2 order + 6`` angles ``theta_k = 2 pi k / N`` and ``M = order + 2``. For every trigonometric
    polynomial ``f`` of degree ``<= M``, ``sum_k f(theta_k) (W_k(b) - W_k(a))`` is ``∫_a^b f``: the
    samples' discrete Fourier transform gives ``f``'s coefficients exactly (``N > 2 M``), and each
    term's antiderivative is the sine above."""
    nodes = _fourier_nodes(order, theta)
    x = theta[..., None] - nodes  # (..., N)
    out = theta[..., None].expand_as(x).clone()
    for m in range(1, order + 3):  # m = 1..M
        out = out + (2.0 / m) * torch.sin(m * x)
    return out / nodes.numel()


def _fourier_rows(t, v, a, b, idx, theta, sign, theta_max, order: int, open_exact: bool) -> torch.Tensor:
    """``(A, C)``: each half slice's integral ``∫ (n.w) Y(w) sin(theta) dtheta`` over its visible runs
    (ends ``theta`` of half ``idx`` with ``sign``), less the whole half's with ``open_exact``; the
    integrand sampled at the ``N`` angles of :func:`_fourier_weights` (``t, v`` and ``n.v = a``,
    ``n.t = b`` per half)."""
    nodes = _fourier_nodes(order, v)
    c, s = torch.cos(nodes), torch.sin(nodes)  # (N,)
    w = c[None, :, None] * v[:, None, :] + s[None, :, None] * t[:, None, :]  # (A, N, 3)
    integrand = ((a[:, None] * c + b[:, None] * s) * s)[..., None] * basis(w, order)  # (A, N, C)
    weights = torch.zeros(v.shape[0], nodes.numel(), device=v.device, dtype=v.dtype)
    weights.index_add_(0, idx, sign[:, None] * _fourier_weights(theta, order))
    if open_exact:
        weights = weights - (_fourier_weights(theta_max, order) - _fourier_weights(torch.zeros_like(theta_max), order))
    return torch.einsum("an,anc->ac", weights, integrand)


def transfer_rows(tangent: torch.Tensor, horizon: torch.Tensor, sectors, count: int, weighting: str, n: torch.Tensor,
                  view: torch.Tensor, open_exact: bool = True, order: int = 2, fourier: bool = False) -> torch.Tensor:
    """``(P, 9)`` (``order`` 3: ``(P, 16)``) transfer of pixels given as rows: the slice record's
    ``tangent (P,3)``, ``horizon (P,2S)``, ``sectors (P,2S)`` int64 or ``None`` (``count`` sectors),
    the normal and ``V (P,3)``. ``open_exact``: the open hemisphere's part in closed form, the slices'
    for the blocked part; the half slices that nothing blocks then cancel out and are skipped.
    Order 2 integrates the monomials in closed form; order 3 (or ``fourier``) samples the integrand
    (:func:`_fourier_rows`)."""
    p, halves = horizon.shape
    coefficients = coefficient_count(order)
    dtype = n.dtype
    out = torch.zeros(p, coefficients, device=n.device, dtype=dtype)
    if open_exact:
        out = cosine_lobe(n, order)
        active = horizon < _OPEN
        if sectors is not None:
            active = active | (sectors != 0)
        half = torch.nonzero(active.reshape(-1)).squeeze(1)
    else:
        half = torch.arange(p * halves, device=n.device)
    if half.numel() == 0:
        return out
    pixel, j = half // halves, half % halves
    psi = j.to(dtype) * (2.0 * math.pi / halves)
    v, nn_ = view[pixel], n[pixel]
    side = torch.linalg.cross(tangent[pixel], v, dim=-1)
    t = torch.cos(psi)[:, None] * tangent[pixel] + torch.sin(psi)[:, None] * side  # (A,3): each half's t_j
    a = (nn_ * v).sum(-1)
    b = (nn_ * t).sum(-1)
    r = torch.sqrt(a * a + b * b).clamp_min(1e-30)
    cos_g, sin_g = a / r, b / r
    idx, u, sign = _ends(horizon.reshape(-1)[half], None if sectors is None else sectors.reshape(-1)[half], count)
    theta_max = 0.5 * math.pi + torch.atan2(sin_g, cos_g)
    theta = torch.where(u >= 1.0, theta_max[idx], torch.zeros_like(u))
    inner = torch.nonzero((u > 0.0) & (u < 1.0)).squeeze(1)  # the ends that need the inversion
    theta[inner] = angle_of_measure(u[inner], cos_g[idx[inner]], sin_g[idx[inner]], weighting)
    if order != 2 or fourier:
        per_half = _fourier_rows(t, v, a, b, idx, theta, sign, theta_max, order, open_exact)
        summed = torch.zeros(p, coefficients, device=n.device, dtype=dtype)
        summed.index_add_(0, pixel, per_half)
        return out + summed * (2.0 * math.pi / halves)
    moments = torch.zeros(half.numel(), 7, device=n.device, dtype=dtype)
    moments.index_add_(0, idx, sign[:, None] * _antiderivatives(theta))
    if open_exact:
        # T = T_open - (quadrature of the open half slices - quadrature of their visible part): the
        # closed-form open value (Funk-Hecke) carries the azimuth quadrature's error of the blocked
        # directions only, so an unoccluded pixel is exact at any slice count (still unbiased under
        # rotated slices: the correction averages to zero)
        moments = moments - (_antiderivatives(theta_max) - _antiderivatives(torch.zeros_like(theta_max)))
    # per half: sum_m coefficient_m M_m regrouped by the basis' parts, so that the nine functions
    # enter once per pixel: (n.w) Y sin = g.(v w_c + t w_s) + Q : (w_cc v v + w_cs (v t + t v) + w_ss t t)
    m = moments
    w_c, w_s = a * m[:, 0] + b * m[:, 1], a * m[:, 1] + b * m[:, 2]
    w_cc, w_cs, w_ss = a * m[:, 3] + b * m[:, 4], a * m[:, 4] + b * m[:, 5], a * m[:, 5] + b * m[:, 6]
    linear = v * w_c[:, None] + t * w_s[:, None]  # (A,3)
    vt = v[:, :, None] * t[:, None, :]
    quad = (w_cc[:, None, None] * (v[:, :, None] * v[:, None, :]) + w_cs[:, None, None] * (vt + vt.transpose(1, 2))
            + w_ss[:, None, None] * (t[:, :, None] * t[:, None, :]))  # (A,3,3)
    per_pixel = torch.zeros(p, 12, device=n.device, dtype=dtype)
    per_pixel.index_add_(0, pixel, torch.cat([linear, quad.reshape(-1, 9)], dim=1))
    g, q = linear_quadratic(n.device, dtype)
    weights = torch.cat([g.T, q.reshape(COEFFICIENTS, 9).T], dim=0)  # (12, 9)
    return out + (per_pixel @ weights) * (2.0 * math.pi / halves)
