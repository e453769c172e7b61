"""Spherical harmonics, the SH transfer from the slices, the environment light, deferred shading and
its ray-traced ground truth (docs/shading.md). Tolerances are 1.5x the measured values unless a
comment says otherwise."""

from __future__ import annotations

import math
from functools import lru_cache

import pytest
import torch
from conftest import analytic_plane, needs_embree, needs_exr, needs_render, render_cached

import torchocc
from torchocc import GBuffer, scenes, sh, shading
from torchocc._transfer import angle_of_measure, transfer_rows
from torchocc.gtso import _own_measure

DT = torch.float64


def _open_transfer(n: torch.Tensor, order: int = 2) -> torch.Tensor:
    """Funk-Hecke: the unoccluded transfer of normal ``n (..., 3)`` is ``A_l Y_lm(n)`` (band 3: 0)."""
    count = (order + 1) ** 2
    bands = torch.tensor([(math.pi, 2.0 * math.pi / 3.0, math.pi / 4.0, 0.0)[math.isqrt(i)] for i in range(count)],
                         dtype=n.dtype)
    return sh.basis(n, order) * bands


def _unit(x):
    return torch.nn.functional.normalize(x, dim=-1)


# ------------------------------------------------------------------------------------ basis
@pytest.mark.parametrize("order", [2, 3])
def test_basis_is_orthonormal_over_the_sphere(order):
    # exact per-row solid angles of a fine lat-long grid: the Gram matrix is the identity up to the
    # midpoint rule's error (measured 1.7e-5 at 256 x 512 for bands 0..2, 2.3e-5 for 0..3)
    d = shading.latlong_directions(256, 512, dtype=DT).reshape(-1, 3)
    omega = shading._texel_solid_angles(256, 512, None, DT).expand(256, 512).reshape(-1)
    y = sh.basis(d, order)
    gram = (y * omega[:, None]).T @ y
    assert float((gram - torch.eye((order + 1) ** 2, dtype=DT)).abs().max()) < (2.6e-5 if order == 2 else 3.4e-5)


def test_band_three_against_the_reference_basis_and_its_cubic_forms():
    """Band 3 of the library against the ground truth's own numpy basis (written apart, from the
    Legendre factors), and the kernel's homogeneous cubics against the basis on unit vectors."""
    from torchocc.reference.shading import sh_basis

    d = _unit(torch.randn(500, 3, dtype=DT, generator=torch.Generator().manual_seed(3)))
    ours = sh.basis(d, 3)
    assert float((ours - torch.from_numpy(sh_basis(d.numpy(), 3))).abs().max()) < 1e-13
    for i, form in enumerate(sh.cubic_forms()):
        cubic = sum(f * d[:, a] * d[:, b] * d[:, c] for (a, b, c), f in form.items())
        assert float((cubic - ours[:, 9 + i]).abs().max()) < 1e-13, 9 + i


def test_linear_quadratic_form_reproduces_the_basis():
    d = _unit(torch.randn(500, 3, dtype=DT))
    g, q = sh.linear_quadratic(dtype=DT)
    form = d @ g.T + torch.einsum("ki,nij,kj->kn", d, q, d)
    assert float((form - sh.basis(d)).abs().max()) < 1e-13


@pytest.mark.parametrize("order", [2, 3])
def test_rotation_moves_a_function_with_its_frame(order):
    torch.manual_seed(0)
    r = torch.linalg.qr(torch.randn(3, 3, 3, dtype=DT))[0]
    c = torch.randn(3, (order + 1) ** 2, 2, 2, dtype=DT)
    rotated = sh.rotate(c, r)
    d = _unit(torch.randn(100, 3, dtype=DT))
    for b in range(3):
        # f'(w) = f(R^T w): the row form of R^T w is w R
        moved = torch.einsum("kn,nhw->khw", sh.basis(d, order), rotated[b])
        original = torch.einsum("kn,nhw->khw", sh.basis(d @ r[b], order), c[b])
        assert float((moved - original).abs().max()) < 1e-12
    # and back: the inverse rotation undoes it
    back = sh.rotate(rotated, r.transpose(1, 2))
    assert float((back - c).abs().max()) < 1e-12


def test_irradiance_of_a_band_limited_light_is_closed_form():
    # L(w) = 1 + w_y + w_x w_z has bands 0..2 only: E(n) = pi + (2 pi / 3) n_y + (pi / 4) n_x n_z;
    # what remains is the lat-long quadrature's (measured 8.1e-4 at 64 x 128)
    d = shading.latlong_directions(64, 128, dtype=DT)
    radiance = (1.0 + d[..., 1] + d[..., 0] * d[..., 2])[None].expand(3, 64, 128).contiguous()
    light = shading.EnvironmentLight(radiance)
    n = _unit(torch.randn(300, 3, dtype=DT, generator=torch.Generator().manual_seed(0)))
    exact = math.pi + 2.0 * math.pi / 3.0 * n[:, 1] + math.pi / 4.0 * n[:, 0] * n[:, 2]
    assert float((light.irradiance(n)[:, 0] - exact).abs().max()) < 1.2e-3


