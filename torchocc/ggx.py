"""GGX microfacet helpers shared by the GTSO bake, the runtime and the specular ground truth.

Conventions (docs/conventions.md; as in Karis 2013 and the paper §7): perceptual roughness ``r``, GGX ``alpha = r**2``
everywhere; height-correlated Smith masking-shadowing; Fresnel 1 in the occlusion integrals.
Directions are in a local frame with the normal at +z unless stated otherwise.
"""

from __future__ import annotations

import math

import torch

__all__ = ["orthonormal_basis", "reflected_samples", "MIN_ALPHA", "alpha_from_roughness", "smith_lambda", "g1", "g2", "ggx_d", "sample_vndf", "reflect"]

# Below this alpha the GGX lobe is a numerical delta; clamping keeps D and the bake finite.
MIN_ALPHA = 1e-4


def alpha_from_roughness(roughness: torch.Tensor) -> torch.Tensor:
    return (roughness * roughness).clamp_min(MIN_ALPHA)


def smith_lambda(cos_theta: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Smith Λ for GGX: (−1 + sqrt(1 + α² tan²θ)) / 2 (Heitz 2014)."""
    c2 = (cos_theta * cos_theta).clamp(1e-12, 1.0)
    tan2 = (1.0 - c2) / c2
    return 0.5 * (-1.0 + torch.sqrt(1.0 + alpha * alpha * tan2))


def g1(cos_v: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    return 1.0 / (1.0 + smith_lambda(cos_v, alpha))


def g2(cos_l: torch.Tensor, cos_v: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Height-correlated Smith G2 = 1 / (1 + Λ(l) + Λ(v))."""
    return 1.0 / (1.0 + smith_lambda(cos_l, alpha) + smith_lambda(cos_v, alpha))


def ggx_d(cos_h: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    a2 = alpha * alpha
    denom = cos_h * cos_h * (a2 - 1.0) + 1.0
    return a2 / (math.pi * denom * denom)


def reflect(v: torch.Tensor, h: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Mirror ``v`` about ``h``: ``2 (v·h) h − v`` (both pointing away from the surface)."""
    return 2.0 * (v * h).sum(dim, keepdim=True) * h - v


def sample_vndf(v: torch.Tensor, alpha: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor) -> torch.Tensor:
    """Sample a GGX visible normal for view ``v (...,3)`` (local frame, n = +z).

    Heitz 2018, "Sampling the GGX Distribution of Visible Normals" (JCGT 7(4)): stretch the view,
    sample a projected disk warped toward the view, unstretch. ``alpha``, ``u1``, ``u2``
    broadcast against ``v[..., 0]``. The reflected direction ``reflect(v, h)`` then has
    ``f cos / pdf = G2(l, v) / G1(v)`` (zero below the horizon).
    """
    vh = torch.stack([alpha * v[..., 0], alpha * v[..., 1], v[..., 2]], dim=-1)
    vh = vh / vh.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    lensq = vh[..., 0] ** 2 + vh[..., 1] ** 2
    inv = torch.rsqrt(lensq.clamp_min(1e-24))
    has = lensq > 1e-12
    t1 = torch.stack([torch.where(has, -vh[..., 1] * inv, torch.ones_like(lensq)),
                      torch.where(has, vh[..., 0] * inv, torch.zeros_like(lensq)),
                      torch.zeros_like(lensq)], dim=-1)
    t2 = torch.linalg.cross(vh, t1, dim=-1)
    r = torch.sqrt(u1)
    phi = 2.0 * math.pi * u2
    p1 = r * torch.cos(phi)
    p2 = r * torch.sin(phi)
    s = 0.5 * (1.0 + vh[..., 2])
    p2 = (1.0 - s) * torch.sqrt((1.0 - p1 * p1).clamp_min(0.0)) + s * p2
    pz = torch.sqrt((1.0 - p1 * p1 - p2 * p2).clamp_min(0.0))
    nh = p1[..., None] * t1 + p2[..., None] * t2 + pz[..., None] * vh
    ne = torch.stack([alpha * nh[..., 0], alpha * nh[..., 1], nh[..., 2].clamp_min(0.0)], dim=-1)
    return ne / ne.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def orthonormal_basis(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit tangents completing unit normals ``n (...,3)`` (Duff et al. 2017, branchless)."""
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    sign = torch.where(z >= 0, torch.ones_like(z), -torch.ones_like(z))
    a = -1.0 / (sign + z)
    b = x * y * a
    t1 = torch.stack([1.0 + sign * x * x * a, sign * b, -sign * x], dim=-1)
    t2 = torch.stack([b, sign + y * y * a, -y], dim=-1)
    return t1, t2


def reflected_samples(v: torch.Tensor, alpha: torch.Tensor, u1: torch.Tensor, u2: torch.Tensor):
    """Directions ``l`` reflected about GGX visible normals for view ``v (...,3)`` (local frame,
    :func:`sample_vndf`), and their weights ``w = f cos / pdf = G2(l, v) / G1(v)`` (Heitz 2018),
    zero below the horizon: ``∫ f cos`` is estimated by the mean of ``w``. Returns ``(l, w)``."""
    light = reflect(v, sample_vndf(v, alpha, u1, u2))
    cos_l = light[..., 2]
    cos_v = v[..., 2]
    return light, torch.where(cos_l > 0, g2(cos_l, cos_v, alpha) / g1(cos_v, alpha), 0.0)
