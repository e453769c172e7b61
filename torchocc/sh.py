"""Real spherical harmonics up to band 2 (nine coefficients) or band 3 (sixteen): evaluation,
projection, rotation and the cosine lobe's convolution (docs/shading.md, "Spherical harmonics").

Basis and ordering: coefficient ``i = l (l + 1) + m`` for ``l = 0..2`` (or ``0..3``), ``m = -l..l``,
orthonormal on the unit sphere, without the Condon-Shortley phase (as Ramamoorthi and Hanrahan 2001
write them for bands 0..2), in whatever frame the directions are given::

    Y_0 = 0.282095
    Y_1 = 0.488603 y      Y_2 = 0.488603 z      Y_3 = 0.488603 x
    Y_4 = 1.092548 xy     Y_5 = 1.092548 yz     Y_6 = 0.315392 (3 z^2 - 1)
    Y_7 = 1.092548 xz     Y_8 = 0.546274 (x^2 - y^2)
    Y_9  = 0.590044 y (3 x^2 - y^2)   Y_10 = 2.890611 xyz          Y_11 = 0.457046 y (5 z^2 - 1)
    Y_12 = 0.373176 z (5 z^2 - 3)     Y_13 = 0.457046 x (5 z^2 - 1) Y_14 = 1.445306 z (x^2 - y^2)
    Y_15 = 0.590044 x (x^2 - 3 y^2)

A function's ``order`` is its highest band (2 or 3); the functions that take coefficients read
the order from their count (9 or 16).

Every function is a plain tensor op, batched over leading dimensions, and differentiable.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch

from ._checks import InputError

__all__ = ["COEFFICIENTS", "COSINE_BANDS", "ORDERS", "basis", "coefficient_count", "order_of", "linear_quadratic", "cubic_forms",
           "cosine_lobe", "irradiance", "rotation", "rotate", "band_of"]

COEFFICIENTS = 9  # bands l = 0, 1, 2 (the default order)
ORDERS = (2, 3)  # the highest bands this module evaluates

# The normalisation constants: sqrt((2l+1)/(4 pi) (l-|m|)!/(l+|m|)!) times the real forms' factors.
_C0 = 0.5 * math.sqrt(1.0 / math.pi)
_C1 = math.sqrt(3.0 / (4.0 * math.pi))
_C2 = 0.5 * math.sqrt(15.0 / math.pi)
_C20 = 0.25 * math.sqrt(5.0 / math.pi)
_C22 = 0.25 * math.sqrt(15.0 / math.pi)
# band 3, from the same normalisation (m = 3, 2, 1, 0)
_C33 = 0.25 * math.sqrt(35.0 / (2.0 * math.pi))
_C32 = 0.5 * math.sqrt(105.0 / math.pi)
_C31 = 0.25 * math.sqrt(21.0 / (2.0 * math.pi))
_C30 = 0.25 * math.sqrt(7.0 / math.pi)

# The clamped cosine max(0, cos) in bands 0..3 (Funk-Hecke; Ramamoorthi and Hanrahan 2001, eq. 8, whose
# A_l vanishes for every odd l > 1): the irradiance of radiance L is E(n) = sum_l A_l sum_m L_lm Y_lm(n).
COSINE_BANDS = (math.pi, 2.0 * math.pi / 3.0, math.pi / 4.0, 0.0)


def coefficient_count(order: int) -> int:
    """The number of coefficients of bands ``0..order``: 9 for order 2, 16 for order 3."""
    if order not in ORDERS:
        raise InputError(f"spherical harmonics: order {order}: expected one of {ORDERS}")
    return (order + 1) ** 2


def order_of(count: int, what: str) -> int:
    """The order of ``count`` coefficients (9: 2, 16: 3), or an error naming ``what``."""
    for order in ORDERS:
        if count == (order + 1) ** 2:
            return order
    raise InputError(f"{what}: {count} SH coefficients; expected 9 (bands 0..2) or 16 (bands 0..3)")


def band_of(i: int) -> int:
    """The band ``l`` of coefficient ``i``."""
    return int(math.isqrt(i))


def basis(d: torch.Tensor, order: int = 2) -> torch.Tensor:
    """``(..., 9)`` (``order`` 2) or ``(..., 16)`` (``order`` 3): the basis at unit directions ``d (..., 3)``."""
    coefficient_count(order)
    x, y, z = d.unbind(-1)
    rows = [
        torch.full_like(x, _C0),
        _C1 * y, _C1 * z, _C1 * x,
        _C2 * x * y, _C2 * y * z, _C20 * (3.0 * z * z - 1.0), _C2 * x * z, _C22 * (x * x - y * y),
    ]
    if order == 3:
        x2, y2, z2 = x * x, y * y, z * z
        rows += [_C33 * y * (3.0 * x2 - y2), _C32 * x * y * z, _C31 * y * (5.0 * z2 - 1.0), _C30 * z * (5.0 * z2 - 3.0),
                 _C31 * x * (5.0 * z2 - 1.0), 0.5 * _C32 * z * (x2 - y2), _C33 * x * (x2 - 3.0 * y2)]
    return torch.stack(rows, dim=-1)


@lru_cache(maxsize=8)
def _linear_quadratic_cpu() -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.zeros(9, 3, dtype=torch.float64)
    q = torch.zeros(9, 3, 3, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    q[0] = _C0 * eye  # the constant as C0 |w|^2
    g[1, 1] = g[2, 2] = g[3, 0] = _C1
    for i, (r, c) in ((4, (0, 1)), (5, (1, 2)), (7, (0, 2))):
        q[i, r, c] = q[i, c, r] = 0.5 * _C2
    q[6] = _C20 * (3.0 * torch.outer(eye[2], eye[2]) - eye)
    q[8, 0, 0], q[8, 1, 1] = _C22, -_C22
    return g, q


# band 3 as homogeneous cubics on unit w (the odd band's lower terms times |w|^2): per coefficient
# 9..15, {(i, j, k) with i <= j <= k (0 = x, 1 = y, 2 = z): factor} of the monomial w_i w_j w_k
_CUBICS = (
    {(0, 0, 1): 3.0 * _C33, (1, 1, 1): -_C33},  # y (3 x^2 - y^2)
    {(0, 1, 2): _C32},  # xyz
    {(1, 2, 2): 4.0 * _C31, (0, 0, 1): -_C31, (1, 1, 1): -_C31},  # y (5 z^2 - 1) = y (4 z^2 - x^2 - y^2)
    {(2, 2, 2): 2.0 * _C30, (0, 0, 2): -3.0 * _C30, (1, 1, 2): -3.0 * _C30},  # z (5 z^2 - 3) = z (2 z^2 - 3 x^2 - 3 y^2)
    {(0, 2, 2): 4.0 * _C31, (0, 0, 0): -_C31, (0, 1, 1): -_C31},  # x (5 z^2 - 1)
    {(0, 0, 2): 0.5 * _C32, (1, 1, 2): -0.5 * _C32},  # z (x^2 - y^2)
    {(0, 0, 0): _C33, (0, 1, 1): -3.0 * _C33},  # x (x^2 - 3 y^2)
)


def cubic_forms() -> tuple:
    """Band 3's seven functions as homogeneous cubics on unit ``w``: per coefficient 9..15 a dict
    ``{(i, j, k): factor}`` of the monomials ``w_i w_j w_k`` (``i <= j <= k``; 0, 1, 2 = x, y, z), so
    that a restriction to a great circle is a trigonometric polynomial (the slice integral of
    docs/shading.md, "Band 3")."""
    return _CUBICS


def linear_quadratic(device=None, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """The basis as ``Y_i(w) = g_i . w + w^T Q_i w`` on unit ``w``: ``g (9,3)``, symmetric ``Q (9,3,3)``
    (the constants folded into ``Q`` as multiples of ``|w|^2``), so that a restriction of the
    basis to a great circle is a trigonometric polynomial (the slice integral of docs/shading.md)."""
    g, q = _linear_quadratic_cpu()
    return g.to(device=device, dtype=dtype), q.to(device=device, dtype=dtype)


def cosine_lobe(normal: torch.Tensor, order: int = 2) -> torch.Tensor:
    """``(..., 9)`` (or ``(..., 16)`` for ``order`` 3): the clamped cosine ``max(0, n.w)`` about unit
    normals ``(..., 3)``, projected: ``A_l Y_i(n)`` (Funk-Hecke; band 3 is zero). It is the transfer
    of an unoccluded point, and its dot product with a light's coefficients the light's irradiance."""
    count = coefficient_count(order)
    bands = torch.tensor([COSINE_BANDS[band_of(i)] for i in range(count)], device=normal.device,
                         dtype=normal.dtype)
    return basis(normal, order) * bands


def irradiance(coefficients: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    """Irradiance ``E(n) = ∫ L(w) max(0, n.w) dw`` of radiance with SH ``coefficients (9, C)`` (or
    ``(16, C)``, whose band 3 the clamped cosine does not see) at unit normals ``(..., 3)`` (the same
    frame): ``(..., C)``. Exact for radiance that is band-limited to ``l <= 3``; the clamped cosine's
    own bands above 3 are what it leaves out (docs/shading.md)."""
    if coefficients.dim() != 2:
        raise InputError(f"irradiance: coefficients: expected (9, C) or (16, C), got {tuple(coefficients.shape)}")
    order = order_of(coefficients.shape[0], "irradiance: coefficients")
    return cosine_lobe(normal, order) @ coefficients.to(normal.dtype)


@lru_cache(maxsize=4)
def _fit_directions(count: int = 64) -> torch.Tensor:
    # fixed, well spread directions (a Fibonacci sphere) for the rotation's least-squares fit
    i = torch.arange(count, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = torch.sqrt(1.0 - z * z)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


def rotation(r: torch.Tensor, order: int = 2) -> torch.Tensor:
    """``(..., 9, 9)`` (``(..., 16, 16)`` for ``order`` 3): the matrix ``M`` with ``f'(w) = f(R^T w)`` for ``c' = M c``, for rotations
    ``R (..., 3, 3)``: coefficients of a function given in a frame ``A`` re-expressed in a frame
    ``B`` for ``R`` = B_from_A (for instance the view-space transfer in world space with the
    camera pose's rotation). Exact up to rounding: each band is closed under rotation, so the
    least-squares fit over 64 directions reproduces it (computed in float64)."""
    if r.shape[-2:] != (3, 3):
        raise InputError(f"rotation: expected (..., 3, 3) matrices, got {tuple(r.shape)}")
    d = _fit_directions().to(r.device)
    rd = r.to(torch.float64)
    y = basis(d, order)  # (K, 9|16)
    rotated = basis(torch.einsum("...ji,kj->...ki", rd, d), order)  # Y(R^T d_k): (..., K, 9|16)
    # as rows: Y(R^T d_k) = Y(d_k) A, so f(R^T d) = c . Y(R^T d) = (A c) . Y(d): M = A
    return (torch.linalg.pinv(y) @ rotated).to(r.dtype)


def rotate(coefficients: torch.Tensor, r: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Coefficients along ``dim`` (9 or 16 of them; per-pixel images ``(B,9,H,W)`` by default) rotated
    by ``R``: ``(3,3)`` or one per batch element ``(B,3,3)``; see :func:`rotation`."""
    order = order_of(coefficients.shape[dim], f"rotate: along dim {dim} of {tuple(coefficients.shape)}")
    m = rotation(r, order).to(coefficients.dtype)
    c = coefficients.movedim(dim, -1)
    if m.dim() == 2:
        out = c @ m.T
    else:
        if m.shape[0] != c.shape[0]:
            raise InputError(f"rotate: {m.shape[0]} rotations for a batch of {c.shape[0]}")
        out = torch.einsum("b...j,bij->b...i", c, m)
    return out.movedim(-1, dim)
