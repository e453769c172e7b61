"""Camera conventions (docs/conventions.md): the one place that defines them.

Convention:
    * View space is the OpenCV / kornia frame: x right, y down, z forward (into the screen).
    * Depth is view-space z (not ray length), ``(B,1,H,W)``; ``0`` or ``+inf`` marks background.
    * Pixel (row i, column j) has its centre at ``u = j, v = i``.
    * Intrinsics ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, ``(B,3,3)`` or ``(3,3)``.
      A pyrender/OpenGL camera of vertical fov ``y`` at ``W x H`` has
      ``fx = fy = (H/2)/tan(y/2)``, ``cx = W/2 - 0.5``, ``cy = H/2 - 0.5``.
    * Poses are ``world_from_view (B,4,4)``: camera-to-world, OpenCV frame.
    * At background pixels (z = 0 or z = inf) :func:`unproject` returns the zero vector, so no
      inf or NaN leaves this module; :func:`view_vectors` never depends on depth and is defined
      everywhere; :func:`reproject` reports points behind the other camera as invalid instead of
      dividing by their depth.
"""

from __future__ import annotations

import math

import torch

from ._checks import InputError, check_shape, check_tensor, compute_dtype

__all__ = [
    "intrinsics_from_fov",
    "intrinsics_from_field_of_view",
    "field_of_view",
    "intrinsics_from_pyrender",
    "OPENGL_FROM_OPENCV",
    "reproject",
    "batch_intrinsics",
    "scale_intrinsics",
    "pixel_rays",
    "valid_depth",
    "unproject",
    "view_vectors",
    "gl_from_cv",
    "normals_from_depth",
    "orient_normals",
    "prepare_normals",
]

# The flip between the OpenGL camera frame (x right, y up, -z forward) and OpenCV's (x right, y
# down, z forward), for view-space directions and points (3x3, its own inverse: an OpenGL-frame
# vector v is OPENGL_FROM_OPENCV @ v in the OpenCV frame and back), and for poses (4x4).
OPENGL_FROM_OPENCV = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
_GL_CV = torch.block_diag(OPENGL_FROM_OPENCV, torch.ones(1, 1, dtype=torch.float64))


