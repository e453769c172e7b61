import math

import pytest
import torch
from conftest import analytic_plane

from torchocc import camera
from torchocc._checks import InputError


def test_intrinsics_from_fov_matches_spec():
    k = camera.intrinsics_from_fov(math.radians(60), 640, 480, dtype=torch.float64)
    f = 240 / math.tan(math.radians(30))
    assert k[0, 0].item() == pytest.approx(f, rel=1e-12)
    assert k[1, 1].item() == pytest.approx(f, rel=1e-12)
    assert k[0, 2].item() == 319.5 and k[1, 2].item() == 239.5
    with pytest.raises(InputError, match="yfov"):
        camera.intrinsics_from_fov(4.0, 10, 10)


@pytest.mark.parametrize("aspect", [None, 2.0, 1.5])
def test_intrinsics_from_pyrender_camera_object(aspect):
    """K from a pyrender camera against pyrender's own projection matrix (fx = P00 W/2, fy = P11 H/2,
    the principal point at the centre, pixel centres at integers), with an aspect ratio equal to
    W/H, none (pyrender then takes W/H) and one that is not W/H (non-square pixels: fx != fy), so
    that an ignored aspect ratio fails."""
    pyrender = pytest.importorskip("pyrender")
    cam = pyrender.PerspectiveCamera(yfov=math.radians(50), aspectRatio=aspect)
    w, h = 200, 100
    k = camera.intrinsics_from_pyrender(cam, w, h, dtype=torch.float64)
    p = cam.get_projection_matrix(w, h)
    assert k[0, 0].item() == pytest.approx(p[0, 0] * w / 2, rel=1e-12)
    assert k[1, 1].item() == pytest.approx(p[1, 1] * h / 2, rel=1e-12)
    assert (k[0, 2].item(), k[1, 2].item()) == (w / 2 - 0.5, h / 2 - 0.5)
    if aspect == 1.5:
        assert k[0, 0].item() == pytest.approx(k[1, 1].item() * (w / h) / 1.5, rel=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_unproject_project_round_trip(dtype):
    k = camera.intrinsics_from_fov(1.1, 16, 12, dtype=dtype)
    depth = torch.rand(2, 1, 12, 16, dtype=dtype) * 5 + 0.5
    pts = camera.unproject(depth, k)
    assert torch.allclose(pts[:, 2:3], depth)
    # projected back by kornia (an independent pinhole model), each point lands on its own pixel centre
    from kornia.geometry.camera import project_points

    uv = project_points(pts.permute(0, 2, 3, 1).reshape(2, -1, 3), k.expand(2, 3, 3)[:, None]).reshape(2, 12, 16, 2)
    u = torch.arange(16, dtype=dtype).view(1, 1, 16).expand(2, 12, 16)
    v = torch.arange(12, dtype=dtype).view(1, 12, 1).expand(2, 12, 16)
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    assert torch.allclose(uv[..., 0], u, atol=tol) and torch.allclose(uv[..., 1], v, atol=tol)


def test_background_conventions():
    k = camera.intrinsics_from_fov(1.0, 4, 3)
    depth = torch.tensor([[0.0, math.inf, 2.0, 1.0]]).expand(3, 4).reshape(1, 1, 3, 4).contiguous()
    pts = camera.unproject(depth, k)
    assert torch.isfinite(pts).all()
    assert (pts[..., 0:2] == 0).all()
    assert torch.equal(camera.valid_depth(depth)[0, 0, 0], torch.tensor([False, False, True, True]))
    view = camera.view_vectors(k, 3, 4)
    assert torch.allclose(view.norm(dim=1), torch.ones(1, 3, 4))


def test_view_vector_points_to_camera():
    k = camera.intrinsics_from_fov(1.0, 8, 6, dtype=torch.float64)
    depth = torch.full((1, 1, 6, 8), 3.0, dtype=torch.float64)
    p = camera.unproject(depth, k)
    v = camera.view_vectors(k, 6, 8)
    assert torch.allclose(v, -p / p.norm(dim=1, keepdim=True))


def test_gl_from_cv_flips_y_and_z_of_the_camera_axes():
    """A camera-to-world pose's columns are its axes in the world: OpenGL's y (up) and z (backward)
    are OpenCV's -y (down) and -z (forward); the position stays."""
    torch.manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(3, 3, dtype=torch.float64))
    cv = torch.eye(4, dtype=torch.float64)
    cv[:3, :3], cv[:3, 3] = q, torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    gl = camera.gl_from_cv(cv)
    assert torch.equal(gl[:, 0], cv[:, 0]) and torch.equal(gl[:, 1], -cv[:, 1]) and torch.equal(gl[:, 2], -cv[:, 2])
    assert torch.equal(gl[:, 3], cv[:, 3])
    assert torch.equal(camera.gl_from_cv(gl), cv)


def test_normals_from_depth_plane_faces_camera():
    z, n, k = analytic_plane(24, 32, 60.0, 40.0)
    rebuilt = camera.normals_from_depth(z, k)
    interior = rebuilt[:, :, 2:-2, 2:-2]
    cos = (interior * n[:, :, 2:-2, 2:-2]).sum(1)
    assert float(cos.min()) > 1 - 1e-9
    view = camera.view_vectors(k, 24, 32)
    assert float((rebuilt * view).sum(1).min()) >= 0


