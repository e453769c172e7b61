"""GGX against closed forms, twice: the estimators' torchocc.ggx and the ground truth's
torchocc.reference.ggx (written apart, with another visible-normal sampler), then each other.

Quadratures are midpoint rules in (theta, phi) fine enough that their own error is below the
tolerances (stated per test); Monte Carlo tolerances are 4 standard errors of the estimate."""

import math

import numpy as np
import pytest
import torch

from torchocc import ggx
from torchocc.reference import ggx as ref

ALPHAS = (0.02, 0.1, 0.3, 0.6, 1.0)


def _sphere_grid(n_theta=800, n_phi=400, upper=True):
    """Midpoint directions over the upper hemisphere (or the sphere) and their solid angles."""
    top = math.pi / 2 if upper else math.pi
    t = (np.arange(n_theta) + 0.5) * top / n_theta
    p = (np.arange(n_phi) + 0.5) * 2 * math.pi / n_phi
    tt, pp = np.meshgrid(t, p, indexing="ij")
    d = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], axis=-1)
    return d, np.sin(tt) * (top / n_theta) * (2 * math.pi / n_phi)


def _theta_grid(a, n=200000):
    """A midpoint grid in theta for 1-D integrals of isotropic functions, refined toward the pole
    where a narrow lobe (small alpha) lives: theta = (pi/2) s^2."""
    s = (np.arange(n) + 0.5) / n
    theta = 0.5 * math.pi * s * s
    dtheta = math.pi * s / n
    return theta, dtheta


@pytest.mark.parametrize("a", ALPHAS)
def test_d_is_normalised_over_projected_area(a):
    """int D(h) (n.h) dw = 1 (Walter 2007 eq. 4); the quadrature's error, measured over these
    alphas for both implementations, is at most 2.1e-11 (bound 1.5x)."""
    theta, dtheta = _theta_grid(a)
    w = 2 * math.pi * np.cos(theta) * np.sin(theta) * dtheta
    assert abs(float((ref.ndf(np.cos(theta), a) * w).sum()) - 1.0) <= 3.1e-11
    d = ggx.ggx_d(torch.from_numpy(np.cos(theta)), torch.tensor(a, dtype=torch.float64)).numpy()
    assert abs(float((d * w).sum()) - 1.0) <= 3.1e-11


@pytest.mark.parametrize("a", (0.1, 0.3, 0.6, 1.0))
@pytest.mark.parametrize("theta_v", (0.0, 0.6, 1.2, 1.5))
def test_masking_conserves_projected_area(a, theta_v):
    """Heitz 2014 eq. 7: int G1(v) max(0, v.h) D(h) dw_h = n.v (the visible microfacets project to the
    macro surface), i.e. the density of visible normals integrates to 1; the hemisphere quadrature at
    800x400 leaves at most 3.2e-5 over these cases (measured; bound 1.5x)."""
    v = np.array([math.sin(theta_v), 0.0, math.cos(theta_v)])
    h, dw = _sphere_grid()
    assert abs(float((ref.vndf_pdf(h, v, a) * dw).sum()) - 1.0) <= 4.8e-5
    vh = np.maximum(h @ v, 0.0)
    g1 = ggx.g1(torch.tensor(v[2], dtype=torch.float64), torch.tensor(a, dtype=torch.float64)).item()
    d = ggx.ggx_d(torch.from_numpy(h[..., 2]), torch.tensor(a, dtype=torch.float64)).numpy()
    assert abs(float((g1 * vh * d * dw).sum()) - v[2]) <= 4.8e-5


def test_smith_limits_and_the_two_implementations_agree():
    """G1 = 1 at normal incidence and for a vanishing roughness, 0 at grazing, Lambda(alpha = 1) =
    (1/cos - 1)/2 in closed form; torchocc.ggx and the reference agree on D, G1 and G2 to 1e-12."""
    a = np.array(ALPHAS)
    assert np.allclose(ref.masking(1.0, a), 1.0) and np.allclose(ref.masking(1e-9, a), 0.0, atol=1e-6)
    assert abs(float(ref.masking(0.3, 1e-6)) - 1.0) <= 1e-9
    c = np.linspace(0.05, 1.0, 40)
    assert np.allclose(ref.smith_lambda(c, 1.0), (1.0 / c - 1.0) / 2.0, rtol=1e-12)
    cc, aa = np.meshgrid(c, a)
    ct, at = torch.from_numpy(cc), torch.from_numpy(aa)
    assert np.allclose(ggx.ggx_d(ct, at).numpy(), ref.ndf(cc, aa), rtol=1e-12)
    assert np.allclose(ggx.g1(ct, at).numpy(), ref.masking(cc, aa), rtol=1e-12)
    assert np.allclose(ggx.g2(ct, ct.flip(-1), at).numpy(), ref.masking_shadowing(cc, cc[:, ::-1], aa), rtol=1e-12)