# ------------------------------------------------------------------------------------ transfer
def _measure(theta, g):
    """The cumulative cosine-weighted measure ``u(theta)`` of a half slice whose projected normal is at
    ``gamma = g``, written directly (float64): ``∫_0^theta sin t cos(t - g) dt`` over its value at the
    tangent plane ``theta = pi/2 + g``."""
    def covered(t):
        return 0.5 * torch.cos(g) * torch.sin(t) ** 2 + 0.5 * torch.sin(g) * (t - torch.sin(t) * torch.cos(t))
    return covered(theta) / covered(0.5 * math.pi + g)


def test_measure_inversion_round_trips():
    torch.manual_seed(2)
    g = (torch.rand(200000, dtype=DT) - 0.5) * math.pi * 0.999
    u = torch.rand(200000, dtype=DT)
    u[:500] *= 1e-4
    u[500:1000] = 1.0 - u[500:1000] * 1e-4
    # float64: measured 9.2e-10 worst; float32, where the scan runs: 3.2e-6
    theta = angle_of_measure(u, torch.cos(g), torch.sin(g), "cosine")
    assert float((_measure(theta, g) - u).abs().max()) < 1.4e-9
    theta = angle_of_measure(u.float(), torch.cos(g).float(), torch.sin(g).float(), "cosine").double()
    assert float((_measure(theta, g) - u).abs().max()) < 4.8e-6
    # uniform weighting: u = (1 - cos theta) / (1 + sin gamma), in closed form
    theta = angle_of_measure(u, torch.cos(g), torch.sin(g), "uniform")
    assert float(((1.0 - torch.cos(theta)) / (1.0 + torch.sin(g)) - u).abs().max()) < 1e-9
    # the ends are exact
    ends = angle_of_measure(torch.tensor([0.0, 1.0], dtype=DT), torch.cos(g[:2]), torch.sin(g[:2]), "cosine")
    assert float(ends[0]) == 0.0 and float(ends[1]) == pytest.approx(0.5 * math.pi + float(g[1]), abs=1e-15)


