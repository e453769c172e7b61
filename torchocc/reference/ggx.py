"""GGX for the ground truth, written apart from :mod:`torchocc.ggx` (which the estimators use), so
that an error in one shows up against the other (tests/test_ggx.py checks both against closed forms).

numpy, float64. Local frame: the macro normal at +z, directions pointing away from the surface.
Perceptual roughness ``r`` maps to ``alpha = r**2`` (docs/conventions.md). Sources:

* D: the Trowbridge-Reitz / GGX distribution, Walter, Marschner, Li and Torrance, "Microfacet
  Models for Refraction through Rough Surfaces" (EGSR 2007), eq. 33.
* Smith Lambda, G1 and the height-correlated G2: Heitz, "Understanding the Masking-Shadowing
  Function in Microfacet-Based BRDFs" (JCGT 3(2), 2014), eqs. 72 and 99.
* The distribution of visible normals D_v(h) = G1(v) max(0, v.h) D(h) / (n.v): Heitz 2014, eq. 2 (JCGT
  3(4)); sampled by the spherical-cap construction of Dupuy and Benyoub, "Sampling Visible GGX
  Normals with Spherical Caps" (HPG 2023): a different algorithm from the estimators' (Heitz 2018's
  projected disk), the same distribution.
* The reflected direction's density p(l) = D_v(h) / (4 |v.h|) (the Jacobian of reflection, Walter 2007 eq. 14).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["MIN_ALPHA", "alpha", "ndf", "smith_lambda", "masking", "masking_shadowing", "vndf_pdf",
           "sample_vndf", "reflected_pdf", "brdf_cos", "sample_reflection"]

# the same floor as the estimators' (below it the lobe is a numerical delta): a fact of the model
MIN_ALPHA = 1e-4


def alpha(roughness) -> np.ndarray:
    r = np.asarray(roughness, dtype=np.float64)
    return np.maximum(r * r, MIN_ALPHA)


def ndf(cos_h, a) -> np.ndarray:
    """D(h) for the cosine of h with the normal (0 below the surface): a^2 / (pi cos^4 (a^2 + tan^2)^2)."""
    c = np.asarray(cos_h, dtype=np.float64)
    a2 = np.asarray(a, dtype=np.float64) ** 2
    c2 = np.clip(c * c, 1e-300, 1.0)
    tan2 = (1.0 - c2) / c2
    value = a2 / (math.pi * c2 * c2 * (a2 + tan2) ** 2)
    return np.where(c > 0, value, 0.0)


def smith_lambda(cos_w, a) -> np.ndarray:
    """Lambda(w) = (sqrt(1 + a^2 tan^2 theta) - 1) / 2 (1/a^2 = 1/(a tan theta)^2 form kept finite at the pole)."""
    c = np.clip(np.abs(np.asarray(cos_w, dtype=np.float64)), 1e-300, 1.0)
    sin2 = np.clip(1.0 - c * c, 0.0, 1.0)
    a2 = np.asarray(a, dtype=np.float64) ** 2
    return (np.sqrt(1.0 + a2 * sin2 / (c * c)) - 1.0) / 2.0


def masking(cos_v, a) -> np.ndarray:
    """Smith G1(v) = 1 / (1 + Lambda(v)), 0 below the surface."""
    c = np.asarray(cos_v, dtype=np.float64)
    return np.where(c > 0, 1.0 / (1.0 + smith_lambda(c, a)), 0.0)


def masking_shadowing(cos_l, cos_v, a) -> np.ndarray:
    """Height-correlated Smith G2(l, v) = 1 / (1 + Lambda(l) + Lambda(v)), 0 if either is below."""
    cl, cv = np.asarray(cos_l, dtype=np.float64), np.asarray(cos_v, dtype=np.float64)
    value = 1.0 / (1.0 + smith_lambda(cl, a) + smith_lambda(cv, a))
    return np.where((cl > 0) & (cv > 0), value, 0.0)


def vndf_pdf(h, v, a) -> np.ndarray:
    """D_v(h) = G1(v) max(0, v.h) D(h) / (n.v): the density of the normals visible from ``v`` (per sr)."""
    h, v = np.asarray(h, dtype=np.float64), np.asarray(v, dtype=np.float64)
    vh = np.maximum((v * h).sum(-1), 0.0)
    return masking(v[..., 2], a) * vh * ndf(h[..., 2], a) / np.maximum(v[..., 2], 1e-300)


def sample_vndf(v, a, u1, u2) -> np.ndarray:
    """Visible normals for views ``v (...,3)`` (unit, upper hemisphere) from uniforms ``u1, u2``:
    the view stretched to the unit-roughness configuration, a direction drawn uniformly on the
    spherical cap of the unit sphere above the plane orthogonal to it, the half-way vector of the
    two unstretched (Dupuy and Benyoub 2023)."""
    v = np.asarray(v, dtype=np.float64)
    a = np.asarray(a, dtype=np.float64)
    stretched = np.stack(np.broadcast_arrays(a * v[..., 0], a * v[..., 1], v[..., 2]), axis=-1)
    stretched /= np.linalg.norm(stretched, axis=-1, keepdims=True)
    phi = 2.0 * math.pi * np.asarray(u1, dtype=np.float64)
    z = (1.0 - np.asarray(u2, dtype=np.float64)) * (1.0 + stretched[..., 2]) - stretched[..., 2]
    sin_t = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    cap = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), z], axis=-1)
    half = cap + stretched
    normal = np.stack(np.broadcast_arrays(a * half[..., 0], a * half[..., 1], half[..., 2]), axis=-1)
    return normal / np.linalg.norm(normal, axis=-1, keepdims=True)


def reflected_pdf(light, v, a) -> np.ndarray:
    """The density of ``light`` when ``h`` is drawn from D_v and ``light`` is ``v`` mirrored about it."""
    light, v = np.asarray(light, dtype=np.float64), np.asarray(v, dtype=np.float64)
    h = light + v
    h /= np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-300)
    return vndf_pdf(h, v, a) / np.maximum(4.0 * np.abs((v * h).sum(-1)), 1e-300)


def brdf_cos(light, v, a) -> np.ndarray:
    """The GGX specular BRDF times the cosine, Fresnel 1: D(h) G2(l, v) / (4 (n.v))."""
    light, v = np.asarray(light, dtype=np.float64), np.asarray(v, dtype=np.float64)
    h = light + v
    h /= np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-300)
    return ndf(h[..., 2], a) * masking_shadowing(light[..., 2], v[..., 2], a) / np.maximum(4.0 * v[..., 2], 1e-300)


def sample_reflection(v, a, u1, u2) -> tuple[np.ndarray, np.ndarray]:
    """Directions ``l`` (``v`` mirrored about visible normals) and their weights ``f cos / p``,
    each factor evaluated on its own (0 below the surface): the mean weight estimates ``int f cos``."""
    v = np.asarray(v, dtype=np.float64)
    h = sample_vndf(v, a, u1, u2)
    light = 2.0 * (v * h).sum(-1, keepdims=True) * h - v
    pdf = reflected_pdf(light, v, a)
    weight = np.where((light[..., 2] > 0) & (pdf > 0), brdf_cos(light, v, a) / np.maximum(pdf, 1e-300), 0.0)
    return light, weight