def test_normals_from_depth_tiny_image_and_half():
    k = camera.intrinsics_from_fov(1.0, 2, 1)
    n = camera.normals_from_depth(torch.ones(1, 1, 1, 2), k)
    assert torch.allclose(n.norm(dim=1), torch.ones(1, 1, 2))
    n16 = camera.normals_from_depth(torch.full((1, 1, 8, 8), 2.0, dtype=torch.float16), camera.intrinsics_from_fov(1.0, 8, 8))
    assert n16.dtype == torch.float16 and torch.isfinite(n16).all()


def test_prepare_normals_policy():
    z, n, k = analytic_plane(8, 8, 60.0, 20.0)
    raw = n.clone() * 3.0  # non-unit
    raw[:, :, 0, 0] = -n[:, :, 0, 0]  # back-facing
    raw[:, :, 4, 4] = 0.0  # zero length at a valid pixel
    out = camera.prepare_normals(raw, z, k)
    assert torch.allclose(out.norm(dim=1), torch.ones(1, 8, 8, dtype=torch.float64))
    assert torch.allclose(out[:, :, 0, 0], n[:, :, 0, 0])
    assert float((out[:, :, 4, 4] * n[:, :, 4, 4]).sum()) > 1 - 1e-9  # rebuilt from depth
    # a non-finite component is rebuilt like a zero-length normal (not the other two renormalised,
    # which would be a wrong direction): with the checks off only; and a gradient stays finite
    for bad in (float("nan"), float("inf")):
        raw = n.clone()
        raw[:, 1, 3, 5] = bad
        out = camera.prepare_normals(raw, z, k)
        assert float((out[:, :, 3, 5] * n[:, :, 3, 5]).sum()) > 1 - 1e-9, bad
    leaf = n.clone()
    leaf[:, 0, 2, 2] = float("nan")
    leaf.requires_grad_(True)
    camera.prepare_normals(leaf, z, k).sum().backward()
    assert torch.isfinite(leaf.grad).all()
    # the background keeps the view vector where its normal is missing (as the reconstruction gives)
    z_bg = z.clone()
    z_bg[:, :, 6, 6] = 0.0
    raw = n.clone()
    raw[:, :, 6, 6] = 0.0
    out = camera.prepare_normals(raw, z_bg, k)
    assert torch.allclose(out[:, :, 6, 6], camera.view_vectors(k, 8, 8)[:, :, 6, 6], atol=1e-15)


def test_scale_intrinsics_pixel_centres():
    k = camera.intrinsics_from_fov(1.0, 64, 48, dtype=torch.float64)
    half = camera.scale_intrinsics(k, 2)
    assert half[0, 2].item() == pytest.approx((31.5 + 0.5) / 2 - 0.5)
    assert torch.allclose(half, camera.intrinsics_from_fov(1.0, 32, 24, dtype=torch.float64))


def test_channel_norm_is_the_length_and_has_a_finite_gradient_at_zero():
    from torchocc.camera import channel_norm

    wide = torch.randn(2, 4, 5, 6, dtype=torch.float64)
    view = wide[:, 1:4]  # three channels of a wider tensor: the strided case it exists for
    expected = torch.linalg.vector_norm(view, dim=1, keepdim=True)
    assert torch.allclose(channel_norm(view), expected, rtol=1e-12, atol=0)
    zero = torch.zeros(1, 3, 1, 1, dtype=torch.float64, requires_grad=True)
    channel_norm(zero).sum().backward()
    assert torch.isfinite(zero.grad).all()  # a bare sqrt of the sum would give NaN here


def test_reproject_matches_kornias_rigid_transform_and_projection():
    # camera.reproject moves the points by R p + t in one batched product; kornia's transform_points
    # and project_points, composed by hand here, are the reference (float64: equal to rounding)
    from kornia.geometry import project_points, transform_points

    g = torch.Generator().manual_seed(3)
    b, h, w = 2, 12, 16
    k = camera.intrinsics_from_fov(math.radians(55), w, h, dtype=torch.float64)[None].expand(b, 3, 3).contiguous()
    depth = 2.0 + torch.rand(b, 1, h, w, generator=g, dtype=torch.float64)

    def pose(yaw, shift):
        a = math.radians(yaw)
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=torch.float64)
        m[:3, 3] = torch.tensor(shift, dtype=torch.float64)
        return m

    now = torch.stack([pose(5, [0.1, 0.0, 0.2]), pose(-8, [0.0, 0.05, -0.1])])
    before = torch.stack([pose(0, [0.0, 0.0, 0.0]), pose(-3, [0.2, 0.0, 0.0])])
    u, v, z_prev, ok = camera.reproject(depth, k, now, before, k, h, w)
    points = (camera.pixel_rays(k, h, w) * depth).permute(0, 2, 3, 1).reshape(b, h * w, 3)
    moved = transform_points(torch.linalg.inv(before) @ now, points)
    uv = project_points(moved, k[:, None].expand(b, h * w, 3, 3))
    assert torch.allclose(z_prev.reshape(b, -1), moved[..., 2], atol=1e-12)
    assert torch.allclose(u.reshape(b, -1), uv[..., 0], atol=1e-9) and torch.allclose(v.reshape(b, -1), uv[..., 1], atol=1e-9)
    assert bool(ok.all())