def _record(points: int, halves: int, count: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    view = _unit(torch.randn(points, 3, generator=g, dtype=DT) * 0.3 + torch.tensor([0.0, 0.0, 1.0], dtype=DT))
    n = _unit(view + 0.8 * torch.randn(points, 3, generator=g, dtype=DT))
    n = torch.where((n * view).sum(-1, keepdim=True) > 0.05, n, view)
    tangent = _unit(torch.linalg.cross(view, torch.randn(points, 3, generator=g, dtype=DT), dim=-1))
    horizon = torch.rand(points, halves, generator=g, dtype=DT)
    horizon[:, ::3] = 1.0
    sectors = None
    if count:
        sectors = torch.randint(0, 2 ** 62, (points, halves), generator=g) & torch.randint(0, 2 ** 62, (points, halves), generator=g)
    return tangent, horizon, sectors, n, view


def _brute_force(tangent, horizon, sectors, count, weighting, n, view, halves, weight_fn, k: int = 20000):
    """A midpoint rule along each half slice (``k`` points, each placed in the record by the
    estimator's own measure ``u``) of ``V max(0, n.w) weight_fn(w) sin(theta)``, times the wedges."""
    psi = torch.arange(halves, dtype=DT) * (2.0 * math.pi / halves)
    side = torch.linalg.cross(tangent, view, dim=-1)
    ref = 0.0
    for j in range(halves):
        tj = math.cos(psi[j]) * tangent + math.sin(psi[j]) * side
        a, b = (n * view).sum(-1), (n * tj).sum(-1)
        top = 0.5 * math.pi + torch.atan2(b, a)
        theta = (torch.arange(k, dtype=DT) + 0.5)[None] / k * top[:, None]
        w = torch.cos(theta)[..., None] * view[:, None] + torch.sin(theta)[..., None] * tj[:, None]
        n_dot_w = (w * n[:, None]).sum(-1)
        u = _own_measure(torch.cos(theta), n_dot_w, a[:, None], weighting)
        visible = (u < horizon[:, j:j + 1]) | (horizon[:, j:j + 1] >= 1)
        if sectors is not None:
            bit = torch.floor(u * count).long().clamp(0, count - 1)
            visible &= ((sectors[:, j:j + 1] >> bit) & 1) == 0
        f = visible * n_dot_w.clamp_min(0) * torch.sin(theta)
        ref = ref + (f[..., None] * weight_fn(w)).sum(1) * (top / k)[:, None] * (2.0 * math.pi / halves)
    return ref


@pytest.mark.parametrize("weighting", ["cosine", "uniform"])
@pytest.mark.parametrize("count", [0, 32])
@pytest.mark.parametrize("order", [2, 3])
def test_transfer_integrates_the_slice_record_exactly(weighting, count, order):
    """Against a brute-force midpoint rule along each half slice (20000 points): measured
    2.0e-5..1.0e-4 worst for bands 0..2 (closed-form monomials) and 2.7e-5..1.0e-4 for 0..3 (the
    integrand's samples, docs/shading.md), the brute force's own error at the visibility steps."""
    halves = 8
    tangent, horizon, sectors, n, view = _record(48, halves, count)
    t = transfer_rows(tangent, horizon, sectors, count, weighting, n, view, open_exact=False, order=order)
    ref = _brute_force(tangent, horizon, sectors, count, weighting, n, view, halves, lambda w: sh.basis(w, order))
    assert float((t - ref).abs().max()) < 1.5e-4


@pytest.mark.parametrize("count", [0, 32])
def test_the_two_routes_to_the_slice_integral_agree(count):
    """Bands 0..2 by the closed-form monomials and by the integrand's samples (the route band 3
    takes): two derivations of one integral, equal to float64 rounding (measured 1.0e-15)."""
    tangent, horizon, sectors, n, view = _record(200, 6, count, seed=4)
    for open_exact in (True, False):
        a = transfer_rows(tangent, horizon, sectors, count, "cosine", n, view, open_exact=open_exact)
        b = transfer_rows(tangent, horizon, sectors, count, "cosine", n, view, open_exact=open_exact, fourier=True)
        assert float((a - b).abs().max()) < 1e-13


def test_band_three_transfer_and_light_give_the_occluded_irradiance():
    """For a light of bands 0..3 only, the transfer's dot product with the light's coefficients is
    the occluded irradiance ``∫ V L max(0, n.w) dw`` exactly; bands 0..2 alone miss the light's band
    3. Against the brute force of that integral: measured 8.3e-4 worst (the lat-long projection of
    the light at 64 x 128 and the brute force's steps; the irradiance is about 3.4), where bands
    0..2 alone are off by 0.37."""
    def radiance_of(d):
        x, y, z = d.unbind(-1)
        return 2.0 + y + x * z + 1.5 * x * y * z + 0.8 * y * (3.0 * x * x - y * y)  # bands 0..3

    d = shading.latlong_directions(64, 128, dtype=DT)
    light = shading.EnvironmentLight(radiance_of(d)[None].expand(3, 64, 128).contiguous())
    tangent, horizon, sectors, n, view = _record(48, 8, 32, seed=5)
    ref = _brute_force(tangent, horizon, sectors, 32, "cosine", n, view, 8, lambda w: radiance_of(w)[..., None])[:, 0]
    for order, bar in ((3, 1.2e-3), (2, None)):
        # (the slices' quadrature of the whole hemisphere, as the brute force's)
        t = transfer_rows(tangent, horizon, sectors, 32, "cosine", n, view, open_exact=False, order=order)
        e = t @ light.sh(order)[:, 0]
        err = float((e - ref).abs().max())
        if bar is not None:
            assert err < bar
        else:
            assert err > 0.1  # (without band 3 the test could not tell it was there)


@pytest.mark.parametrize("occlusion", ["horizon", "bitmask"])
@pytest.mark.parametrize("tilt", [0.0, 40.0, 75.0])
@pytest.mark.parametrize("transfer", ["sh2", "sh3"])
def test_open_plane_transfer_is_the_cosine_lobe(occlusion, tilt, transfer):
    """An unoccluded plane's transfer is ``A_l Y_lm(n)`` at every pixel (band 3: zero), with two
    fixed slices (the open part is in closed form): measured 1.5e-7 worst."""
    order = 2 if transfer == "sh2" else 3
    z, normal, k = analytic_plane(24, 32, 60.0, tilt, 20.0)
    r = torchocc.gtao(z, normal, k, occlusion=occlusion, transfer=transfer, slices=2, steps=4)
    valid = (z > 0).expand(-1, (order + 1) ** 2, -1, -1)
    exact = _open_transfer(normal.permute(0, 2, 3, 1), order).permute(0, 3, 1, 2)
    assert float((r.transfer - exact)[valid].abs().max()) < 1e-6  # float64 rounding: 1.5e-7
    assert float(r.transfer[~valid].abs().sum()) == 0.0  # background (at the steepest tilt)


@pytest.mark.parametrize("occlusion", ["horizon", "bitmask"])
def test_transfer_band_zero_is_the_occlusion(occlusion, scene_cache):
    """``T_0 = Y_0 ∫ V cos = pi Y_0 AO``: the transfer's moments against the scan's own AO integral
    (independent code), unfiltered. Measured 4.1e-7 (horizon) and 3.0e-7 (bitmask) worst in float32."""
    g, _ = scene_cache("table", 64, 48)
    r = torchocc.gtao(g.depth, g.normal, g.intrinsics, occlusion=occlusion, transfer="sh2", clamp=False)
    valid = g.depth > 0
    y0 = 0.5 / math.sqrt(math.pi)
    assert float((r.transfer[:, :1] - math.pi * y0 * r.visibility)[valid].abs().max()) < 1e-6  # float32 rounding: 2.5x


@pytest.mark.parametrize("name", scenes.names())
@pytest.mark.parametrize("transfer", ["sh2", "sh3"])
def test_transfer_runs_the_same_on_the_kernel_and_the_torch_path(name, transfer, scene_cache):
    """The kernel's transfer (integrated in its pass) is the torch path's (integrated from the slice
    record) on every built-in scene, up to the float32 sectors that flip between the two (as their AO does: on the table 1.9% of the pixels differ by
    more than 1e-3 in the AO, by up to 0.0085). Measured for the transfer at 64x48, worst over the
    scenes: 1.9% of the pixels above 1e-3 (table), worst coefficient 0.0136 (stairs), mean 7.2e-5
    (table). Band 3 (the kernel's closed-form monomials against the torch path's samples of the
    integrand): no pixel above 1e-3, worst 1.2e-4 (shelves)."""
    pytest.importorskip("drjit")
    g, _ = scene_cache(name, 64, 48)
    out = {be: torchocc.gtao(g.depth, g.normal, g.intrinsics, transfer=transfer, backend=be, noise="r2").transfer
           for be in ("kernel", "torch")}
    diff = (out["kernel"] - out["torch"]).abs().amax(1)
    assert float((diff > 1e-3).double().mean()) < 0.028
    assert float(diff.max()) < 0.0205
    assert float(diff.mean()) < 1.1e-4


@pytest.mark.parametrize("occlusion", ["bitmask", "horizon"])
@pytest.mark.parametrize("weighting", ["cosine", "uniform"])
@pytest.mark.parametrize("transfer", ["sh2", "sh3"])
def test_kernel_transfer_is_the_torch_paths_in_float64(occlusion, weighting, transfer, scene_cache):
    """In float64 no sector flips: the kernel (sector boundaries from a table over gamma, horizon
    angles as acos) and the torch path (both by inverting the measure) agree to the inversions'
    own precision. Measured at 64x48 over every built-in scene, worst 5.9e-7 (bitmask, cosine,
    pillars); these three scenes hold the worst of each combination. Band 3 (two derivations of
    its integral, docs/shading.md): worst 6.3e-7 (spheres)."""
    pytest.importorskip("drjit")
    for name in ("pillars", "slats", "spheres"):
        g, _ = scene_cache(name, 64, 48)
        inputs = (g.depth.double(), g.normal.double(), g.intrinsics.double())
        kw = dict(transfer=transfer, noise="r2", occlusion=occlusion, weighting=weighting)
        out = {be: torchocc.gtao(*inputs, backend=be, **kw).transfer for be in ("kernel", "torch")}
        assert float((out["kernel"] - out["torch"]).abs().max()) < 9e-7, name


@pytest.mark.parametrize("backend", ["kernel", "torch"])
@pytest.mark.parametrize("transfer", ["sh2", "sh3"])
def test_transfer_batches(backend, transfer, scene_cache):
    """A batch of two G-buffers at different frames (different noise and filter windows) gives each
    element its own transfer: a mis-strided batch index in the kernel's outputs or the rows of the
    torch path would mix them (measured: 0 on the kernel, 3e-8 on the torch path)."""
    if backend == "kernel":
        pytest.importorskip("drjit")
    a, _ = scene_cache("table", 40, 30)
    b, _ = scene_cache("spheres", 40, 30)
    depth, normal = torch.cat([a.depth, b.depth]), torch.cat([a.normal, b.normal])
    k = torch.cat([a.intrinsics, b.intrinsics])
    frames = torch.tensor([0, 1])
    est = torchocc.GTAO.preset("high", transfer=transfer, backend=backend)
    both = est(depth, normal, k, frame=frames).transfer
    for i in range(2):
        alone = est(depth[i:i + 1], normal[i:i + 1], k[i:i + 1], frame=int(frames[i])).transfer
        assert float((both[i:i + 1] - alone).abs().max()) < 1e-6, i


# ------------------------------------------------------------------------------------ the light
def test_procedural_lights_and_their_projection():
    white = shading.EnvironmentLight.procedural("white", dtype=DT)
    c = white.sh()
    assert float(c[0, 0]) == pytest.approx(4.0 * math.pi * 0.5 / math.sqrt(math.pi), rel=1e-12)
    assert float(c[1:].abs().max()) < 2.6e-4  # the rows' midpoint rule on band 2: measured 1.7e-4
    sky = shading.EnvironmentLight.procedural("sky", dtype=DT)
    assert float(sky.irradiance(torch.tensor([[0.0, 1.0, 0.0]], dtype=DT))[0, 2]) > \
        float(sky.irradiance(torch.tensor([[0.0, -1.0, 0.0]], dtype=DT))[0, 2]) * 3  # brighter toward the zenith
    with pytest.raises(torchocc.InputError, match="unknown procedural light 'moon'"):
        shading.EnvironmentLight.procedural("moon")
    with pytest.raises(torchocc.InputError, match=r"expected a \(3, H, W\)"):
        shading.EnvironmentLight(torch.ones(4, 8, 16))
    bad = torch.ones(3, 8, 16)
    bad[0, 2, 3] = float("nan")
    with pytest.raises(torchocc.InputError, match="1 values are negative or not finite"):
        shading.EnvironmentLight(bad)


def test_latlong_lookup_matches_the_reference_reader():
    from torchocc.reference.shading import latlong_radiance

    light = shading.EnvironmentLight.procedural("sky_sun", dtype=DT)
    d = _unit(torch.randn(2000, 3, dtype=DT))
    ours = light.radiance_at(d)
    theirs = torch.from_numpy(latlong_radiance(light.radiance.numpy(), d.numpy()))
    assert float((ours - theirs).abs().max()) < 1e-12
    # the texel centres read back their own values
    centres = shading.latlong_directions(128, 256, dtype=DT)
    assert float((light.radiance_at(centres).permute(2, 0, 1) - light.radiance).abs().max()) < 1e-10


@lru_cache(maxsize=1)
def _sky_sun64():
    light = shading.EnvironmentLight.procedural("sky_sun", dtype=DT)
    light.prefiltered()  # once for the three levels below
    return light


@pytest.mark.parametrize("level", [2, 4, 8])
def test_prefiltered_maps_against_direct_convolution(level):
    """Each level against the GGX lobe ``D(h) (n.l)`` summed over every texel of a 256 x 512 map of
    the same light: measured relative MAE 0.0087 / 0.010 / 0.022 (the 128 samples' and the mip
    reads' error)."""
    light = _sky_sun64()
    fine = shading._procedural("sky_sun", 256, 512, DT)
    dirs = shading.latlong_directions(256, 512, dtype=DT).reshape(-1, 3)
    omega = shading._texel_solid_angles(256, 512, None, DT).expand(256, 512).reshape(-1)
    rough = level / (light.levels - 1)
    a2 = rough ** 4
    q = _unit(torch.randn(60, 3, generator=torch.Generator().manual_seed(level), dtype=DT))
    half = _unit(q[:, None] + dirs[None])
    cos_h = (half * q[:, None]).sum(-1)
    weight = a2 / (math.pi * (cos_h * cos_h * (a2 - 1) + 1) ** 2) * (q @ dirs.T).clamp_min(0) * omega
    ref = (weight @ fine.reshape(3, -1).T) / weight.sum(1, keepdim=True)
    est = light.specular(q, torch.full((60,), rough, dtype=DT))
    rel = float((est - ref).abs().mean() / ref.abs().mean())
    assert rel < {2: 0.013, 4: 0.015, 8: 0.033}[level]


def test_specular_reads_every_level_at_its_own_size():
    """The specular lookup reads the levels (16x32 up to the light's own 128x256) from one flat buffer
    at each pixel's own offset and size, chosen per pixel by its roughness: against each level's map
    read as an image of its own (``_bilinear``), mixed by the roughness between the two nearest
    levels. The bilinear arithmetic is the same, so this checks the levels' choice, offsets, sizes
    and mixing: equal to the bit
    (measured 0; the limit 1e-12 leaves room for another CPU's fused multiply-adds). Reading one
    level too low is off by 1.4 here."""
    light = _sky_sun64()
    maps = light.prefiltered()
    assert len({m.shape for m in maps}) > 2  # the levels differ in size
    gen = torch.Generator().manual_seed(3)
    q = _unit(torch.randn(500, 3, generator=gen, dtype=DT))
    rough = torch.rand(500, generator=gen, dtype=DT)
    got = light.specular(q, rough)
    x = rough * (light.levels - 1)
    lo = torch.floor(x).clamp(max=light.levels - 2)
    want = torch.stack([(1 - (x[i] - lo[i])) * shading._bilinear(maps[int(lo[i])], q[i:i + 1])[0]
                        + (x[i] - lo[i]) * shading._bilinear(maps[int(lo[i]) + 1], q[i:i + 1])[0] for i in range(500)])
    assert float((got - want).abs().max()) < 1e-12


@needs_exr
def test_light_from_an_exr_file(tmp_path):
    from torchocc import io

    light = shading.EnvironmentLight.procedural("studio")
    rgb = light.radiance.numpy()
    io.write_exr(tmp_path / "env.exr", {"R": rgb[0], "G": rgb[1], "B": rgb[2]})
    back = shading.EnvironmentLight.from_exr(tmp_path / "env.exr")
    assert torch.equal(back.radiance, light.radiance)
    io.write_exr(tmp_path / "grey.exr", {"Y": rgb[0]})
    with pytest.raises(torchocc.InputError, match="needs R, G, B channels; the file has Y"):
        shading.EnvironmentLight.from_exr(tmp_path / "grey.exr")


# ------------------------------------------------------------------------------------ shading
def _plane_gbuffer(h=6, w=8, tilt=35.0, rough=0.4, dtype=DT):
    z, normal, k = analytic_plane(h, w, 60.0, tilt, 10.0, dtype=dtype)
    albedo = torch.stack([torch.full_like(z[:, 0], 0.8), torch.full_like(z[:, 0], 0.5), torch.full_like(z[:, 0], 0.2)], 1)
    pose = torch.eye(4, dtype=dtype)[None]
    pose[0, :3, :3] = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]], dtype=dtype)  # y down in view = y up in world
    return GBuffer(z, normal, k, albedo, torch.full_like(z, rough), pose)


