"""Multi-bounce (coloured) ambient occlusion: the paper's cubic fit (Jimenez et al. 2016, §5).

``V_multi = max(x, ((a x + b) x + c) x)`` per RGB channel of the albedo, with
``a = 2.0404 ρ − 0.3324``, ``b = −4.7951 ρ + 0.6417``, ``c = 2.7552 ρ + 0.6903``
(constants as in the paper and in UE, HDRP, Filament and Blender). Outgoing radiance
under a white dome is then ``albedo * V_multi``. ``scripts/fit_multibounce.py`` refits the
coefficients from our own Monte Carlo renders.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

from ._checks import InputError, check_shape, check_tensor, compute_dtype

__all__ = ["PAPER_COEFFICIENTS", "multibounce", "MultiBounce"]

# (slope, intercept) in albedo for a, b, c of the cubic: paper §5.
PAPER_COEFFICIENTS = ((2.0404, -0.3324), (-4.7951, 0.6417), (2.7552, 0.6903))


def multibounce(
    visibility: torch.Tensor,
    albedo: torch.Tensor,
    coefficients: Sequence[Sequence[float]] = PAPER_COEFFICIENTS,
) -> torch.Tensor:
    """Multi-bounce visibility ``(B,3,H,W)`` from single-bounce visibility and albedo.

    Args:
        visibility: ``(B,1,H,W)`` single-bounce (cosine-weighted) visibility in [0,1].
        albedo: ``(B,3,H,W)`` linear albedo in [0,1] (or ``(B,1,H,W)`` for grey).
        coefficients: ``((a1, a0), (b1, b0), (c1, c0))`` with ``a = a1 ρ + a0`` etc.

    Returns:
        ``(B,C,H,W)`` with ``C`` the albedo's channel count, in the visibility's dtype.
    """
    check_tensor(visibility, "visibility")
    check_tensor(albedo, "albedo")
    vs = check_shape(visibility, ["B", "1", "H", "W"], "visibility")
    if albedo.dim() != 4 or albedo.shape[1] not in (1, 3):
        raise InputError(f"albedo: expected shape (B, 3, H, W) or (B, 1, H, W), got {tuple(albedo.shape)}")
    if (albedo.shape[0], albedo.shape[2], albedo.shape[3]) != (vs["B"], vs["H"], vs["W"]):
        raise InputError(f"albedo: shape {tuple(albedo.shape)} does not match visibility {tuple(visibility.shape)}")
    work = compute_dtype(visibility.dtype)
    x = visibility.to(work)
    rho = albedo.to(device=x.device, dtype=work)
    (a1, a0), (b1, b0), (c1, c0) = coefficients
    a = a1 * rho + a0
    b = b1 * rho + b0
    c = c1 * rho + c0
    cubic = ((a * x + b) * x + c) * x
    return torch.maximum(x, cubic).to(visibility.dtype)


class MultiBounce(nn.Module):
    """Module form of :func:`multibounce`; the six coefficients are plain floats (no device state)."""

    def __init__(self, coefficients: Sequence[Sequence[float]] = PAPER_COEFFICIENTS) -> None:
        super().__init__()
        coeffs = tuple(tuple(float(v) for v in pair) for pair in coefficients)
        if len(coeffs) != 3 or any(len(pair) != 2 for pair in coeffs):
            raise InputError(f"coefficients: expected ((a1, a0), (b1, b0), (c1, c0)), got {coefficients!r}")
        self.coefficients = coeffs

    def forward(self, visibility: torch.Tensor, albedo: torch.Tensor) -> torch.Tensor:
        return multibounce(visibility, albedo, self.coefficients)

    def extra_repr(self) -> str:
        return f"coefficients={self.coefficients}"


def fit_cubic(x: torch.Tensor, y: torch.Tensor) -> tuple[float, float, float]:
    """Least-squares ``y ≈ ((a x + b) x + c) x`` (a cubic without constant term, as the paper fits)."""
    x = x.double().flatten()
    y = y.double().flatten()
    design = torch.stack([x**3, x**2, x], dim=1)
    sol = torch.linalg.lstsq(design, y[:, None]).solution[:, 0]
    return float(sol[0]), float(sol[1]), float(sol[2])


def fit_linear_in_albedo(albedos: Sequence[float], cubics: Sequence[Sequence[float]]) -> tuple[tuple[float, float], ...]:
    """Fit each of a, b, c linearly in albedo: returns ``((a1, a0), (b1, b0), (c1, c0))``."""
    rho = torch.tensor(albedos, dtype=torch.float64)
    coeffs = torch.tensor(cubics, dtype=torch.float64)  # (n, 3)
    design = torch.stack([rho, torch.ones_like(rho)], dim=1)
    sol = torch.linalg.lstsq(design, coeffs).solution  # (2, 3): slope, intercept per coefficient
    return tuple((float(sol[0, i]), float(sol[1, i])) for i in range(3))
