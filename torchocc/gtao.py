"""GTAO: cosine-weighted horizon-based ambient occlusion (Jimenez et al. 2016, §3-§4).

The estimator follows the paper's Algorithm 1 and SPEC §2 step by step. Notation:
``P`` the pixel's view-space point, ``V = -P/|P|``, ``N`` the normal, a slice is the plane that
holds ``V`` and a screen direction; ``t`` is the slice's in-plane tangent (perpendicular to ``V``),
``a`` its normal, ``n_p`` the normal projected into the slice, ``gamma`` its signed angle from ``V``.

Where torchocc departs from the engines (each is measured, see the README):

* **Azimuth sampling.** Slices are spaced uniformly in the azimuth ``psi`` around ``V`` and the
  screen direction is derived from the slice plane, instead of spacing them uniformly in screen
  angle ``phi``. Screen-uniform ``phi`` is not uniform in ``psi`` off-axis
  (``dpsi/dphi = |V_z| fx fy / (... )``, SPEC §2), which biases engines by ~1% at 60 degrees and
  more at wide fov; uniform ``psi`` makes every slice weigh the same and an unoccluded pixel
  exactly 1 at any pixel of any field of view, also with one noisy slice per pixel.
* **Horizon cosines from homogeneous points.** A sample at screen position ``q`` with inverse
  depth ``iz`` gives ``S - P ∝ r_q - iz P`` (``r_q`` the pixel ray with unit z), so background
  samples (``iz = 0``) are points at infinity and need no special case.
* **Depth reads.** ``depth_sampling`` picks nearest texel, bilinear in z, or bilinear in ``1/z``
  (default): a plane's ``1/z`` is affine in screen space, so bilinear ``1/z`` reconstructs planes
  exactly between texel centres.

Speed and memory: all slices, both sides and the steps of a block of rows are evaluated as one
batch of tensor ops (one ``grid_sample`` per block reads every sample of it), with the per-sample
arithmetic reduced to a few multiply-adds and one ``rsqrt`` (see ``_gtao_impl``). Blocks hold about
``chunk_samples`` samples, so the peak memory is bounded whatever the resolution and step count,
and each block stays in cache across its passes; nothing of size (slices x steps x H x W) is built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Union

import torch
import torch.nn as nn

from ._checks import (
    InputError,
    _is_compiling,
    check_depth_values,
    check_same,
    check_shape,
    check_tensor,
    compute_dtype,
)
from .camera import batch_intrinsics, pixel_rays, prepare_normals, valid_depth

__all__ = ["GTAOResult", "gtao", "GTAO", "PRESETS", "paper_noise", "DEPTH_SAMPLING", "NOISE", "WEIGHTING"]

DEPTH_SAMPLING = ("nearest", "bilinear", "bilinear_inv")
NOISE = ("none", "paper", "r2")
WEIGHTING = ("cosine", "uniform")
FALLOFF_SHAPES = ("linear", "smooth")

# Paper §5 / slides, as read in HDRP and the notes (notes/anchors-gtao.md §1, "Noise"):
# temporal rotations in turns of pi, indexed frame % 6, and offsets indexed (frame // 6) % 4.
_PAPER_ROTATIONS = (60.0 / 360.0, 300.0 / 360.0, 180.0 / 360.0, 240.0 / 360.0, 120.0 / 360.0, 0.0)
_PAPER_OFFSETS = (0.0, 0.5, 0.25, 0.75)
# R2 sequence constants (Roberts 2018, as XeGTAO uses): 1/g, 1/g^2 with g the plastic number.
_R2 = (0.7548776662466927, 0.5698402909980532)


@dataclass(frozen=True)
class GTAOResult:
    """Output of :func:`gtao`.

    Attributes:
        visibility: ``(B,1,H,W)`` in [0,1]; 1 = unoccluded, also at background pixels.
        bent_normal: ``(B,3,H,W)`` unit view-space bent normal, or ``None`` when not requested.
    """

    visibility: torch.Tensor
    bent_normal: Optional[torch.Tensor] = None


# Defaults chosen by minimising the mean MAE against the Embree mesh ground truth over the six
# procedural scenes at radii 0.5 and 1.0 (coordinate search, as XeGTAO auto-tuned; the meshes of
# ../shared/meshes held out): `python scripts/gtao_vs_raytraced.py`, docs/results/gtao_vs_raytraced.md.
# A short linear falloff (the last 20% of the radius) with a search radius 1.2x the AO radius,
# evenly spaced steps (power 1 edged out XeGTAO's quadratic spacing) and no thickness heuristic
# (its step-invariant form did not lower the mean error).
DEFAULTS: dict = dict(falloff=0.2, thickness=0.0, radius_scale=1.2, step_power=1.0, depth_sampling="bilinear_inv",
                      falloff_shape="linear")

# Named presets: slices x steps per side. "paper" is the paper's production setting (1 slice,
# 6 steps per side, spatio-temporal noise; meant for half resolution + denoising, XeGTAO README).
PRESETS: dict[str, dict] = {
    "low": dict(slices=2, steps=4),
    "medium": dict(slices=3, steps=6),
    "high": dict(slices=4, steps=8),
    "ultra": dict(slices=8, steps=16),
    "paper": dict(slices=1, steps=6, noise="paper"),
    "reference": dict(slices=32, steps=64),
}

# Samples per block of the horizon search (bench_speed.py measured 2^18..2^22 on 2 cores).
CHUNK_SAMPLES = 1 << 20


def paper_noise(height: int, width: int, frame, device=None, dtype=torch.float32):
    """The paper's spatio-temporal noise: ``(direction, offset)`` in [0,1), each ``(B|1,1,H,W)``.

    Spatial 4x4 tile (slides; HDRP's reading with ``y & 3``): direction
    ``(4*((x+y)&3) + (y&3))/16``, step offset ``0.25*((y-x)&3)``. Temporal: the direction is
    rotated by ``{60,300,180,240,120,0}/360`` turns (``frame % 6``) and the offset shifted by
    ``{0,0.5,0.25,0.75}`` (``(frame // 6) % 4``): a 24-frame cycle.
    """
    x = torch.arange(width, device=device).view(1, 1, 1, width)
    y = torch.arange(height, device=device).view(1, 1, height, 1)
    spatial_dir = (4 * ((x + y) & 3) + (y & 3)).to(dtype) / 16.0
    spatial_off = 0.25 * ((y - x) & 3).to(dtype)
    f = torch.as_tensor(frame, device=device).reshape(-1, 1, 1, 1).long()
    rot = torch.tensor(_PAPER_ROTATIONS, dtype=dtype, device=device)[f % 6]
    off = torch.tensor(_PAPER_OFFSETS, dtype=dtype, device=device)[(f // 6) % 4]
    return torch.frac(spatial_dir + rot), torch.frac(spatial_off + off)


def r2_noise(height: int, width: int, frame, device=None, dtype=torch.float32):
    """torchocc's noise: the paper's 4x4 tile, rotated every frame by the R2 sequence.

    Each frame the 16 pixels of a tile hold 16 evenly spaced directions (what a 4x4 filter
    gathers), like the paper; the per-frame rotation and step offset come from the 2-D R2
    low-discrepancy sequence (Roberts 2018, as XeGTAO uses) instead of a 6 x 4 table, so
    frames never repeat and any number of accumulated frames is well spread (the paper's
    table gives 48 distinct directions over its 24 frames, each twice).
    """
    x = torch.arange(width, device=device).view(1, 1, 1, width)
    y = torch.arange(height, device=device).view(1, 1, height, 1)
    spatial_dir = (4 * ((x + y) & 3) + (y & 3)).to(dtype) / 16.0
    spatial_off = 0.25 * ((y - x) & 3).to(dtype)
    f = torch.as_tensor(frame, device=device).reshape(-1, 1, 1, 1).to(torch.float64)
    rotation = torch.frac(0.5 + f * _R2[0]).to(dtype)
    offset = torch.frac(0.5 + f * _R2[1]).to(dtype)
    return torch.frac(spatial_dir + rotation), torch.frac(spatial_off + offset)


def _noise(kind: str, height: int, width: int, frame, device, dtype):
    if kind == "none":
        half = torch.full((1, 1, 1, 1), 0.5, device=device, dtype=dtype)
        return half, half
    if kind == "paper":
        return paper_noise(height, width, frame, device, dtype)
    return r2_noise(height, width, frame, device, dtype)


def _safe_normalize(x: torch.Tensor, dim: int = 1, eps: float = 1e-12) -> torch.Tensor:
    return x * torch.rsqrt((x * x).sum(dim=dim, keepdim=True) + eps)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(dim=1, keepdim=True)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    ax, ay, az = a[:, 0:1], a[:, 1:2], a[:, 2:3]
    bx, by, bz = b[:, 0:1], b[:, 1:2], b[:, 2:3]
    return torch.cat([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=1)


def _depth_texture(z: torch.Tensor, valid: torch.Tensor, mode: str) -> torch.Tensor:
    """The buffer the horizon search samples, ``(B,1,H+2,W+2)``: ``1/z`` (``bilinear_inv``,
    ``nearest``) or ``z`` (``bilinear``) inside a one-texel frame.

    Background texels and the frame hold a large negative value (``-1e8`` times the largest
    valid value): a bilinear read in a quad with a background corner of non-negligible weight
    comes out negative, so "the quad holds a surface" needs no separate test. Reads past the last
    texel centres mix in the frame (negative) and, beyond it, ``grid_sample``'s zero padding
    (inverse depth 0: no surface): they never hit. A quad corner of exactly zero weight is not
    read, so a sample on the edge of a surface next to the background counts.
    """
    value = 1.0 / torch.where(valid, z, torch.ones_like(z)) if mode != "bilinear" else z
    value = torch.where(valid, value, torch.zeros_like(value))
    largest = value.detach().amax(dim=(1, 2, 3), keepdim=True).clamp_min(1.0 if mode == "bilinear" else 1e-30)
    far_below = (-1e8 * largest).clamp_min(-torch.finfo(z.dtype).max / 64)
    padded_valid = torch.nn.functional.pad(valid.to(value.dtype), (1, 1, 1, 1), value=0.0) > 0.5
    padded = torch.nn.functional.pad(value, (1, 1, 1, 1), value=0.0)
    return torch.where(padded_valid, padded, far_below)


def _grid_sample(texture: torch.Tensor, grid: torch.Tensor, nearest: bool) -> torch.Tensor:
    """The texture read: ``grid_sample`` with zero padding and ``align_corners``."""
    return torch.nn.functional.grid_sample(texture, grid, mode="nearest" if nearest else "bilinear",
                                           padding_mode="zeros", align_corners=True)


@torch.library.custom_op("torchocc::sample_texture", mutates_args=())
def _sample_texture(texture: torch.Tensor, grid: torch.Tensor, nearest: bool) -> torch.Tensor:
    """:func:`_grid_sample` as an opaque op for torch.compile: inductor would otherwise decompose
    it into scalar gathers, materialise the samples at full size and run ~4x slower than ATen's
    vectorised kernel on CPU (measured in bench_speed.py)."""
    return _grid_sample(texture, grid, nearest)


@_sample_texture.register_fake
def _(texture, grid, nearest):
    return texture.new_empty((grid.shape[0], texture.shape[1], grid.shape[1], grid.shape[2]))


def _sample_texture_setup(ctx, inputs, output):
    texture, grid, nearest = inputs
    ctx.save_for_backward(texture, grid)
    ctx.nearest = nearest


def _sample_texture_backward(ctx, grad):
    texture, grid = ctx.saved_tensors
    grad_texture, grad_grid = torch.ops.aten.grid_sampler_2d_backward(
        grad.contiguous(), texture, grid, 1 if ctx.nearest else 0, 0, True, [ctx.needs_input_grad[0], ctx.needs_input_grad[1]])
    return grad_texture, grad_grid, None


_sample_texture.register_autograd(_sample_texture_backward, setup_context=_sample_texture_setup)


def _sample(texture: torch.Tensor, grid: torch.Tensor, nearest: bool) -> torch.Tensor:
    return _sample_texture(texture, grid, nearest) if _is_compiling() else _grid_sample(texture, grid, nearest)


def _arc_cosine(h: torch.Tensor, gamma: torch.Tensor, sin_g: torch.Tensor, cos_g: torch.Tensor) -> torch.Tensor:
    # Paper Eq. 7 (per side): ∫_0^h cos(θ-γ)|sin θ| dθ = ¼(−cos(2h−γ) + cos γ + 2h sin γ).
    return 0.25 * (-torch.cos(2.0 * h - gamma) + cos_g + 2.0 * h * sin_g)


def _bent_slice(h0: torch.Tensor, h1: torch.Tensor, n: torch.Tensor):
    # Paper Algorithm 2 (as in XeGTAO): components of ∫ ω cos(θ−n)|sin θ| dθ over [h0, h1]
    # along the slice tangent (t0) and along V (t1); checked against quadrature in the tests.
    t0 = (
        6 * torch.sin(h0 - n) - torch.sin(3 * h0 - n) + 6 * torch.sin(h1 - n) - torch.sin(3 * h1 - n)
        + 16 * torch.sin(n) - 3 * (torch.sin(h0 + n) + torch.sin(h1 + n))
    ) / 12
    t1 = (-torch.cos(3 * h0 - n) - torch.cos(3 * h1 - n) + 8 * torch.cos(n) - 3 * (torch.cos(h0 + n) + torch.cos(h1 + n))) / 12
    return t0, t1


def _validate_options(slices, steps, radius, falloff, thickness, weighting, noise, max_radius_px, depth_sampling, step_power,
                      radius_scale=1.0, falloff_shape="linear"):
    if not isinstance(slices, int) or isinstance(slices, bool) or slices < 1:
        raise InputError(f"slices: expected an integer >= 1, got {slices!r}")
    if not (steps == "all" or (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1)):
        raise InputError(f"steps: expected an integer >= 1 or 'all', got {steps!r}")
    if not (isinstance(radius, (int, float)) and radius >= 0 and not math.isnan(radius)):
        raise InputError(f"radius: expected a number >= 0 (math.inf allowed), got {radius!r}")
    if not (0.0 <= falloff <= 1.0):
        raise InputError(f"falloff: expected a fraction of the radius in [0, 1], got {falloff!r}")
    if not (0.0 <= thickness < 1.0):
        raise InputError(f"thickness: expected a blend factor in [0, 1), got {thickness!r}")
    if weighting not in WEIGHTING:
        raise InputError(f"weighting: expected one of {WEIGHTING}, got {weighting!r}")
    if noise not in NOISE:
        raise InputError(f"noise: expected one of {NOISE}, got {noise!r}")
    if not (max_radius_px > 0):
        raise InputError(f"max_radius_px: expected a positive number of pixels, got {max_radius_px!r}")
    if depth_sampling not in DEPTH_SAMPLING:
        raise InputError(f"depth_sampling: expected one of {DEPTH_SAMPLING}, got {depth_sampling!r}")
    if not (step_power >= 1.0):
        raise InputError(f"step_power: expected a number >= 1, got {step_power!r}")
    if not (radius_scale > 0 and math.isfinite(radius_scale)):
        raise InputError(f"radius_scale: expected a positive finite number, got {radius_scale!r}")
    if falloff_shape not in FALLOFF_SHAPES:
        raise InputError(f"falloff_shape: expected one of {FALLOFF_SHAPES}, got {falloff_shape!r}")


def gtao(
    depth: torch.Tensor,
    normal: torch.Tensor,
    intrinsics: torch.Tensor,
    *,
    radius: float = 1.0,
    slices: int = 4,
    steps: Union[int, str] = 8,
    falloff: float = DEFAULTS["falloff"],
    thickness: float = DEFAULTS["thickness"],
    weighting: str = "cosine",
    noise: str = "none",
    frame: Union[int, torch.Tensor] = 0,
    max_radius_px: float = 256.0,
    bent_normals: bool = False,
    depth_sampling: str = DEFAULTS["depth_sampling"],
    step_power: float = DEFAULTS["step_power"],
    radius_scale: float = DEFAULTS["radius_scale"],
    falloff_shape: str = "linear",
    clamp: bool = True,
    chunk_samples: int = CHUNK_SAMPLES,
) -> GTAOResult:
    """Ground-truth ambient occlusion from a depth buffer and normals.

    Args:
        depth: ``(B,1,H,W)`` view-space z; 0 or +inf = background (visibility 1).
        normal: ``(B,3,H,W)`` view-space normals (normalised; back-facing ones flipped;
            zero-length ones rebuilt from depth).
        intrinsics: ``(B,3,3)`` or ``(3,3)``.
        radius: world-space search radius; ``math.inf`` searches each slice to the image border.
        slices: slices per pixel, spaced uniformly in azimuth around ``V``.
        steps: samples per side of each slice, or ``"all"`` for every pixel along the slice.
        falloff: fraction of ``radius`` over which a sample's weight fades to 0 (0 = hard cut);
            faded samples blend toward the tangent-plane horizon (XeGTAO's choice).
        thickness: paper §4.3 heuristic: 0 = pure heightfield; otherwise a horizon relaxes
            toward the samples below it, by this fraction of the gap per search radius of
            samples (per screen distance, so the result does not depend on the step count).
        weighting: ``"cosine"`` (the paper) or ``"uniform"`` (HBAO-style baseline).
        noise: ``"none"``, ``"paper"`` (4x4 tile + temporal rotations/offsets by ``frame``) or
            ``"r2"`` (the same 16 strata filled by the R2 sequence over frames).
        frame: frame index for temporal noise (int or ``(B,)`` tensor).
        max_radius_px: clamp of the projected radius in pixels (ignored for ``radius=inf``).
        bent_normals: also return the bent normal (paper Algorithm 2).
        depth_sampling: ``"nearest"``, ``"bilinear"`` (in z) or ``"bilinear_inv"`` (in 1/z).
        step_power: sample distribution exponent: step k sits at ``((k+offset)/steps)**power``
            of the radius (XeGTAO's SampleDistributionPower); unused for ``steps="all"``.
        radius_scale: the horizon search reaches ``radius * radius_scale`` (XeGTAO's
            RadiusMultiplier): a heuristic that compensates the heightfield's missing geometry,
            tuned against the mesh ground truth (see the README).
        falloff_shape: ``"linear"`` ramp of the falloff weight (XeGTAO) or ``"smooth"`` (its smoothstep).
        chunk_samples: depth samples evaluated at once (rows of pixels x slices x 2 sides x
            steps; 0 = everything at once): bounds the peak memory at any resolution and step
            count, and keeps each block in cache; results do not depend on it.
        clamp: clamp the visibility to [0,1] (default). The estimate never exceeds 1, but a few
            noisy slices of a heavily occluded pixel can fall below 0; denoisers that average
            noisy estimates (``clamp=False``) clamp after averaging to stay unbiased.

    Returns:
        :class:`GTAOResult` with ``visibility (B,1,H,W)`` and optionally ``bent_normal (B,3,H,W)``,
        in the input dtype (half inputs are computed in float32).

    Shape:
        depth ``(B,1,H,W)``, normal ``(B,3,H,W)``, intrinsics ``(B,3,3)`` or ``(3,3)``.

    Example:
        >>> import torch, torchocc
        >>> depth = torch.full((1, 1, 8, 8), 2.0)
        >>> normal = torch.tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1).expand(1, 3, 8, 8)
        >>> K = torchocc.camera.intrinsics_from_fov(1.0, 8, 8)
        >>> torchocc.gtao(depth, normal, K).visibility.shape
        torch.Size([1, 1, 8, 8])
    """
    _validate_options(slices, steps, radius, falloff, thickness, weighting, noise, max_radius_px, depth_sampling, step_power,
                      radius_scale, falloff_shape)
    check_tensor(depth, "depth")
    check_tensor(normal, "normal")
    sizes = check_shape(depth, ["B", "1", "H", "W"], "depth")
    check_same(sizes, check_shape(normal, ["B", "3", "H", "W"], "normal"), "normal", "depth")
    if normal.device != depth.device:
        raise InputError(f"normal: on device {normal.device}, but depth is on {depth.device}")
    check_depth_values(depth, "depth")
    out_dtype = depth.dtype
    work = compute_dtype(out_dtype)
    b, _, h, w = depth.shape
    k = batch_intrinsics(intrinsics, b).to(device=depth.device, dtype=work)
    z = depth.to(work)
    n_in = normal.to(work)
    return _gtao_impl(
        z, n_in, k, radius=float(radius) * float(radius_scale), slices=slices, steps=steps, falloff=float(falloff),
        thickness=float(thickness), weighting=weighting, noise=noise, frame=frame,
        max_radius_px=float(max_radius_px), bent_normals=bent_normals, depth_sampling=depth_sampling,
        step_power=float(step_power), falloff_shape=falloff_shape, clamp=bool(clamp), out_dtype=out_dtype,
        chunk_samples=int(chunk_samples),
    )


def _blocks(b: int, h: int, w: int, per_pixel_step: int, step_count: int, chunk_samples: int) -> tuple[int, int]:
    """Rows per chunk and steps per block so that one block holds about ``chunk_samples`` samples."""
    if chunk_samples <= 0:
        return h, step_count
    row = b * w * per_pixel_step
    rows = chunk_samples // max(row * step_count, 1)
    if rows >= 1:
        return min(rows, h), step_count
    return 1, max(1, min(step_count, chunk_samples // max(row, 1)))


def _gtao_impl(
    z, normal, k, *, radius, slices, steps, falloff, thickness, weighting, noise, frame, max_radius_px,
    bent_normals, depth_sampling, step_power, falloff_shape, clamp, out_dtype, chunk_samples,
) -> GTAOResult:
    b, _, h, w = z.shape
    dtype, device = z.dtype, z.device
    # Floors for norms and divisions: small enough to be invisible in the result, large enough
    # that their squares stay finite in gradients (no 0 * inf = NaN through torch.where).
    tiny = 1e-24 if dtype == torch.float64 else 1e-12
    acos_eps = 1e-7 if dtype == torch.float64 else 1e-6

    valid = valid_depth(z)
    z_safe = torch.where(valid, z, torch.ones_like(z))
    n = prepare_normals(normal, z, k)
    # Per-sample temporaries are updated in place when no gradient flows through them.
    in_place = not (torch.is_grad_enabled() and (z.requires_grad or normal.requires_grad or k.requires_grad))
    # (measured on CPU; other devices build the interleaved grid directly, and MPS lacks complex ops)
    complex_grid = in_place and not _is_compiling() and device.type == "cpu"
    complex_dtype = torch.complex128 if dtype == torch.float64 else torch.complex64
    texture = _depth_texture(z, valid, depth_sampling)
    dir_noise, step_noise = _noise(noise, h, w, frame, device, dtype)

    infinite = math.isinf(radius)
    step_count = int(math.ceil(math.hypot(h, w))) if steps == "all" else int(steps)
    # The search runs over blocks of about `chunk_samples` samples (rows of pixels x slices x
    # two sides x steps; a block holds fewer steps when one row alone is larger): every
    # per-sample temporary is block-sized, so peak memory is bounded at any resolution and any
    # step count, and a block stays in cache between the passes over it.
    # Two levels: the per-pixel slice geometry is computed for chunks of rows holding about
    # 8 x `chunk_samples` samples (fewer, larger tensor ops), the search itself in blocks.
    # Under torch.compile the arithmetic of a block fuses into a few kernels (only the texture
    # reads are materialised), so blocks 4x larger are faster there and unroll into fewer copies
    # (cold compile 36 s at 640x480 for "high" on 2 cores; bench_speed.py --compile).
    if _is_compiling():
        chunk_samples *= 4
    rows_per_chunk, _ = _blocks(b, h, w, 2 * slices, step_count, 8 * chunk_samples)
    inner_rows, step_block = _blocks(b, h, w, 2 * slices, step_count, chunk_samples)
    fx, fy = k[:, 0, 0].view(b, 1, 1, 1), k[:, 1, 1].view(b, 1, 1, 1)
    # grid_sample coordinates (align_corners=True) of the framed texture: texel i of the image
    # sits at (i + 1) * 2 / (size + 1) - 1.
    gsx, gsy = 2.0 / (w + 1), 2.0 / (h + 1)
    grid_scale = torch.tensor([gsx, gsy], dtype=dtype, device=device)
    pixel_limit = torch.tensor([w - 1.0, h - 1.0], dtype=dtype, device=device)
    slice_index = torch.arange(slices, dtype=dtype, device=device).view(1, slices, 1, 1)
    side_sign = torch.tensor([1.0, -1.0], dtype=dtype, device=device).view(1, 1, 2, 1, 1)

    def rows(t, r0, r1):
        return t[:, :, r0:r1] if t.dim() == 4 and t.shape[2] == h else t

    def chunk(r0: int, r1: int):
        nr = r1 - r0
        z_c, valid_c = z_safe[:, :, r0:r1], valid[:, :, r0:r1]
        n_c = n[:, :, r0:r1]
        rays = pixel_rays(k, h, w, rows=(r0, r1))  # (B,3,rows,W), unit z
        rx, ry = rays[:, 0:1], rays[:, 1:2]
        ray_len = torch.sqrt(rx * rx + ry * ry + 1.0)  # |r|
        view = -rays / ray_len  # V, independent of depth
        vx, vy, vz = view[:, 0:1], view[:, 1:2], view[:, 2:3]
        point_len = z_c * ray_len  # |P|

        # Azimuth frame around V, aligned with the normal: e_x is N made perpendicular to V
        # (blended with the screen x axis where N ~ V), e_y = e_x × V. The slice integrand has a
        # kink where |n_p| -> 0 (the slice plane perpendicular to the normal, at psi = pi/2 in
        # this frame); with nodes at (k + 1/2)/S the quadrature brackets that kink symmetrically
        # instead of sampling it, so an open surface seen at grazing angles stays within 2e-3
        # of 1 at 16 slices.
        screen_x = torch.cat([1.0 - vx * vx, -vx * vy, -vx * vz], dim=1)
        n_perp = n_c - view * _dot(n_c, view)
        e_x = _safe_normalize(n_perp + 1e-3 * _safe_normalize(screen_x))
        e_y = _cross(e_x, view)
        del screen_x, n_perp

        # ---- slice geometry for all slices at once, (B,S,rows,W) (Algorithm 1, lines 5-11)
        psi = math.pi * (slice_index + rows(dir_noise, r0, r1)) / slices
        cos_psi, sin_psi = torch.cos(psi), torch.sin(psi)
        tangent = [cos_psi * e_x[:, i:i + 1] + sin_psi * e_y[:, i:i + 1] for i in range(3)]  # t ⟂ V, in the slice
        # Direction in the image plane (z = 0) spanning the same slice plane with V: d = t - (t_z/V_z) V.
        ratio = tangent[2] / vz
        d_x, d_y = tangent[0] - ratio * vx, tangent[1] - ratio * vy
        su, sv = fx * d_x, fy * d_y
        screen_len = torch.sqrt(su * su + sv * sv + tiny)
        step_u, step_v = su / screen_len, sv / screen_len  # unit screen direction w of the + side
        # The normal projected into the slice has components (N·V, N·t) in its (V, t) basis.
        x_g = _dot(n_c, view)
        y_g = tangent[0] * n_c[:, 0:1] + tangent[1] * n_c[:, 1:2] + tangent[2] * n_c[:, 2:3]
        n_len = torch.sqrt(x_g * x_g + y_g * y_g + tiny)
        gamma = torch.atan2(y_g, torch.where((x_g.abs() + y_g.abs()) > 0, x_g, torch.ones_like(x_g)))
        sin_g, cos_g = y_g / n_len, x_g / n_len
        # Tangent-plane horizon cosines of the two sides, the hemisphere clamp: (B,S,2,rows,W).
        low = torch.stack([-sin_g, sin_g], dim=2)

        # A sample at screen distance t (pixels) along ±w has the pixel ray r + t e with
        # e = ±(w_u/fx, w_v/fy, 0); with a = 1 - iz z the vector S - P ∝ a r + t e, so
        #   (S-P)·V ∝ iz |P| - |r| - t (e·r)/|r|,   |S-P|^2 ∝ that^2 + t^2 |e × r|^2 / |r|^2
        # (times iz): two multiply-adds for the first, one more and an rsqrt for the cosine.
        e_u, e_v = step_u / fx, step_v / fy
        along = (e_u * rx + e_v * ry) / ray_len  # (e·r)/|r| of the + side
        across2 = (e_u * e_u + e_v * e_v + (e_u * ry - e_v * rx) ** 2) / (ray_len * ray_len)  # |e × r|^2/|r|^2
        slope = (-side_sign * along.unsqueeze(2)).unsqueeze(3)  # (B,S,2,1,rows,W)
        across2 = across2.unsqueeze(2).unsqueeze(3)
        neg_ray_len = (-ray_len).unsqueeze(2).unsqueeze(3)  # (B,1,1,1,rows,W)
        point_len6 = point_len.unsqueeze(2).unsqueeze(3)

        # Projected radius in pixels along w: radius * |(fx d_x, fy d_y)| / (|d| z) (clamped).
        if infinite:
            u_pix = torch.arange(w, dtype=dtype, device=device).view(1, 1, 1, w)
            v_pix = torch.arange(r0, r1, dtype=dtype, device=device).view(1, 1, nr, 1)
            reach = torch.stack([_border_distance(u_pix, v_pix, sgn * step_u, sgn * step_v, w, h, tiny) for sgn in (1.0, -1.0)], dim=2)
        else:
            d_len = torch.sqrt(d_x * d_x + d_y * d_y + tiny)
            reach = (radius * screen_len / (d_len * z_c)).clamp(max=max_radius_px).unsqueeze(2)  # (B,S,1,rows,W)
        reach = reach.unsqueeze(3)

        pixel_base = _pixel_base(w, r0, r1, dtype, device)
        base = (pixel_base + 1.0) * grid_scale - 1.0  # grid_sample coordinates of each pixel
        grid_step = torch.stack([side_sign * (step_u * gsx).unsqueeze(2), side_sign * (step_v * gsy).unsqueeze(2)], dim=-1).unsqueeze(3)
        if depth_sampling == "nearest":
            pix_step = torch.stack([side_sign * step_u.unsqueeze(2), side_sign * step_v.unsqueeze(2)], dim=-1).unsqueeze(3)
            rx6, ry6 = rx.unsqueeze(2).unsqueeze(3), ry.unsqueeze(2).unsqueeze(3)
        step_offset = rows(step_noise, r0, r1).unsqueeze(2).unsqueeze(3)  # (B|1,1,1,1,rows|1,W|1)
        low6 = low.unsqueeze(3)  # (B,S,2,1,rows,W)
        neg_low6 = -low6
        inv_falloff = torch.tensor(1.0 / falloff if falloff > 0 else 0.0, dtype=dtype, device=device)
        fall_scale = 1.0 / (falloff * max(radius, 1e-12)) if (not infinite and falloff > 0) else 0.0
        if thickness > 0:
            log_keep = math.log1p(-thickness) / reach.clamp_min(1.0)

        def search(q0: int, q1: int) -> torch.Tensor:
            """Horizon cosines (B,S,2,rows,W) of chunk rows q0..q1, steps in blocks of `step_block`."""
            def sub(t, grid_like=False):
                dim = t.dim() - (3 if grid_like else 2)
                return t.narrow(dim, q0, q1 - q0) if t.shape[dim] == nr else t

            s_reach, s_base, s_step = sub(reach), sub(base, True), sub(grid_step, True)
            s_slope, s_nrl, s_pl, s_across2 = sub(slope), sub(neg_ray_len), sub(point_len6), sub(across2)
            s_low, s_neg_low, s_offset = sub(low6), sub(neg_low6), sub(step_offset)
            best = None  # running max over steps of weight * (cos - low), thickness == 0
            horizon = s_low if thickness > 0 else None
            prev_t = None
            for j0 in range(0, step_count, step_block):
                j1 = min(j0 + step_block, step_count)
                j = torch.arange(j0, j1, dtype=dtype, device=device).view(1, 1, 1, j1 - j0, 1, 1)
                # ---- sample positions (Algorithm 1, lines 12-16), (B,S,2|1,J,rows,W)
                if steps == "all":
                    t = (j + 1.0).expand(1, 1, 1, j1 - j0, 1, 1)
                else:
                    frac = (j + s_offset) / step_count
                    if step_power != 1.0:
                        frac = frac ** step_power
                    t = torch.mul(frac, s_reach).clamp_min_(1.0) if in_place else torch.clamp(frac * s_reach, min=1.0)
                if depth_sampling == "nearest":
                    # the nearest texel, and its own centre as the sample position (off the slice line)
                    s_pix_base = sub(pixel_base, True)
                    pix = torch.addcmul(s_pix_base, t.unsqueeze(-1), sub(pix_step, True))
                    inside = ((pix >= 0) & (pix <= pixel_limit)).all(dim=-1, keepdim=True)
                    pix = torch.where(inside, torch.round(pix), torch.full_like(pix, -1.0))
                    grid = (pix + 1.0) * grid_scale - 1.0
                elif complex_grid:
                    # (u, v) pairs as complex numbers: one multiply-add with a vectorised inner loop,
                    # where broadcasting t over the trailing pair dimension is ~5x slower on CPU
                    grid = torch.view_as_real(torch.addcmul(torch.view_as_complex(s_base), t.to(complex_dtype),
                                                            torch.view_as_complex(s_step)))
                else:
                    grid = torch.addcmul(s_base, t.unsqueeze(-1), s_step)
                sampled = _sample(texture, grid.reshape(b, -1, w, 2), depth_sampling == "nearest").view(grid.shape[:-1])
                del grid
                if depth_sampling == "bilinear":
                    iz = torch.where(sampled > 0, 1.0 / sampled.clamp_min(tiny), -torch.ones_like(sampled))
                else:
                    iz = sampled
                hit = iz > 0 if (infinite or thickness > 0 or not in_place) else None
                # misses read <= 0: as iz = 0 they are points at infinity, which the distance test drops
                iz = iz.clamp_min_(0.0) if in_place else iz.clamp_min(0.0)
                if depth_sampling == "nearest":
                    off = pix - s_pix_base  # texel centre - pixel, in pixels
                    o_x, o_y = off[..., 0] / fx.view(b, 1, 1, 1, 1, 1), off[..., 1] / fy.view(b, 1, 1, 1, 1, 1)
                    xr, yr, rl = sub(rx6), sub(ry6), -s_nrl
                    cos_num = iz * s_pl + s_nrl - (o_x * xr + o_y * yr) / rl
                    side2 = (o_x * o_x + o_y * o_y + (o_x * yr - o_y * xr) ** 2) / (rl * rl)
                else:
                    cos_num = torch.addcmul(torch.addcmul(s_nrl, t, s_slope), iz, s_pl)
                    side2 = (t * t) * s_across2
                dist2 = torch.addcmul(side2, cos_num, cos_num)  # |S - P|^2 * iz^2
                inv_dist = torch.rsqrt(dist2)
                rise = torch.addcmul(s_neg_low, cos_num, inv_dist)  # cos of the sample minus the tangent-plane horizon
                dist = dist2.mul_(inv_dist) if in_place else dist2 * inv_dist  # |S - P| * iz
                del cos_num, side2, inv_dist
                if infinite:
                    weight = hit.to(dtype)
                elif falloff > 0:
                    # distance falloff: full weight to radius*(1-falloff), zero at radius (|S-P| = dist/iz)
                    if in_place:  # a miss has dist / 0 = inf: weight 0
                        weight = torch.addcdiv(inv_falloff, dist, iz, value=-fall_scale).clamp_(0.0, 1.0)
                    else:  # the same without the infinity, which would turn into 0 * inf = NaN in the gradient
                        iz_hit = torch.where(hit, iz, torch.ones_like(iz))
                        weight = torch.addcdiv(inv_falloff, dist, iz_hit, value=-fall_scale).clamp(0.0, 1.0) * hit
                    if falloff_shape == "smooth":
                        weight = weight * weight * (3.0 - 2.0 * weight)
                else:
                    weight = (dist <= radius * iz).to(dtype)
                lift = rise.mul_(weight) if in_place else weight * rise  # the faded sample's cos, minus the tangent-plane horizon
                if thickness == 0:
                    top = lift.amax(dim=3)
                    best = top if best is None else torch.maximum(best, top)
                    continue
                # ---- horizon update (line 17) with the thickness heuristic of §4.3: the horizon relaxes
                # per screen distance, not per sample, so the heuristic means the same at any step count:
                # over one full search radius of samples below it, the horizon closes `thickness` of its gap.
                inside = (weight > 0) & hit
                cand = s_low + lift
                t_full = t.expand(cand.shape)
                first = torch.zeros_like(t_full[:, :, :, :1]) if prev_t is None else prev_t
                gap = torch.cat([t_full[:, :, :, :1] - first, t_full[:, :, :, 1:] - t_full[:, :, :, :-1]], dim=3)
                blend = -torch.expm1(sub(log_keep) * gap.clamp_min(0.0))
                prev_t = t_full[:, :, :, -1:]
                for jj in range(j1 - j0):
                    c = cand[:, :, :, jj:jj + 1]
                    relaxed = horizon + blend[:, :, :, jj:jj + 1] * (c - horizon)
                    updated = torch.where(c > horizon, c, relaxed)
                    horizon = torch.where(inside[:, :, :, jj:jj + 1], torch.maximum(updated, s_low), horizon)
            if thickness == 0:
                return s_low.squeeze(3) + best.clamp_min(0.0)
            return horizon.squeeze(3)

        pieces = [search(q0, min(q0 + inner_rows, nr)) for q0 in range(0, nr, inner_rows)]
        horizon = torch.cat(pieces, dim=3) if len(pieces) > 1 else pieces[0]
        del pieces
        c_pos, c_neg = horizon[:, :, 0], horizon[:, :, 1]
        low_pos, low_neg = low[:, :, 0], low[:, :, 1]
        h_pos = torch.acos(c_pos.clamp(-1 + acos_eps, 1 - acos_eps))
        h_neg = -torch.acos(c_neg.clamp(-1 + acos_eps, 1 - acos_eps))
        # ---- inner integral (lines 18-26), as occlusion = open value - visible value: the open
        # slice's value integrates to exactly 1 over the azimuth, so only the occluded part is
        # estimated by quadrature (a control variate). An unoccluded pixel is exactly 1 for any
        # slice count and any noise, and a single noisy slice is never above 1.
        # Per side: occlusion = arc(open horizon) − arc(h), exactly 0 where no sample rose above
        # the tangent plane. Open horizons: arc(γ ± π/2) = ¼(2 cos γ + (2γ ± π) sin γ).
        raised_pos, raised_neg = c_pos > low_pos, c_neg > low_neg
        if weighting == "cosine":
            open_pos = 0.25 * (2.0 * cos_g + (2.0 * gamma + math.pi) * sin_g)
            open_neg = 0.25 * (2.0 * cos_g + (2.0 * gamma - math.pi) * sin_g)
            occ_pos = open_pos - _arc_cosine(h_pos, gamma, sin_g, cos_g)
            occ_neg = open_neg - _arc_cosine(h_neg, gamma, sin_g, cos_g)
            occluded = n_len * (torch.where(raised_pos, occ_pos, 0.0) + torch.where(raised_neg, occ_neg, 0.0))
        else:
            # uniform: ½(1 − cos h) per side, so the occluded part is ½(cos h − cos h_open)
            occluded = 0.5 * (torch.where(raised_pos, c_pos - low_pos, 0.0) + torch.where(raised_neg, c_neg - low_neg, 0.0))
        visibility = 1.0 - occluded.sum(dim=1, keepdim=True) / slices
        if clamp:
            visibility = visibility.clamp(0.0, 1.0)
        visibility = torch.where(valid_c, visibility, torch.ones_like(visibility))
        bent = None
        if bent_normals:
            t0, t1 = _bent_slice(h_neg, h_pos, gamma)
            weight0, weight1 = n_len * t0, n_len * t1
            bent_sum = torch.cat([(weight0 * tangent[i] + weight1 * view[:, i:i + 1]).sum(dim=1, keepdim=True) for i in range(3)], dim=1)
            bent = _safe_normalize(bent_sum)
            bent_len = _dot(bent_sum, bent_sum)
            bent = torch.where((bent_len > tiny) & valid_c, bent, n_c)
        return visibility, bent

    parts = [chunk(r0, min(r0 + rows_per_chunk, h)) for r0 in range(0, h, rows_per_chunk)]
    visibility = torch.cat([p[0] for p in parts], dim=2) if len(parts) > 1 else parts[0][0]
    bent = None
    if bent_normals:
        bent = torch.cat([p[1] for p in parts], dim=2) if len(parts) > 1 else parts[0][1]
    return GTAOResult(visibility.to(out_dtype), None if bent is None else bent.to(out_dtype))


def _pixel_base(w: int, r0: int, r1: int, dtype, device) -> torch.Tensor:
    """Pixel coordinates ``(u, v)`` of rows ``r0..r1``, ``(1,1,1,1,rows,W,2)``."""
    u = torch.arange(w, dtype=dtype, device=device).view(1, w).expand(r1 - r0, w)
    v = torch.arange(r0, r1, dtype=dtype, device=device).view(r1 - r0, 1).expand(r1 - r0, w)
    return torch.stack([u, v], dim=-1).view(1, 1, 1, 1, r1 - r0, w, 2)


def _border_distance(u, v, du, dv, w: int, h: int, tiny: float) -> torch.Tensor:
    """Screen distance (pixels) from (u, v) along unit direction (du, dv) to the last texel centres."""
    # Samples stay within the texel centres [0, W-1] x [0, H-1], where reads need no clamping.
    bu = torch.where(du > 0, (w - 1 - u) / du.clamp_min(tiny), u / (-du).clamp_min(tiny))
    bv = torch.where(dv > 0, (h - 1 - v) / dv.clamp_min(tiny), v / (-dv).clamp_min(tiny))
    return torch.minimum(bu, bv)


class GTAO(nn.Module):
    """Module form of :func:`gtao`: stores the keyword arguments, ``forward`` calls the function.

    Example:
        >>> module = GTAO.preset("high")
        >>> module.slices, module.steps
        (4, 8)
    """

    def __init__(
        self,
        *,
        radius: float = 1.0,
        slices: int = 4,
        steps: Union[int, str] = 8,
        falloff: float = DEFAULTS["falloff"],
        thickness: float = DEFAULTS["thickness"],
        weighting: str = "cosine",
        noise: str = "none",
        max_radius_px: float = 256.0,
        bent_normals: bool = False,
        depth_sampling: str = DEFAULTS["depth_sampling"],
        step_power: float = DEFAULTS["step_power"],
        radius_scale: float = DEFAULTS["radius_scale"],
        falloff_shape: str = "linear",
    ) -> None:
        super().__init__()
        _validate_options(slices, steps, radius, falloff, thickness, weighting, noise, max_radius_px, depth_sampling, step_power,
                          radius_scale, falloff_shape)
        self.radius, self.slices, self.steps = radius, slices, steps
        self.falloff, self.thickness, self.weighting, self.noise = falloff, thickness, weighting, noise
        self.max_radius_px, self.bent_normals = max_radius_px, bent_normals
        self.depth_sampling, self.step_power = depth_sampling, step_power
        self.radius_scale, self.falloff_shape = radius_scale, falloff_shape

    def options(self) -> dict:
        return dict(
            radius=self.radius, slices=self.slices, steps=self.steps, falloff=self.falloff, thickness=self.thickness,
            weighting=self.weighting, noise=self.noise, max_radius_px=self.max_radius_px,
            bent_normals=self.bent_normals, depth_sampling=self.depth_sampling, step_power=self.step_power,
            radius_scale=self.radius_scale, falloff_shape=self.falloff_shape,
        )

    @classmethod
    def preset(cls, name: str, **overrides) -> "GTAO":
        """A module with a named preset (:data:`PRESETS`), optionally overriding options."""
        if name not in PRESETS:
            raise InputError(f"preset: unknown name {name!r}; expected one of {tuple(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    def forward(self, depth: torch.Tensor, normal: torch.Tensor, intrinsics: torch.Tensor, frame=0) -> GTAOResult:
        return gtao(depth, normal, intrinsics, frame=frame, **self.options())

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.options().items())