def test_modes_agree_on_an_open_plane():
    """Unoccluded, every diffuse mode gives the SH irradiance (``sh_transfer`` exactly, from the
    closed-form open part), and the specular modes their unoccluded value."""
    g = _plane_gbuffer()
    light = shading.EnvironmentLight.procedural("sky", dtype=DT)
    r = torchocc.gtao(g.depth, g.normal, g.intrinsics, transfer="sh2", bent_normals=True, return_slices=True)
    base = shading.DeferredShading("none", "none")(g, light, r)
    for mode in shading.DIFFUSE_MODES:
        out = shading.DeferredShading(mode, "none")(g, light, r)
        tol = 1e-7  # the scan's horizons of an open plane sit within rounding of 1: measured 3e-8
        assert float((out.diffuse - base.diffuse).abs().max()) < tol * float(base.diffuse.max()), mode
    for method in ("bitmask", "lagarde", "cone_lobe"):
        out = shading.DeferredShading("none", method)(g, light, r)
        assert float((out.specular - base.specular).abs().max()) < 1e-3 * float(base.specular.max()), method


def test_shading_is_differentiable_in_the_light_the_albedo_and_the_roughness():
    g = _plane_gbuffer(h=3, w=4)
    radiance = (0.5 + torch.rand(3, 4, 8, dtype=DT)).requires_grad_()
    albedo = g.albedo.clone().requires_grad_()
    rough = torch.full_like(g.depth, 0.37).requires_grad_()
    occ = torchocc.GTAOResult(torch.full_like(g.depth, 0.7))

    def frame(radiance, albedo, rough):
        light = shading.EnvironmentLight(radiance, levels=3, prefilter_size=(4, 8), samples=8)
        gb = GBuffer(g.depth, g.normal, g.intrinsics, albedo, rough, g.world_from_view)
        return shading.DeferredShading("ao", "lagarde")(gb, light, occ).radiance

    assert torch.autograd.gradcheck(frame, (radiance, albedo, rough), eps=1e-6, atol=1e-6)