def intrinsics_from_fov(
    yfov: float,
    width: int,
    height: int,
    *,
    aspect_ratio: float | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Intrinsics ``(3,3)`` of a pinhole camera with vertical field of view ``yfov`` (radians).

    ``aspect_ratio`` (width/height of the frustum, pyrender's ``aspectRatio``) defaults to
    ``width/height``, which gives square pixels (``fx == fy``). docs/conventions.md fixes the principal point
    at ``(W/2 - 0.5, H/2 - 0.5)``.
    """
    if not (0.0 < yfov < math.pi):
        raise InputError(f"yfov: expected a field of view in (0, pi) radians, got {yfov}")
    if width < 1 or height < 1:
        raise InputError(f"width/height: expected positive sizes, got {width}x{height}")
    fy = (height / 2.0) / math.tan(yfov / 2.0)
    ar = width / height if aspect_ratio is None else aspect_ratio
    # pyrender: the horizontal extent is aspectRatio * the vertical one, mapped onto W pixels.
    fx = fy * (width / height) / ar
    k = torch.tensor(
        [[fx, 0.0, width / 2.0 - 0.5], [0.0, fy, height / 2.0 - 0.5], [0.0, 0.0, 1.0]], dtype=torch.float64
    )
    return k.to(dtype=dtype, device=device)


def intrinsics_from_field_of_view(fov_deg: float, width: int, height: int, axis: str = "y", *,
                                  dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """Square-pixel intrinsics ``(3,3)`` with the principal point at the centre and a field of view
    of ``fov_deg`` degrees along ``axis`` ("x": the image width, "y": its height), as renderers and
    datasets state a camera (V-Ray's ``cameraFov`` is horizontal, a NeRF ``camera_angle_x`` too)."""
    if axis not in ("x", "y"):
        raise InputError(f"axis = {axis!r}: expected 'x' or 'y'")
    if not (0.0 < fov_deg < 180.0):
        raise InputError(f"fov: expected a field of view in (0, 180) degrees, got {fov_deg}")
    half = (width if axis == "x" else height) / 2.0
    f = half / math.tan(math.radians(fov_deg) / 2.0)
    return intrinsics_from_fov(2.0 * math.atan((height / 2.0) / f), width, height, dtype=dtype, device=device)


def field_of_view(intrinsics, width: int, height: int, axis: str = "x") -> float:
    """The field of view (degrees) of ``K`` (a 3x3 tensor or array) along ``axis``; NaN for a
    focal length that is not positive."""
    k = torch.as_tensor(intrinsics, dtype=torch.float64).reshape(-1, 3, 3)[0]
    f, half = (float(k[0, 0]), width / 2.0) if axis == "x" else (float(k[1, 1]), height / 2.0)
    return math.degrees(2.0 * math.atan(half / f)) if f > 0 else math.nan


def intrinsics_from_pyrender(camera, width: int, height: int, **kwargs) -> torch.Tensor:
    """Intrinsics of a ``pyrender.PerspectiveCamera`` rendered at ``width x height``."""
    return intrinsics_from_fov(
        float(camera.yfov), width, height, aspect_ratio=getattr(camera, "aspectRatio", None), **kwargs
    )


def batch_intrinsics(intrinsics: torch.Tensor, batch: int, name: str = "intrinsics") -> torch.Tensor:
    """Return intrinsics as ``(B,3,3)``, broadcasting a ``(3,3)`` or ``(1,3,3)`` matrix."""
    check_tensor(intrinsics, name)
    if intrinsics.dim() == 2:
        check_shape(intrinsics, ["3", "3"], name)
        intrinsics = intrinsics.unsqueeze(0)
    check_shape(intrinsics, ["B", "3", "3"], name)
    if intrinsics.shape[0] == 1 and batch != 1:
        intrinsics = intrinsics.expand(batch, 3, 3)
    elif intrinsics.shape[0] != batch:
        raise InputError(f"{name}: batch size {intrinsics.shape[0]} does not match the images' {batch}")
    return intrinsics


def scale_intrinsics(intrinsics: torch.Tensor, factor: float) -> torch.Tensor:
    """Intrinsics of the same camera at ``1/factor`` resolution (pixel-centre convention kept).

    A pixel centre ``u`` at full resolution maps to ``(u + 0.5)/factor - 0.5``.
    """
    k = intrinsics.clone()
    k[..., 0, 0] = intrinsics[..., 0, 0] / factor
    k[..., 1, 1] = intrinsics[..., 1, 1] / factor
    k[..., 0, 2] = (intrinsics[..., 0, 2] + 0.5) / factor - 0.5
    k[..., 1, 2] = (intrinsics[..., 1, 2] + 0.5) / factor - 0.5
    return k


def pixel_rays(intrinsics: torch.Tensor, height: int, width: int, rows: tuple[int, int] | None = None) -> torch.Tensor:
    """Rays through the pixel centres with unit z: ``((u-cx)/fx, (v-cy)/fy, 1)``, ``(B,3,H,W)``.

    ``rows=(r0, r1)`` returns only image rows ``r0 <= v < r1`` (``(B,3,r1-r0,W)``).
    """
    r0, r1 = rows if rows is not None else (0, height)
    x, y = _ray_axes(intrinsics, r1 - r0, width, r0)
    x, y = x.expand(-1, 1, r1 - r0, width), y.expand(-1, 1, r1 - r0, width)
    return torch.cat([x, y, torch.ones_like(x)], dim=1)


def _ray_axes(intrinsics: torch.Tensor, height: int, width: int, r0: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """The x and y of :func:`pixel_rays` without expanding them: ``(B,1,1,W)`` (a column's) and
    ``(B,1,H,1)`` (a row's), for image rows ``r0 <= v < r0 + height``."""
    k = intrinsics if intrinsics.dim() == 3 else intrinsics.unsqueeze(0)
    dtype, device = k.dtype, k.device
    u = torch.arange(width, dtype=dtype, device=device).view(1, 1, 1, width)
    v = torch.arange(r0, r0 + height, dtype=dtype, device=device).view(1, 1, height, 1)
    return (u - k[:, 0, 2].view(-1, 1, 1, 1)) / k[:, 0, 0].view(-1, 1, 1, 1), \
        (v - k[:, 1, 2].view(-1, 1, 1, 1)) / k[:, 1, 1].view(-1, 1, 1, 1)


def valid_depth(depth: torch.Tensor) -> torch.Tensor:
    """Boolean mask of pixels holding a surface: ``0 < z < inf``."""
    return (depth > 0) & torch.isfinite(depth)


def unproject(depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """View-space points ``(B,3,H,W)`` of a depth map ``(B,1,H,W)``; zero at background pixels."""
    b, _, h, w = depth.shape
    k = batch_intrinsics(intrinsics, b).to(depth.dtype)
    rays = pixel_rays(k, h, w)
    valid = valid_depth(depth)
    z = torch.where(valid, depth, torch.zeros_like(depth))
    return rays * z


def view_vectors(intrinsics: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Unit vectors from each pixel's surface point toward the camera, ``V = -P/|P|``, ``(B,3,H,W)``.

    ``V`` depends only on the pixel, not on its depth, so it is defined at background pixels too.
    """
    rays = pixel_rays(intrinsics, height, width)
    # sqrt of the channel sum: torch.linalg.vector_norm over a strided channel dim is ~20x slower on CPU
    return rays * -torch.rsqrt((rays * rays).sum(dim=1, keepdim=True))


def channel_norm(x: torch.Tensor) -> torch.Tensor:
    """``|x|`` over dim 1 (the channels of ``(B,C,H,W)``), kept: the square root of the channel sum.
    ``torch.linalg.vector_norm`` over a strided channel dim (a view of three channels of a wider
    tensor) is far slower on CPU: the default preset with bent normals took 0.83x the time with this
    (``scripts/bench_revisions.py``, docs/results/bench_revisions_channel_norm.md).
    The sum is clamped to the dtype's tiny before the root, so a zero vector has a finite gradient
    (its length reads ~1e-19 in float32, which every caller clamps or compares away)."""
    return torch.sqrt((x * x).sum(dim=1, keepdim=True).clamp_min(torch.finfo(x.dtype).tiny))


def gl_from_cv(pose: torch.Tensor) -> torch.Tensor:
    """Convert a camera-to-world pose between the OpenCV and OpenGL camera frames (an involution)."""
    return pose @ _GL_CV.to(dtype=pose.dtype, device=pose.device)


def normals_from_depth(depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Unit view-space normals reconstructed from depth (kornia), facing the camera; zero at background.

    Normals come from the spatial gradient of the unprojected points (kornia's
    ``depth_to_normals``); pixels next to a depth discontinuity get the normal of the interpolated
    surface across it. Computed in float32 for half inputs.
    """
    from kornia.geometry.depth import depth_to_normals

    b, _, h, w = depth.shape
    work = compute_dtype(depth.dtype)
    k = batch_intrinsics(intrinsics, b).to(work)
    d = depth.to(work)
    valid = valid_depth(d)
    # kornia needs finite values everywhere; background becomes a far plane that the mask removes.
    far = torch.where(valid, d, torch.zeros_like(d)).amax(dim=(1, 2, 3), keepdim=True).clamp_min(1.0) * 2.0
    d = torch.where(valid, d, far)
    if h < 3 or w < 3:
        # kornia returns zeros for degenerate sizes: fall back to the view vector (a fronto-parallel facet).
        n = view_vectors(k, h, w)
    else:
        n = depth_to_normals(d, k)
        n = orient_normals(n, view_vectors(k, h, w))
    n = torch.where(valid, n, torch.zeros_like(n))
    return n.to(depth.dtype)


def orient_normals(normal: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
    """Flip normals that face away from the camera (``dot(n, V) < 0``)."""
    facing = (normal * view).sum(dim=1, keepdim=True)
    return torch.where(facing < 0, -normal, normal)


def prepare_normals(
    normal: torch.Tensor, depth: torch.Tensor, intrinsics: torch.Tensor, eps: float = 1e-12
) -> torch.Tensor:
    """The normal policy of docs/conventions.md: normalise, flip back-facing, and reconstruct zero-length (and
    non-finite) ones from depth.

    Computes in the normal's dtype (call with float32/float64). Background pixels keep whatever the
    policy produces; callers mask them by depth.
    """
    b, _, h, w = depth.shape
    # Per-channel work on (B,1,H,W) planes, in place where it can be: at 3840x2160 each full
    # (B,3,H,W) temporary is 100 MB, and the straightforward version held five of them at once.
    k = batch_intrinsics(intrinsics, b).to(device=normal.device, dtype=normal.dtype)
    finite = torch.isfinite(normal)
    broken = None  # pixels with a non-finite component
    if not _all(finite):  # NaN/inf components -> 0 (rebuilt below; and no NaN reaches a gradient)
        normal = torch.where(finite, normal, torch.zeros_like(normal))
        broken = ~finite.all(dim=1, keepdim=True)
    del finite
    n0, n1, n2 = normal[:, 0:1], normal[:, 1:2], normal[:, 2:3]
    length_sq = n0 * n0
    length_sq.addcmul_(n1, n1).addcmul_(n2, n2)
    # lengths too small to normalise (and the non-finite normals, zero now): rebuilt
    degenerate = ~(length_sq > eps)
    if broken is not None:
        degenerate |= broken
    # back-facing ones flipped (orient_normals): n.V < 0 with V = -ray / |ray|, i.e. n.ray > 0
    rx, ry = _ray_axes(k, h, w)
    away = (n0 * rx).addcmul_(n1, ry).add_(n2) > 0
    length_sq.masked_fill_(degenerate, 1.0)
    if torch.is_grad_enabled() and normal.requires_grad:
        scale = torch.rsqrt(length_sq)
        unit = normal * torch.where(away, -scale, scale)
    else:  # in place (length_sq is not needed again): one plane of temporaries at most
        unit = normal * length_sq.rsqrt_().mul_(torch.where(away, -1.0, 1.0))
    del length_sq, away
    if _any(degenerate):
        # the view vector where a normal is missing (what the reconstruction gives at background; as
        # view_vectors computes it, a plane at a time), and the reconstruction from depth only where a
        # surface pixel lacks its normal: G-buffers leave the background's normals zero, and the
        # reconstruction is most of this function's time
        inv = torch.rsqrt((rx * rx).add(ry * ry).add_(1.0)).neg_()
        for c, part in enumerate((rx * inv, ry * inv, inv)):
            unit[:, c:c + 1] = torch.where(degenerate, part, unit[:, c:c + 1])
        if _any(degenerate & valid_depth(depth)):
            view = view_vectors(k, h, w)
            rebuilt = normals_from_depth(depth.to(normal.dtype), intrinsics.to(normal.dtype))
            rebuilt = torch.where((rebuilt * rebuilt).sum(1, keepdim=True) > 0.5, rebuilt, view)
            unit = torch.where(degenerate, rebuilt, unit)
    return unit


def _all(mask: torch.Tensor) -> bool:
    """``mask.all()``, as a Python bool (``False`` under torch.compile: the branch-free path)."""
    from ._checks import _is_compiling

    return False if _is_compiling() else bool(mask.all())


def _any(mask: torch.Tensor) -> bool:
    # Under torch.compile a data-dependent branch would break the graph: take the branch-free path.
    from ._checks import _is_compiling

    if _is_compiling():
        return True
    return bool(mask.any())


def reproject(
    depth: torch.Tensor,
    intrinsics: torch.Tensor,
    world_from_view: torch.Tensor,
    prev_world_from_view: torch.Tensor,
    prev_intrinsics: torch.Tensor,
    prev_height: int,
    prev_width: int,
):
    """Where each current pixel's surface point lands in the previous view.

    Returns ``(u, v, z_prev, in_front)``, each ``(B,1,H,W)``: pixel coordinates in the previous
    image, the point's depth in the previous view, and whether it is in front of that camera.
    """
    from kornia.geometry import project_points

    b, _, h, w = depth.shape
    valid = valid_depth(depth)
    z = torch.where(valid, depth, torch.ones_like(depth))
    ray_x, ray_y = _ray_axes(intrinsics, h, w)  # pixel_rays' x and y, not expanded to full planes
    prev_from_cur = torch.linalg.inv(prev_world_from_view) @ world_from_view
    # R p + t plane by plane (p = ray z): what kornia's transform_points computes for a rigid
    # transform (tests/test_camera.py holds the two equal), without its homogeneous copy of every
    # point and its per-point products (the slow part of this call at 1080p)
    m = prev_from_cur.to(depth.dtype)
    x, y = ray_x * z, ray_y * z
    moved = [(x * m[:, i, 0].view(b, 1, 1, 1)).addcmul_(y, m[:, i, 1].view(b, 1, 1, 1).expand_as(y))
             .addcmul_(z, m[:, i, 2].view(b, 1, 1, 1).expand_as(z)).add_(m[:, i, 3].view(b, 1, 1, 1)) for i in range(3)]
    in_prev = torch.cat(moved, dim=1).permute(0, 2, 3, 1).reshape(b, h * w, 3)  # (B, HW, 3)
    z_prev = in_prev[..., 2]
    in_front = z_prev > 1e-6
    safe = torch.where(in_front[..., None], in_prev, torch.ones_like(in_prev))
    uv = project_points(safe, prev_intrinsics[:, None].expand(b, h * w, 3, 3))
    u = uv[..., 0].reshape(b, 1, h, w)
    v = uv[..., 1].reshape(b, 1, h, w)
    return u, v, z_prev.reshape(b, 1, h, w), (in_front.reshape(b, 1, h, w) & valid)