@pytest.mark.parametrize("sampler", ["torchocc.ggx", "reference"])
@pytest.mark.parametrize("a,theta_v", [(0.1, 0.3), (0.4, 1.0), (0.8, 1.4)])
def test_visible_normal_samplers_follow_the_vndf(sampler, a, theta_v):
    """Both samplers (Heitz 2018's disk; Dupuy-Benyoub 2023's cap) against the closed-form density:
    the share of 200000 samples in each of 8 x 8 (cos theta_h, phi_h) bins within 4 standard errors
    (measured at most 3.1) plus 4.5e-4 of its integral: the bin integrals' quadrature error at
    1600x800 (measured 2.9e-4 against 3200x1600, 1.5x)."""
    rng = np.random.default_rng(7)
    n = 200000
    u1, u2 = rng.random(n), rng.random(n)
    v = np.array([math.sin(theta_v), 0.0, math.cos(theta_v)])
    if sampler == "reference":
        h = ref.sample_vndf(np.broadcast_to(v, (n, 3)), a, u1, u2)
    else:
        h = ggx.sample_vndf(torch.from_numpy(np.broadcast_to(v, (n, 3)).copy()), torch.tensor(a, dtype=torch.float64),
                            torch.from_numpy(u1), torch.from_numpy(u2)).numpy()
    # bins in (cos theta, phi); the expected share by a fine quadrature of D_v over each bin
    grid, dw = _sphere_grid(1600, 800)
    pdf = ref.vndf_pdf(grid, v, a) * dw

    def bins(d):
        ci = np.minimum((d[..., 2].clip(0, 1) * 8).astype(int), 7)
        pi = np.minimum(((np.arctan2(d[..., 1], d[..., 0]) % (2 * math.pi)) / (2 * math.pi) * 8).astype(int), 7)
        return ci * 8 + pi

    expected = np.bincount(bins(grid).ravel(), weights=pdf.ravel(), minlength=64)
    got = np.bincount(bins(h), minlength=64) / n
    err = 4 * np.sqrt(np.maximum(expected * (1 - expected), 1e-12) / n) + 4.5e-4
    assert np.all(np.abs(got - expected) <= err), np.abs(got - expected).max()


@pytest.mark.parametrize("a,theta_v", [(0.05, 0.2), (0.3, 0.8), (0.7, 1.3), (1.0, 0.0)])
def test_white_furnace_weights_against_quadrature(a, theta_v):
    """The directional albedo E(v) = int D G2 / (4 n.v) dl (Fresnel 1), by quadrature over l, against
    the mean Monte Carlo weight of each sampler: the estimators' G2/G1 shortcut and the reference's
    f cos / p from its separate factors (4 standard errors of 100000 samples, measured at most 1.8,
    plus the quadrature's own error: at most 7.2e-8 against 2x the resolution, bound 1.5x)."""
    v = np.array([math.sin(theta_v), 0.0, math.cos(theta_v)])
    ls, dw = _sphere_grid(3000, 1200)
    albedo = float((ref.brdf_cos(ls, v, a) * dw).sum())
    assert 0.3 < albedo <= 1.0 + 1e-3
    rng = np.random.default_rng(3)
    n = 100000
    u1, u2 = rng.random(n), rng.random(n)
    vs = np.broadcast_to(v, (n, 3))
    _, w_ref = ref.sample_reflection(vs, a, u1, u2)
    _, w_est = ggx.reflected_samples(torch.from_numpy(vs.copy()), torch.tensor(a, dtype=torch.float64),
                                     torch.from_numpy(u1), torch.from_numpy(u2))
    w_est = w_est.numpy()
    for w in (w_ref, w_est):
        assert abs(w.mean() - albedo) <= 4 * w.std() / math.sqrt(n) + 1.1e-7, (w.mean(), albedo)
    # the weights themselves: f cos / p from the separate factors equals G2 / G1 sample by sample
    light, w = ref.sample_reflection(vs[:1000], a, u1[:1000], u2[:1000])
    shortcut = np.where(light[..., 2] > 0, ref.masking_shadowing(light[..., 2], v[2], a) / ref.masking(v[2], a), 0.0)
    assert np.allclose(w, shortcut, rtol=1e-9, atol=1e-12)