def test_shading_names_what_is_missing():
    g = _plane_gbuffer()
    light = shading.EnvironmentLight.procedural("white", dtype=DT)
    with pytest.raises(torchocc.InputError, match=r"occlusion.transfer is missing; run gtao with .*'transfer': 'sh2'"):
        shading.DeferredShading("sh_transfer", "none")(g, light, torchocc.GTAOResult(torch.ones_like(g.depth)))
    with pytest.raises(torchocc.InputError, match="needs world_from_view"):
        shading.DeferredShading("none", "none")(GBuffer(g.depth, g.normal, g.intrinsics, g.albedo), light)
    with pytest.raises(torchocc.InputError, match="diffuse = 'sh3'"):
        shading.DeferredShading("sh3")
    with pytest.raises(torchocc.InputError, match="specular = 'mirror'"):
        shading.DeferredShading("ao", "mirror")
    with pytest.raises(torchocc.InputError, match="transfer = 'sh4'"):
        shading.DeferredShading(transfer="sh4")
    odd = torchocc.GTAOResult(torch.ones_like(g.depth), None, None, torch.zeros(1, 12, *g.depth.shape[-2:], dtype=DT))
    with pytest.raises(torchocc.InputError, match="occlusion.transfer: 12 SH coefficients; expected 9"):
        shading.DeferredShading("sh_transfer", "none")(g, light, odd)


# ------------------------------------------------------------------------------------ ground truth
@needs_embree
def test_traced_transfer_of_an_open_plane(scene_cache):
    """Monte Carlo of the open plane's transfer against ``A_l Y_lm(n)``: measured mean 6.4e-4, worst
    3.0e-3 at 1024 rays."""
    from torchocc import reference

    g, geo = scene_cache("plane", 32, 24)
    t = reference.raytraced_transfer(geo, g, spp=1024)
    mask = reference.comparison_mask(geo, g).expand(-1, 9, -1, -1)
    exact = _open_transfer(g.normal.permute(0, 2, 3, 1).double()).permute(0, 3, 1, 2)
    err = (t.double() - exact).abs()[mask]
    assert float(err.mean()) < 1e-3 and float(err.max()) < 4.5e-3


@needs_embree
@pytest.mark.parametrize("light_name", ["white", "sky", "sky_sun"])
def test_module_against_the_traced_frame_of_an_open_plane(light_name, scene_cache):
    """Nothing occludes the plane, so the module's frame differs from the traced one by its own
    approximations only: the SH truncation of the light (diffuse; measured 7e-5 white, 0.33% sky,
    1.3% sun) and the split sum (specular, relative MAE measured 0.1% white, 4.2% sky, 4.6% sun)."""
    from torchocc import reference

    g, geo = scene_cache("plane", 32, 24)
    light = shading.EnvironmentLight.procedural(light_name)
    truth = reference.raytraced_shading(geo, g, light, spp=1024)
    out = shading.DeferredShading("none", "none")(g, light)
    mask = reference.comparison_mask(geo, g).expand(-1, 3, -1, -1)
    bars = {"white": (2e-4, 0.0016), "sky": (0.005, 0.063), "sky_sun": (0.02, 0.07)}[light_name]
    for part, bar in zip(("diffuse", "specular"), bars):
        a, b = getattr(out, part)[mask], truth[part][mask]
        assert float((a - b).abs().mean() / b.mean()) < bar, part


# ------------------------------------------------------------------------------------ pipeline and run
def test_shading_block_is_checked_where_it_is_written():
    from torchocc.config import ConfigError, config_from_dict

    with pytest.raises(torchocc.InputError, match=r"unknown key 'shading.ligth' \(did you mean 'shading.light'\?\)"):
        torchocc.PipelineConfig(shading={"ligth": "sky"})
    with pytest.raises(torchocc.InputError, match="'radiance' .* needs a shading block"):
        torchocc.PipelineConfig(outputs=("radiance",))
    with pytest.raises(ConfigError, match=r"my.yaml: key 'shading.diffuse' = 'sh3': expected one of"):
        config_from_dict({"shading": {"diffuse": "sh3"}}, "my.yaml")
    with pytest.raises(torchocc.InputError, match=r"shading.light = 'nowhere.exr': .*no such file"):
        torchocc.OcclusionPipeline(torchocc.PipelineConfig(shading={"light": "nowhere.exr"}))
    cfg = config_from_dict({"shading": None}, "my.yaml").pipeline  # `shading:` with nothing under it
    assert cfg.shading["light"] == "sky" and "radiance" in cfg.outputs
    with pytest.raises(torchocc.InputError, match="needs GBuffer.world_from_view"):
        g = _plane_gbuffer(dtype=torch.float32)
        torchocc.OcclusionPipeline(cfg)(GBuffer(g.depth, g.normal, g.intrinsics, g.albedo))


@needs_embree
def test_pipeline_lit_frame_against_the_traced_frame(scene_cache):
    """The shading stage of configs/shading.yaml's pipeline (SH transfer, GTSO from the slices) under
    the sky: relative MAE of the frame measured 0.052 against the traced frame, the unoccluded
    frame's 0.106 (radius 1, both)."""
    from conftest import ROOT

    from torchocc import reference
    from torchocc.config import load_config

    g, geo = scene_cache("table", 64, 48)
    cfg = load_config(ROOT / "configs" / "shading.yaml").pipeline.replace(shading={"light": "sky"})
    out = torchocc.OcclusionPipeline(cfg)(g, frame=0)
    light = shading.EnvironmentLight.procedural("sky")
    truth = reference.raytraced_shading(geo, g, light, radius=1.0, spp=256)["radiance"]
    mask = reference.comparison_mask(geo, g).expand(-1, 3, -1, -1)
    scale = float(truth[mask].mean())
    err = float((out["radiance"] - truth).abs()[mask].mean()) / scale
    open_err = float((shading.DeferredShading("none", "none")(g, light).radiance - truth).abs()[mask].mean()) / scale
    assert err < 0.078 and err < 0.6 * open_err


@pytest.mark.parametrize("transfer", ["sh2", "sh3"])
def test_temporal_accumulates_the_transfer_in_world_space(transfer, scene_cache):
    """Two frames of a moving camera (frames 0 and 12 of the table's path): with temporal
    accumulation the transfer of the second stays near its single-frame estimate, since the history
    is accumulated in world space. Measured MAE against that estimate: 0.0063; accumulated in view
    space (the coefficients not turned with the camera) 0.0106, turned the wrong way 0.0161. Bands
    0..3 (``shading.transfer: sh3``, sixteen channels), band 3 alone: 0.0063, against 0.0075 in view
    space and 0.0072 turned the wrong way; its limit, 0.0069, sits between them rather than at 1.5x
    (which neither mistake would reach), with a margin far above float rounding (the scan is
    deterministic per pixel)."""
    g0, _ = scene_cache("table", 64, 48, 0)
    g1, _ = scene_cache("table", 64, 48, 12)
    shade = None if transfer == "sh2" else {"light": "sky", "transfer": "sh3"}
    cfg = torchocc.PipelineConfig(temporal=True, outputs=("visibility", "transfer"), shading=shade)
    pipe = torchocc.OcclusionPipeline(cfg)
    pipe(g0, frame=0)
    accumulated = pipe(g1, frame=1)["transfer"]
    single = torchocc.OcclusionPipeline(cfg.replace(temporal=False))(g1, frame=1)["transfer"]
    count = 9 if transfer == "sh2" else 16
    assert accumulated.shape[1] == single.shape[1] == count
    valid = (g1.depth > 0).expand(-1, 9, -1, -1)
    assert float((accumulated[:, :9] - single[:, :9]).abs()[valid].mean()) < 0.0094
    if transfer == "sh3":
        band3 = (g1.depth > 0).expand(-1, 7, -1, -1)
        assert float((accumulated[:, 9:] - single[:, 9:]).abs()[band3].mean()) < 0.0069


@needs_exr
def test_run_writes_the_band_three_transfer_and_resumes(tmp_path, scene_cache):
    """``shading.transfer: sh3`` with the ``transfer`` output: the file holds the sixteen channels
    (layer ``transfer_sh3``), they read back as the pipeline's transfer (half floats: 2^-11
    relative), and a second run with ``--resume`` finds the frame complete and skips it."""
    from torchocc import OcclusionPipeline, cli, io
    from torchocc.config import load_config

    g, _ = scene_cache("table", 40, 30)
    src = tmp_path / "in" / "table" / "frame_0000.exr"
    io.write_gbuffer(src, g, frame=0)
    config = tmp_path / "sh3.yaml"
    config.write_text("gtao:\n  preset: high\n  radius: 1.0\noutputs: [visibility, transfer, radiance]\n"
                      "shading:\n  light: sky_sun\n  transfer: sh3\n  png: false\n")
    assert cli.main(["run", str(config), "--input", str(tmp_path / "in"), "--out", str(tmp_path / "out")]) == 0
    path = tmp_path / "out" / "table" / "frame_0000.exr"
    got = io.read_layers(path, ("transfer_sh3",))["transfer_sh3"]
    expected = OcclusionPipeline(load_config(config).pipeline)(torchocc.read_gbuffer(src), frame=0)["transfer"]
    assert got.shape[1] == 16 and torch.allclose(got, expected, rtol=1e-3, atol=1e-3)
    stamp = path.stat().st_mtime_ns
    assert cli.main(["run", str(config), "--input", str(tmp_path / "in"), "--out", str(tmp_path / "out"), "--resume"]) == 0
    assert path.stat().st_mtime_ns == stamp  # complete: not written again


@needs_exr
def test_run_writes_the_lit_frame_and_its_png(tmp_path, scene_cache):
    """configs/shading.yaml through ``torchocc run``: the radiance layer is the pipeline's lit frame of
    the G-buffer read back (within the half-float storage: 2^-11 relative), the PNG its tone map."""
    from conftest import ROOT

    from torchocc import OcclusionPipeline, cli, io
    from torchocc.config import load_config

    g, _ = scene_cache("table", 48, 36)
    src = tmp_path / "in" / "table" / "frame_0000.exr"
    io.write_gbuffer(src, g, frame=0)
    assert cli.main(["run", str(ROOT / "configs" / "shading.yaml"), "--input", str(tmp_path / "in"),
                     "--out", str(tmp_path / "out")]) == 0
    got = io.read_layers(tmp_path / "out" / "table" / "frame_0000.exr", ("radiance", "visibility"))
    expected = OcclusionPipeline(load_config(ROOT / "configs" / "shading.yaml").pipeline)(torchocc.read_gbuffer(src), frame=0)
    assert torch.allclose(got["radiance"], expected["radiance"], rtol=1e-3, atol=1e-3)
    from PIL import Image

    with Image.open(tmp_path / "out" / "table" / "frame_0000_lit.png") as png:
        assert png.size == (48, 36)
        import numpy as np

        pixels = torch.from_numpy(np.asarray(png.convert("RGB"), dtype=np.float64))
    assert 20 < float(pixels.mean()) < 235  # exposed: neither black nor blown out


# largest |kernel - tensor ops| / largest value of the lookups below, measured: 9.1e-10 (float64;
# at the two poles, where the kernel's acos of +-1 is not exactly 0 or pi; elsewhere 1e-14) and
# 1.3e-6 (float32); the limits are 1.5x those
_LOOKUP_LIMIT = {torch.float64: 1.4e-9, torch.float32: 2e-6}


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_specular_lookup_kernel_equals_the_tensor_ops(dtype, monkeypatch):
    """EnvironmentLight.specular in its kernel (torchocc/_kernel_shading.py) against the tensor ops,
    for three lights, random directions with the poles and straight back among them, roughness
    across every level and beyond [0, 1]. A wrong level, a texel one off, an azimuth that did not
    wrap or a pole read at the wrong azimuth (atan2 of two zeros) would each be off by far more."""
    from torchocc import _kernel

    if _kernel.unavailable_reason(torch.device("cpu"), dtype) is not None:
        pytest.skip("the kernel needs the 'kernel' extra")
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(2, 37, 53, 3, generator=g, dtype=dtype), dim=-1)
    for i, special in enumerate(([0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [-0.0, 1.0, -0.0], [0.0, 0.0, 1.0])):
        d[0, 0, i] = torch.tensor(special, dtype=dtype)
    r = torch.rand(2, 37, 53, generator=g, dtype=dtype)
    r[0, 1, :5] = torch.tensor([0.0, 1.0, 1.3, -0.2, 0.5], dtype=dtype)
    worst = 0.0
    for name in ("sky_sun", "studio", "sky"):
        light = shading.EnvironmentLight.procedural(name)
        got = light.specular(d, r)
        with monkeypatch.context() as m:
            m.setattr(shading, "use_kernel", lambda *a, **k: False)
            ref = light.specular(d, r)
        assert got.shape == ref.shape and got.dtype == ref.dtype
        worst = max(worst, float((got - ref).abs().max() / ref.abs().max()))
    assert worst <= _LOOKUP_LIMIT[dtype], worst


# the same on the built-in scenes' own frames (their normals, views and roughness), measured worst
# over every scene at 96x72: 1.6e-15 (float64) and 9.7e-7 (float32) of the largest value; 1.5x those
_SCENE_LOOKUP_LIMIT = {torch.float64: 2.4e-15, torch.float32: 1.5e-6}


@lru_cache(maxsize=2)
def _sky_sun(dtype):
    """One light per dtype for the scene sweep (its prefiltered maps are computed once)."""
    return shading.EnvironmentLight.procedural("sky_sun", dtype=dtype)


@needs_render
@pytest.mark.parametrize("name", scenes.names())
def test_the_specular_lookup_kernel_equals_the_tensor_ops_on_every_scene(name, monkeypatch):
    """The lit frame's specular part with the lookup in its kernel and as tensor ops, on each
    built-in scene, under the sky with a sun."""
    from torchocc import _kernel

    if _kernel.unavailable_reason(torch.device("cpu"), torch.float64) is not None:
        pytest.skip("the kernel needs the 'kernel' extra")
    gb, _ = render_cached(name, 96, 72)
    for dtype in (torch.float64, torch.float32):
        light = _sky_sun(dtype)
        g = GBuffer(*(x.to(dtype) for x in (gb.depth, gb.normal, gb.intrinsics, gb.albedo, gb.roughness,
                                             gb.world_from_view)))
        occlusion = torchocc.GTAOResult(torch.ones_like(g.depth))
        got = shading.DeferredShading("ao", "none")(g, light, occlusion).specular
        with monkeypatch.context() as m:
            m.setattr(shading, "use_kernel", lambda *a, **k: False)
            ref = shading.DeferredShading("ao", "none")(g, light, occlusion).specular
        worst = float((got - ref).abs().max() / ref.abs().max())
        assert worst <= _SCENE_LOOKUP_LIMIT[dtype], (dtype, worst)
