"""The scan as one per-pixel kernel: Dr.Jit traces this Python once and compiles it for the CPU
(LLVM: SIMD over pixels, all cores) or CUDA, from the same source (docs/kernel.md).

:func:`scan_image` computes what :func:`torchocc._scan.run_chunk` computes for a whole image, in
one pass: per pixel, the slice frame (Algorithm 1, lines 5-11), then per slice and side the march
over the steps with the running state kept in registers (the horizon model's maximum, the paper's
thickness heuristic, or the bitmask's lift, sectors and previous sample), then the slice integral
and the bent normal (lines 18-26). The torch path in :mod:`torchocc._scan` stays the reference
and the differentiable path; tests/test_kernel.py holds the two equal on the built-in scenes
(three by default, all of them in its slow sweep).

The loops over slices and steps are symbolic (``dr.while_loop``): the kernel's code does not grow
with their counts, and the counts, the image size and the float options are kernel parameters
(``dr.opaque``), so one compiled kernel serves every resolution and every value; only the
options that change the code (the model, the depth sampling, the falloff's shape, ...) give
another kernel. Dr.Jit caches compiled kernels on disk between processes.
"""

from __future__ import annotations

import math
import warnings
from functools import lru_cache
from typing import NamedTuple, Optional

import torch

from ._checks import InputError, _is_compiling, compute_dtype
from ._scan import (
    _TABLE_GAMMAS,
    BLEND_LIMIT,
    JOIN_RAMP,
    REACH_MARGIN,
    REACH_RAMP,
    SURFACE_LIMIT,
    WIDEN_LIMIT,
    ChunkOutput,
    ScanOptions,
    Texture,
    _sector_directions_cpu,
    sector_angles,
)
from .sh import COEFFICIENTS, COSINE_BANDS, band_of, coefficient_count, cubic_forms, linear_quadratic

__all__ = ["unavailable_reason", "use_kernel", "scan_image"]

_STATE: dict = {"drjit": None, "error": None}
# The lanes' tiles: TILE x TILE pixels, and in each the pixels of one class of the noise's NOISE_TILE x
# NOISE_TILE tile after the other (powers of two; docs/kernel.md, "Speed")
TILE, NOISE_TILE = 64, 4
_CLASS_SIZE = (TILE // NOISE_TILE) ** 2  # pixels of one class in a tile
_TILE_SHIFT, _CLASS_SHIFT, _GRID_SHIFT, _NOISE_SHIFT = (v.bit_length() - 1 for v in (TILE * TILE, _CLASS_SIZE, TILE // NOISE_TILE, NOISE_TILE))


def _drjit():
    """The ``drjit`` module, imported once (``None`` with the reason kept where it does not import)."""
    if _STATE["drjit"] is None and _STATE["error"] is None:
        try:
            import drjit

            _STATE["drjit"] = drjit
        except Exception as exc:  # ImportError, or a broken native library
            _STATE["error"] = f"drjit does not import ({type(exc).__name__}: {exc}); install the 'kernel' extra"
    return _STATE["drjit"]


def unavailable_reason(device: torch.device, dtype: torch.dtype) -> Optional[str]:
    """``None`` where the kernel runs on ``device`` for ``dtype``, else why not (one line)."""
    dr = _drjit()
    if dr is None:
        return _STATE["error"]
    if dtype not in (torch.float32, torch.float64):
        return f"the kernel computes in float32 or float64, not {dtype}"
    if device.type == "cpu":
        if not dr.has_backend(dr.JitBackend.LLVM):
            return "Dr.Jit found no LLVM library for its CPU back end (set DRJIT_LIBLLVM_PATH to a libLLVM >= 11)"
        return None
    if device.type == "cuda":
        if not dr.has_backend(dr.JitBackend.CUDA):
            return "Dr.Jit found no CUDA driver"
        return None
    return f"the kernel runs on CPU and CUDA devices, not {device.type}"


def use_kernel(backend: str, compiled: bool, *inputs, caller: str = "gtao", what: str = "the scan") -> bool:
    """Whether ``what`` runs in its kernel (the ``backend`` option; docs/kernel.md): not for inputs
    that require grad, nor compiled; the first input names the device and dtype."""
    if backend == "torch" or compiled or _is_compiling():
        return False
    if torch.is_grad_enabled() and any(isinstance(x, torch.Tensor) and x.requires_grad for x in inputs):
        return False  # the torch path is the differentiable one
    depth = inputs[0]
    reason = unavailable_reason(depth.device, compute_dtype(depth.dtype))
    if reason is None:
        return True
    if backend == "kernel":
        raise InputError(f"{caller}: backend='kernel' cannot run here: {reason}")
    if (caller, reason) not in _WARNED:
        _WARNED.add((caller, reason))
        warnings.warn(f"torchocc.{caller}: {what} runs on the torch path (slower) because {reason}; "
                      "backend='torch' chooses it without this warning", RuntimeWarning, stacklevel=3)
    return False


_WARNED: set = set()  # the (caller, reason) pairs already warned about (once per process each)


class _Types(NamedTuple):
    """The Dr.Jit array types of one back end and precision."""

    F: type  # float
    U: type  # uint32 (indices)
    U64: type  # the bitmask's sectors
    B: type  # masks
    F4: type  # four floats, read by one packet gather (the surface texture's texels)
    F2: type  # two (the packed texels)
    F16: type  # half floats (the packed texels' gradients)
    F2h: type  # two of them, written by one packet scatter


def _types(device: torch.device, dtype: torch.dtype) -> _Types:
    dr = _drjit()
    mod = dr.cuda if device.type == "cuda" else dr.llvm
    double = dtype == torch.float64
    return _Types(mod.Float64 if double else mod.Float32, mod.UInt32, mod.UInt64, mod.Bool,
                  mod.Array4f64 if double else mod.Array4f, mod.Array2f64 if double else mod.Array2f, mod.Float16,
                  mod.Array2f16)


def _flat(x: torch.Tensor, tp):
    """A torch tensor as a flat Dr.Jit array of type ``tp`` (shares memory where the layout allows)."""
    return tp(x.detach().contiguous().reshape(-1))


def _camera(k: torch.Tensor, b: int, like: torch.Tensor, tp):
    """``(fx, fy, cx, cy)`` per batch element of intrinsics ``k`` (``(3,3)``, ``(1,3,3)`` or
    ``(B,3,3)``), in ``like``'s dtype and device, as one flat array of type ``tp``: what the kernels
    read at ``4 b + (0, 1, 2, 3)``."""
    k = k.detach().reshape(-1, 3, 3).to(device=like.device, dtype=like.dtype)
    k = k.expand(b, 3, 3) if k.shape[0] == 1 else k
    return _flat(torch.stack([k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2]], dim=1), tp)


def _backend(device: torch.device, dtype: torch.dtype):
    """``(drjit, its array types for device and dtype)``, with as many CPU threads as torch's
    (OMP_NUM_THREADS, torch.set_num_threads)."""
    dr = _drjit()
    threads = torch.get_num_threads()
    if device.type == "cpu" and dr.thread_count() != threads:
        dr.set_thread_count(threads)
    return dr, _types(device, dtype)


def _run(dr, trace, outputs: list) -> None:
    """Trace a kernel (``trace()`` schedules its scatters), evaluate ``outputs`` and wait for them."""
    try:
        trace()
        dr.eval(*outputs)
    except RuntimeError as e:
        # Dr.Jit wraps an exception raised while it traces a loop (a Ctrl-C lands there as often as
        # anywhere) in a RuntimeError: hand an interrupt back as the interrupt it is
        interrupt = _interrupt_in(e)
        if interrupt is not None:
            raise interrupt from e
        raise
    # Dr.Jit launches kernels asynchronously (a thread pool on the CPU, its own stream on CUDA): wait,
    # so that the torch ops that read the outputs (and any timing of the call) see a finished pass
    dr.sync_thread()


def _interrupt_in(error: BaseException) -> Optional[BaseException]:
    """The ``KeyboardInterrupt`` among an exception's causes, if any."""
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, KeyboardInterrupt):
            return error
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return None


def scan_image(texture: Texture, back: Optional[Texture], z: torch.Tensor, normal: torch.Tensor, valid: torch.Tensor,
               k: torch.Tensor, dir_noise: torch.Tensor, step_noise: torch.Tensor, opts: ScanOptions) -> ChunkOutput:
    """The whole image's :class:`~torchocc._scan.ChunkOutput` (the arguments as for
    :func:`torchocc._scan.run_chunk`, all rows at once, the sector tables its own), computed by the
    kernel; with ``opts.transfer`` also the SH transfer (as :func:`torchocc._transfer.transfer_rows`
    computes it from the slice record)."""
    dr, tp = _backend(z.device, z.dtype)
    b, _, h, w = z.shape
    F, U = tp.F, tp.U

    def noise(x):
        """A noise image that repeats with its own size (the whole image, a 4x4 tile, or one value):
        the kernel reads it at (y mod its height, x mod its width)."""
        x = x.to(z.dtype)
        sb = x.shape[2] * x.shape[3] if x.shape[0] == b and b > 1 else 0
        return _flat(x, F), sb, dr.opaque(U, x.shape[2]), dr.opaque(U, x.shape[3])

    packed = texture.surface is not None and texture.surface.shape[1] == 2  # (surface_texels(packed=True))
    inputs = _Inputs(
        # (no image where the kernel reads 1/z from the surface texels: build_texture(for_kernel=True))
        tex=None if texture.image is None else _flat(texture.image, F),
        far_below=None if texture.image is not None or texture.far_below is None else _flat(texture.far_below.reshape(-1), F),
        # the surface texture texel-interleaved and padded to four values: one packet gather reads a texel
        surface=None if texture.surface is None or packed else _flat(_texels(texture.surface), F),
        back=None if back is None else _flat(back.image, F),
        z=_flat(z, F), normal=_flat(normal, F), valid=_flat(valid, tp.B),
        k=_camera(k, b, z, F),
        dir_noise=noise(dir_noise), step_noise=noise(step_noise),
        boundaries=_flat(_boundaries(opts.sectors, opts.weighting).to(device=z.device, dtype=z.dtype), F)
        if opts.occlusion == "bitmask" and (opts.bent_normals or opts.transfer) else None,
        border=None if texture.border is None else _flat(texture.border, F),
        packed=_flat(texture.surface.permute(0, 2, 3, 1), F) if packed else None,  # (a view of the buffer)
    )
    n_pix = b * h * w
    tiles_x, tiles_y = -(-w // TILE), -(-h // TILE)
    lanes = tiles_x * tiles_y * TILE * TILE  # per image: whole tiles
    size = _Size(*(dr.opaque(U, v) for v in (w, h, h * w, w + 2, (h + 2) * (w + 2))), *(dr.opaque(F, v) for v in (w + 2, h + 2)),
                 dr.opaque(U, tiles_x), dr.opaque(U, lanes))
    params = _params(dr, F, U, opts)
    # the surface texture's fourth plane, where there is one, is each texel's object thickness
    params["thickness_plane"] = texture.surface is not None and texture.surface.shape[1] == 4
    record = opts.slices_out

    buffers = {}  # per field, the torch memory its arrays map: (channels, B, per image, H, W)
    dr.flush_malloc_cache()  # (the outputs are torch's memory now: Dr.Jit's pooled blocks would sit beside them)

    def arrays(name, count, length, tp_=F):
        # One array per channel: each array takes one scatter per kernel, since Dr.Jit ends the
        # kernel at a second scatter into the same array and starts another that computes everything
        # again (three channels in one array took three passes; docs/kernel.md, "Speed"). Each
        # field's arrays map one torch buffer, which then is the output without a copy (the sector
        # bits: int64 seen as uint64; a concatenation and a conversion of the halves had cost two
        # copies of 8 bytes a pixel, half and slice).
        # (empty: a lane writes every pixel of every output; a torch fill is a full-size torch op
        # between two kernels, docs/kernel.md, "Two thread pools on one machine")
        dtype = z.dtype if tp_ is F else torch.int64
        buffers[name] = torch.empty(count, b, length // n_pix, h, w, dtype=dtype, device=z.device)
        return tuple(tp_((buffers[name][i] if tp_ is F else buffers[name][i].view(torch.uint64)).reshape(-1))
                     for i in range(count))

    out = _Outputs(
        visibility=arrays("visibility", 1, n_pix), bent=arrays("bent", 3, n_pix) if opts.bent_normals else None,
        tangent=arrays("tangent", 3, n_pix) if record else None,
        horizon=arrays("horizon", 2, opts.slices * n_pix) if record else None,  # per half: (B, S, H, W)
        sectors=arrays("sectors", 2, opts.slices * n_pix, tp.U64) if record and opts.occlusion == "bitmask" else None,
        transfer=arrays("transfer", coefficient_count(int(opts.transfer)), n_pix) if opts.transfer else None,
    )
    if z.device.type == "cuda":  # torch wrote the inputs on its stream; Dr.Jit runs on its own
        torch.cuda.current_stream(z.device).synchronize()
    _run(dr, lambda: _kernel(dr, tp, inputs, size, params, out._replace(visibility=out.visibility[0]), opts, b * lanes),
         [a for f in out if f is not None for a in f])

    def back_to_torch(name):
        """``(B, C, H, W)`` of field ``name``'s channels (each ``(B, H, W)``, or ``(B, S, H, W)`` per
        half): for B = 1 a view of the buffer its arrays map."""
        buffer = buffers.get(name)  # (a field not computed has none)
        return None if buffer is None else buffer.permute(1, 0, 2, 3, 4).reshape(b, -1, h, w)

    return ChunkOutput(back_to_torch("visibility"), back_to_torch("bent"), back_to_torch("tangent"),
                       back_to_torch("horizon"), back_to_torch("sectors"), back_to_torch("transfer"))


def packs(occlusion: str, depth_sampling: str, dtype: torch.dtype) -> bool:
    """Whether gtao's scan reads packed texels (surface_texels(packed=True); docs/kernel.md,
    "Packed texels"): the horizon model's plane reads in float32 (float64 stays exact; the bitmask
    also reads each texel's thickness)."""
    return occlusion == "horizon" and depth_sampling == "plane" and dtype == torch.float32


def _texels(planes: torch.Tensor) -> torch.Tensor:
    """``(B, H, W, 4)``: the ``(B, 3|4, H, W)`` surface planes texel-interleaved (three padded with a
    zero). Planes that are already a view of such a buffer (``build_texture(for_kernel=True)``)
    give it back as it is; others are written once into the new layout (133 MB at 3840x2160)."""
    b, c, h, w = planes.shape
    if planes.stride() == (h * w * 4, 1, w * 4, 4) and planes.storage_offset() == 0 \
            and planes.untyped_storage().nbytes() >= b * h * w * 4 * planes.element_size():
        # (a fourth lane beyond three planes is the buffer's zero padding)
        return torch.as_strided(planes, (b, h, w, 4), (h * w * 4, w * 4, 4, 1))
    out = planes.new_zeros(b, h, w, 4)
    out[..., :c] = planes.permute(0, 2, 3, 1)
    return out


@lru_cache(maxsize=8)
def _boundaries(sectors: int, weighting: str) -> torch.Tensor:
    """``(G, N+1, 4)`` float64, per gamma and sector boundary of the + side: the bent normal's sector
    integrals of :func:`torchocc._scan.sector_directions` summed from V to the boundary (a run of
    occluded sectors is then one difference), the boundary's angle from V
    (:func:`torchocc._scan.sector_angles`, for the transfer) and a zero: one packet read a boundary."""
    total = _sector_directions_cpu(sectors, weighting).cumsum(dim=1)
    cumulative = torch.cat([torch.zeros_like(total[:, :1]), total], dim=1)
    angles = sector_angles(sectors, weighting).unsqueeze(-1)
    return torch.cat([cumulative, angles, torch.zeros_like(angles)], dim=-1)


def _from_half(dr, F, U, h):
    """The float32 value of IEEE half-precision bits ``h`` (in the low 16 bits of a uint32): a
    normal half's exponent and mantissa moved into float32's places with the exponent rebiased (+112),
    a subnormal's mantissa times 2**-24 (a multiply of a float32 subnormal by 2**112 would read as 0:
    the kernels run with denormals as zero); the sign set back. Half infinities and NaN come out as
    large finite values (surface_texels clamps the halves it writes)."""
    magnitude = h & 0x7FFF
    normal = dr.reinterpret_array(F, (magnitude << 13) + 0x38000000)  # (127 - 15) << 23
    value = dr.select(magnitude < 0x400, F(magnitude) * 5.960464477539063e-08, normal)  # 2 ** -24
    return dr.reinterpret_array(F, dr.reinterpret_array(U, value) | ((h & 0x8000) << 16))


class _Inputs(NamedTuple):
    tex: object  # None: 1/z from the surface texels' first lane, far_below where they have none
    far_below: object  # (B,): the image's value off the surfaces (build_texture), where tex is None
    surface: object
    back: object
    z: object
    normal: object
    valid: object
    k: object  # (B, 4): fx, fy, cx, cy
    dir_noise: tuple  # (values, batch stride, row stride, column stride)
    step_noise: tuple
    boundaries: object  # (G, N+1, 4): _boundaries
    border: object = None  # (B, 2H + 2W): the border texels' outward 1/z slopes (_scan.border_slopes)
    packed: object = None  # (B, H, W, 2): surface_texels(packed=True), read instead of surface where given


class _Size(NamedTuple):
    w: object
    h: object
    hw: object
    tw: object  # framed width W + 2
    thw: object  # framed size (H + 2) (W + 2)
    twf: object  # the framed width and height as floats
    thf: object
    tiles_x: object  # tiles per image row, and lanes per image (whole tiles)
    lanes: object


class _Outputs(NamedTuple):
    visibility: object
    bent: object
    tangent: object
    horizon: object
    sectors: object
    transfer: object


def _params(dr, F, U, opts: ScanOptions) -> dict:
    """The options that are numbers, as kernel parameters (one compiled kernel for every value)."""
    finite = math.isfinite(opts.radius)
    thickness_log = math.log1p(-opts.thickness) if 0 < opts.thickness < 1 else -math.inf
    return dict(
        slices=dr.opaque(U, opts.slices), steps=dr.opaque(U, opts.step_count),
        inv_slices=dr.opaque(F, 1.0 / opts.slices), inv_steps=dr.opaque(F, 1.0 / opts.step_count),
        radius=dr.opaque(F, opts.radius if finite else 0.0), max_radius_px=dr.opaque(F, opts.max_radius_px),
        inv_falloff=dr.opaque(F, 1.0 / opts.falloff if opts.falloff > 0 else 0.0),
        inv_falloff_radius=dr.opaque(F, 1.0 / (opts.falloff * opts.radius) if opts.falloff > 0 and finite and opts.radius > 0 else 0.0),
        step_power=dr.opaque(F, opts.step_power), thickness_log=dr.opaque(F, thickness_log),
        object_thickness=dr.opaque(F, opts.object_thickness if math.isfinite(opts.object_thickness) else 0.0),
        sector_count=dr.opaque(U, opts.sectors),
    )


def _kernel(dr, tp: _Types, inp: _Inputs, size: _Size, prm: dict, out: _Outputs, opts: ScanOptions, n_lanes: int) -> None:
    """Trace the pass over every pixel (one lane each) and schedule its outputs' scatters."""
    dr = SelectMinMax(dr)
    F, U = tp.F, tp.U
    tiny = 1e-24 if F.__name__.endswith("64") else 1e-12
    guard = torch.finfo(torch.float64 if F.__name__.endswith("64") else torch.float32).tiny  # the torch path's clamps
    acos_eps = 1e-7 if F.__name__.endswith("64") else 1e-6
    pi = math.pi
    # Lanes run over tiles of TILE x TILE pixels, and inside a tile over the classes of the noise's
    # tile one after the other: first every pixel at (x, y) = (0, 0) mod NOISE_TILE, row by row,
    # then (1, 0), and so on. The pixels of one class march the same directions at the same step
    # fractions, so a SIMD packet's reads, and those of the packets after it, fall on nearby texels
    # of the same rows (faster than a tile's raster order in development runs; docs/kernel.md,
    # "Speed"). Lanes beyond the image's right or bottom edge are off the surfaces (they march no
    # steps) and write nothing.
    lane = dr.arange(U, n_lanes)
    bi = lane // size.lanes
    tile_lane = lane - bi * size.lanes
    tile = tile_lane >> _TILE_SHIFT
    within = tile_lane & (TILE * TILE - 1)
    kind, at = within >> _CLASS_SHIFT, within & (_CLASS_SIZE - 1)
    tile_y = tile // size.tiles_x
    x = (tile - tile_y * size.tiles_x) * TILE + ((at & (TILE // NOISE_TILE - 1)) << _NOISE_SHIFT) + (kind & (NOISE_TILE - 1))
    y = tile_y * TILE + ((at >> _GRID_SHIFT) << _NOISE_SHIFT) + (kind >> _NOISE_SHIFT)
    active = (x < size.w) & (y < size.h)
    x, y = dr.minimum(x, size.w - 1), dr.minimum(y, size.h - 1)
    p = y * size.w + x
    idx = bi * size.hw + p
    fx, fy = dr.gather(F, inp.k, bi * 4), dr.gather(F, inp.k, bi * 4 + 1)
    cx, cy = dr.gather(F, inp.k, bi * 4 + 2), dr.gather(F, inp.k, bi * 4 + 3)
    xf, yf = F(x), F(y)
    rx, ry = (xf - cx) / fx, (yf - cy) / fy
    # Pixels off the surfaces march no steps: their step loops end at once, and a SIMD packet whose
    # lanes are all such pixels (the sky) skips the marches; their slice record is "unoccluded"
    # (a horizon measure of 1, no sectors), as the torch path's (gtao._slice_visibility).
    valid = dr.gather(tp.B, inp.valid, idx) & active
    zp = dr.select(valid, dr.gather(F, inp.z, idx), 1.0)  # (the depth as given: any value off the surfaces)
    nbase = bi * (3 * size.hw) + p
    nx, ny, nz = (dr.gather(F, inp.normal, nbase + c * size.hw) for c in range(3))

    def noise_at(spec):
        values, sb, nh, nw = spec
        return dr.gather(F, values, bi * sb + (y % nh) * nw + x % nw)

    dir_noise, step_noise = noise_at(inp.dir_noise), noise_at(inp.step_noise)

    # Per pixel (slice_frame): V, the azimuth frame (e_x, e_y) around it aligned with the normal.
    ray_len = dr.sqrt(rx * rx + ry * ry + 1.0)
    vx, vy, vz = -rx / ray_len, -ry / ray_len, -1.0 / ray_len
    sxx, sxy, sxz = 1.0 - vx * vx, -vx * vy, -vx * vz
    inv = dr.rsqrt(sxx * sxx + sxy * sxy + sxz * sxz + tiny)
    ndv = nx * vx + ny * vy + nz * vz
    ex, ey, ez = nx - vx * ndv + 1e-3 * sxx * inv, ny - vy * ndv + 1e-3 * sxy * inv, nz - vz * ndv + 1e-3 * sxz * inv
    inv = dr.rsqrt(ex * ex + ey * ey + ez * ez + tiny)
    ex, ey, ez = ex * inv, ey * inv, ez * inv
    fx_, fy_, fz_ = ey * vz - ez * vy, ez * vx - ex * vz, ex * vy - ey * vx  # e_y = e_x × V
    point_len = zp * ray_len
    base_u, base_v = xf + 1.0, yf + 1.0  # the pixel's framed texel
    tex_base = bi * size.thw
    finite = math.isfinite(opts.radius)
    wf, hf = F(size.w), F(size.h)

    def tangent_of(s):
        psi = (F(s) + dir_noise) * (pi * prm["inv_slices"])
        c, sn = dr.cos(psi), dr.sin(psi)
        return c * ex + sn * fx_, c * ey + sn * fy_, c * ez + sn * fz_

    if out.tangent is not None:
        tx0, ty0, tz0 = tangent_of(U(0))
        for c, comp in enumerate((tx0, ty0, tz0)):
            dr.scatter(out.tangent[c], comp, idx, active)

    # Every gather index is clamped into its array: a NaN or infinite coordinate (inputs read with the
    # checks off) converts to an arbitrary integer, and an out-of-bounds gather would crash the process.
    last_texel = size.thw - 1
    last_quad = size.thw - size.tw - 2

    def quad_at(u, v):
        """The texel index of the top-left corner of the bilinear quad at clamped framed coordinates
        (u, v), and the offsets from it (torchocc._scan._quad)."""
        u0 = dr.minimum(dr.floor(u), size.twf - 2.0)
        v0 = dr.minimum(dr.floor(v), size.thf - 2.0)
        return tex_base + dr.minimum(U(v0) * size.tw + U(u0), last_quad), u - u0, v - v0

    def lerp2(c00, c01, c10, c11, au, av):
        """Bilinear interpolation of a quad's four values at offsets (au, av) from its first."""
        return (1.0 - av) * ((1.0 - au) * c00 + au * c01) + av * ((1.0 - au) * c10 + au * c11)

    def read(image, u, v, nearest):
        """A framed texture at framed texel coordinates (u, v), clamped onto the frame (which reads
        negative: no surface), bilinear or nearest (as torchocc._scan.read_texture's flat reads)."""
        tw, th = size.twf, size.thf
        u = dr.clip(u, 0.0, tw - 1.0)
        v = dr.clip(v, 0.0, th - 1.0)
        if nearest:
            return dr.gather(F, image, tex_base + dr.minimum(U(dr.round(v)) * size.tw + U(dr.round(u)), last_texel))
        i, au, av = quad_at(u, v)
        t00, t01 = dr.gather(F, image, i), dr.gather(F, image, i + 1)
        t10, t11 = dr.gather(F, image, i + size.tw), dr.gather(F, image, i + size.tw + 1)
        return lerp2(t00, t01, t10, t11, au, av)

    def falloff_weight(dist, iz, hit):
        if not finite:
            return dr.select(hit, F(1.0), F(0.0))
        if opts.radius == 0:
            return F(0.0)
        if opts.falloff == 0:
            return dr.select((dist <= prm["radius"] * iz) & hit, F(1.0), F(0.0))
        # (a miss divides by zero: its weight is selected away)
        wgt = dr.clip(prm["inv_falloff"] - dist / iz * prm["inv_falloff_radius"], 0.0, 1.0)
        if opts.falloff_shape == "smooth":
            wgt = wgt * wgt * (3.0 - 2.0 * wgt)
        return dr.select(hit, wgt, 0.0)

    nearest = opts.depth_sampling == "nearest"
    plane = opts.depth_sampling == "plane"  # the nearest surface texel's plane (torchocc._scan.plane_read)
    extend = opts.off_screen == "extend"

    def inverse_depth(value):
        """A depth texture's read as 1/z, 0 where it holds no surface (torchocc._scan._inverse_depth)."""
        if opts.depth_sampling == "bilinear":
            return dr.select(value > 0, 1.0 / dr.select(value > 0, value, F(1.0)), F(0.0))
        return dr.maximum(value, 0.0)

    surfaces = inp.surface is not None or inp.packed is not None  # (packed: plane reads, which need no more)
    far_below = None if inp.far_below is None else dr.gather(F, inp.far_below, bi)
    thickness_plane = prm["thickness_plane"]  # each texel's object thickness in the packet's fourth lane
    object_inf = math.isinf(opts.object_thickness)
    iz_pixel = ray_len / point_len  # 1/z

    def texel_at(index):
        """The surface texel at ``index``: one packet gather of its four floats, or of the packed
        texel's two (``surface_texels(packed=True)``: 1/z, and its gradient relative to it as two
        halves)."""
        if inp.packed is None:
            return dr.gather(tp.F4, inp.surface, index)
        pair = dr.gather(tp.F2, inp.packed, index)
        bits = dr.reinterpret_array(U, pair.y)
        return tp.F4(pair.x, _from_half(dr, F, U, bits & 0xFFFF) * pair.x, _from_half(dr, F, U, bits >> 16) * pair.x, 0.0)

    def surface_at(su_, sv_, on_image=False):
        """The nearest texel (one packet: 1/z, its screen gradient, the thickness plane or a zero) and
        the offsets to (su_, sv_) (torchocc._scan.read_surface). ``on_image``: (su_, sv_) is clamped
        onto the image already (off_screen="extend"), so inside the frame: no second clamp, and the
        rounded coordinates are the texel's."""
        tw, th = size.twf, size.thf
        if on_image:
            ru, rv = dr.round(su_), dr.round(sv_)
            texel = texel_at(tex_base + dr.minimum(U(rv) * size.tw + U(ru), last_texel))
            return texel, su_ - ru, sv_ - rv
        texel = texel_at(tex_base + dr.minimum(U(dr.round(dr.clip(sv_, 0.0, th - 1.0))) * size.tw
                                               + U(dr.round(dr.clip(su_, 0.0, tw - 1.0))), last_texel))
        return texel, su_ - dr.round(su_), sv_ - dr.round(sv_)

    def quad_texels(su_, sv_):
        """The surface texels of the bilinear quad at (su_, sv_), one packet each (1/z, d/du, d/dv
        and the thickness plane or a zero), and the offsets into the quad."""
        i00, au, av = quad_at(dr.clip(su_, 0.0, size.twf - 1.0), dr.clip(sv_, 0.0, size.thf - 1.0))
        return tuple(dr.gather(tp.F4, inp.surface, i00 + (size.tw if dy else 0) + dx)
                     for dy, dx in ((0, 0), (0, 1), (1, 0), (1, 1))), au, av

    def surface_fit(su_, sv_, iz_read, quad=None):
        """How far a read is off the planes of its quad's four texels, weighted bilinearly, in units
        of BLEND_LIMIT of itself, and the weighted gradient (torchocc._scan.blended_read); ``quad``:
        :func:`quad_texels` at (su_, sv_), where the read already gathered them."""
        if plane:  # the read lies on its texel's plane: (quad: that one texel)
            texel = quad[0]
            return F(0.0), texel.y, texel.z, (texel.w if thickness_plane else None)
        texels, au, av = quad_texels(su_, sv_) if quad is None else quad
        deviation, g_u, g_v, thick = F(0.0), F(0.0), F(0.0), None
        for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
            w = (au if dx else 1.0 - au) * (av if dy else 1.0 - av)
            texel = texels[k]
            iz_c, gu, gv = texel.x, texel.y, texel.z
            predicted = iz_c + gu * (au - dx) + gv * (av - dy)
            if k == 0:
                deviation, g_u, g_v = w * dr.abs(iz_read - predicted), w * gu, w * gv
            else:
                deviation, g_u, g_v = deviation + w * dr.abs(iz_read - predicted), g_u + w * gu, g_v + w * gv
            if thickness_plane:
                thick = w * texel.w if k == 0 else thick + w * texel.w
        return deviation / dr.maximum(BLEND_LIMIT * dr.abs(iz_read), guard), g_u, g_v, thick

    def march_bitmask(distance, sample, measure, low, slope, across2, du, dv):
        """The bitmask model's march over the steps of one side (torchocc._scan.reduce_bitmask, its
        start bitmask_start): the lift of the slabs that reach the tangent plane and the sectors
        of the thinner ones."""
        n_sec = F(prm["sector_count"])

        def ramp(ratio):  # _scan._ramp: a threshold at 1 made continuous
            return dr.clip((1.0 + JOIN_RAMP - ratio) * (0.5 / JOIN_RAMP), 0.0, 1.0)

        def mix(a, b, w):  # _scan._mix: exact at w = 0 and w = 1
            return a * (1.0 - w) + b * w

        def rate_of(t, cos_num, inv_dist):  # d cos / dt at constant inverse depth (_cosine_rate)
            return t * across2 * (slope * t - cos_num) * (inv_dist * inv_dist * inv_dist)

        def step(j, lift, sectors, front, front_iz, front_slope, front_t, mid_before):
            jf = F(j)
            t = distance(jf)
            mid_after = distance(jf + 0.5)
            smp = sample(t)
            hit = smp.hit
            if surfaces:
                iz_read = smp.value if opts.depth_sampling != "bilinear" else 1.0 / dr.select(smp.value > 0, smp.value, F(1.0))
                off_plane, g_u, g_v, thick = surface_fit(smp.u, smp.v, iz_read, smp.quad)
                surface = ramp(off_plane)
                iz_slope = g_u * du + g_v * dv
                solid = hit & (surface > 0)
                weight = dr.select(solid, smp.weight * surface, 0.0)
            else:
                solid = hit
                weight = dr.select(solid, smp.weight, 0.0)
            iz = smp.iz
            if thickness_plane:
                pushed = iz / (1.0 + thick * iz)
            else:
                pushed = F(0.0) if object_inf else iz / (1.0 + prm["object_thickness"] * iz)
            if inp.back is not None:
                value = read(inp.back, smp.u, smp.v, nearest or plane)  # (plane: the front's texel)
                if opts.depth_sampling == "bilinear":
                    value = dr.select(value > 0, 1.0 / dr.select(value > 0, value, F(1.0)), F(-1.0))
                if plane or extend:  # the layer's depth gap behind the continued front (_scan._read_back):
                    # taken at the read texel's centre (plane reads), or at the border for reads beyond it
                    ref = smp.quad[0].x if plane else smp.border_iz
                    keep = (value > 0) & (ref > 0) & (iz > 0)
                    if not plane:
                        keep = keep & smp.beyond
                    gap = 1.0 / dr.select(keep, value, F(1.0)) - 1.0 / dr.select(keep, ref, F(1.0))
                    value = dr.select(keep, 1.0 / (1.0 / dr.select(keep, iz, F(1.0)) + gap), value)
                iz_back = dr.select(value > 0, dr.minimum(value, iz), pushed)
            else:
                iz_back = pushed
            cos_num_back = smp.cos_num + (iz_back - iz) * point_len
            inv_back = dr.rsqrt(smp.across + cos_num_back * cos_num_back)
            cos_back = cos_num_back * inv_back
            known = solid & (front_iz > 0)
            if object_inf:
                join = dr.select(known, F(1.0), F(0.0))
            elif thickness_plane or inp.back is not None:  # per-pixel slabs join by the slope only (reduce_bitmask)
                join = F(0.0)
            else:
                steps_apart = dr.abs(iz - front_iz) / dr.maximum(prm["object_thickness"] * iz * front_iz, guard)
                join = dr.select(known, ramp(steps_apart), F(0.0))
            if surfaces:
                predicted = front_iz + 0.5 * (front_slope + iz_slope) * (t - front_t)
                along = dr.abs(iz - predicted) / dr.maximum(SURFACE_LIMIT * dr.maximum(iz, front_iz), guard)
                join = dr.select(known, dr.maximum(join, ramp(along)), F(0.0)) * surface
            back_c = mix(cos_back, dr.minimum(cos_back, front), join)
            reaches = back_c <= low + (1.0 - low) * (REACH_MARGIN / n_sec)  # (reduce_bitmask)
            # the footprint, to the midpoints to the neighbouring steps (never back over the pixel)
            below = dr.maximum(dr.minimum(dr.maximum(t - mid_before, 0.0), t - 1.0), 0.0)
            above = mid_after - t
            wide = smp.cosine
            if surfaces:  # the front over the footprint along its surface's slope (_scan.widened_front)
                for dt in (above, -below):
                    change = iz_slope * dt  # (the end moved in along the surface to keep 1/z within the limits)
                    room = dr.select(change < 0, (1.0 - WIDEN_LIMIT[0]) * iz, (WIDEN_LIMIT[1] - 1.0) * iz)
                    scale = dr.minimum(room / dr.maximum(dr.abs(change), guard), 1.0)
                    at = t + dt * scale
                    iz_at = iz + change * scale
                    cos_num_at = -ray_len + at * slope + iz_at * point_len
                    wide = dr.maximum(wide, cos_num_at * dr.rsqrt(at * at * across2 + cos_num_at * cos_num_at))
            lift = dr.maximum(lift, dr.select(reaches, weight * (dr.maximum(wide, low) - low), 0.0))
            def set_sectors(sectors):
                """The slab over its footprint, to the midpoints to the neighbouring steps, as sector
                bits. Only a slab that does not reach the tangent plane sets sectors; in a symbolic
                conditional Dr.Jit branches around this where no lane of a SIMD packet does (an open
                floor, a wall), and runs it masked where some do (docs/kernel.md, "Speed")."""
                top = mix(smp.cosine, dr.maximum(smp.cosine, front), join)
                if surfaces:
                    top = dr.maximum(top, wide)
                else:  # (no slopes: at constant depth, to first order, fading out toward the tangent plane)
                    rate = rate_of(t, smp.cos_num, smp.inv_dist)
                    fade = dr.clip((back_c - low) * (n_sec / REACH_RAMP) / dr.maximum(1.0 - low, guard), 0.0, 1.0)
                    top = top + fade * dr.maximum(rate * above, -rate * below)
                rate = rate_of(t, cos_num_back, inv_back)
                back = dr.minimum(back_c, cos_back + dr.minimum(rate * above, -rate * below))
                top = dr.maximum(top, low)
                back = dr.minimum(dr.maximum(back, low), top)
                top = back + weight * (top - back)
                first = U(dr.floor(measure(top) * n_sec + 0.5))
                last = dr.maximum(U(dr.floor(measure(back) * n_sec + 0.5)), first)
                one = tp.U64(1)
                return sectors | ((one << tp.U64(last)) - (one << tp.U64(first)))

            sectors = dr.if_stmt((sectors,), solid & ~reaches, set_sectors, lambda sectors: sectors)
            if surfaces:  # a blended read keeps the previous sample as the one the next may join
                keep = 1.0 - surface

                def kept(previous, current):
                    return mix(current, previous, keep)

                return (j + 1, lift, sectors, kept(front, smp.cosine), kept(front_iz, iz), kept(front_slope, iz_slope),
                        kept(front_t, t), mid_after)
            return j + 1, lift, sectors, smp.cosine, iz, front_slope, front_t, mid_after

        if surfaces:  # the pixel's own gradient, at its texel
            texel, _, _ = surface_at(base_u, base_v)
            start_slope = texel.y * du + texel.z * dv
        else:
            start_slope = F(0.0)
        # the midpoints between steps bound each slab's footprint; the one after step j is the one
        # before step j + 1
        state = (U(0), F(0.0), tp.U64(0), F(low), F(iz_pixel), F(start_slope), F(0.0), distance(F(-0.5)))
        _, lift, sectors, *_ = dr.while_loop(state, lambda j, *_: (j < prm["steps"]) & valid, step)
        return lift, sectors

    transfer = opts.transfer
    cubic = int(transfer) == 3  # band 3: five more monomials, of degree 5
    n_moments = 12 if cubic else 7
    bent = opts.bent_normals

    def moments_at(theta, c, s):
        """The antiderivatives of the transfer's seven monomials ``c^2 s, c s^2, s^3, c^3 s, c^2 s^2,
        c s^3, s^4`` at ``theta`` (``c, s`` its cosine and sine; torchocc._transfer._antiderivatives),
        and for band 3 of ``c^4 s, c^3 s^2, c^2 s^3, c s^4, s^5`` (each a polynomial in ``c`` or ``s``:
        ``-c^5/5``, ``s^3/3 - s^5/5``, ``c^5/5 - c^3/3``, ``s^5/5``, ``-c + 2 c^3/3 - c^5/5``)."""
        c2, s2 = c * c, s * s
        sin2 = 2.0 * s * c
        sin4 = 2.0 * sin2 * (c2 - s2)
        out = (-c2 * c * (1.0 / 3.0), s2 * s * (1.0 / 3.0), c2 * c * (1.0 / 3.0) - c, -0.25 * c2 * c2,
               0.125 * theta - sin4 * (1.0 / 32.0), 0.25 * s2 * s2, 0.375 * theta - 0.25 * sin2 + sin4 * (1.0 / 32.0))
        if not cubic:
            return out
        c3, s3 = c2 * c, s2 * s
        c5, s5 = c3 * c2, s3 * s2
        return out + (-0.2 * c5, s3 * (1.0 / 3.0) - 0.2 * s5, 0.2 * c5 - c3 * (1.0 / 3.0), 0.2 * s5,
                      -c + c3 * (2.0 / 3.0) - 0.2 * c5)

    def moments_of_angle(theta):
        s, c = dr.sincos(theta)
        return moments_at(theta, c, s)

    def moments_of_cosine(c):
        c = dr.clip(c, -1.0, 1.0)
        return moments_at(dr.acos(c), c, dr.sqrt(dr.maximum(1.0 - c * c, 0.0)))

    def between(hi, lo):  # the moments over [lo, hi]
        return tuple(a - b for a, b in zip(hi, lo))

    def sectors_above(horizons, gamma, n_len, open_sides, at_horizons):
        """The occluded measure of the sectors above the horizon and their bent-normal components
        (torchocc._scan.integrate_bitmask and _sectors_bent), and their transfer moments per side
        (``at_horizons``: each side's moments at its horizon)."""
        n_sec = F(prm["sector_count"])

        def half_sectors(half: int, c, lo, sectors, measure):
            edge = measure(c)
            cut = dr.minimum(U(dr.floor(edge * n_sec)), prm["sector_count"])
            one = tp.U64(1)
            below = sectors & ((one << tp.U64(cut)) - one)
            cut_inside = cut < prm["sector_count"]
            cut_occupied = cut_inside & (((sectors >> tp.U64(dr.minimum(cut, prm["sector_count"] - 1))) & one) > 0)
            straddle = dr.select(cut_occupied, edge - F(cut) / n_sec, 0.0)
            occluded = F(dr.popcnt(below)) / n_sec + straddle
            if not (bent or transfer):
                return occluded, None, None
            sign = 1.0 if half == 0 else -1.0
            g = _TABLE_GAMMAS - 1
            pos = dr.clip((sign * gamma) / math.pi + 0.5, 0.0, 1.0) * g
            i0 = dr.minimum(dr.floor(pos), g - 1.0)
            f = pos - i0
            row = dr.minimum(U(i0), g - 1) * (prm["sector_count"] + 1)

            def at_boundary(k):
                """Sector boundary ``k`` at this gamma: the bent-normal integrals from V to it (two
                components) and its angle from V, as ``.x, .y, .z`` (one packet read per table row)."""
                a = dr.gather(tp.F4, inp.boundaries, row + k)
                b = dr.gather(tp.F4, inp.boundaries, row + prm["sector_count"] + 1 + k)
                return a + (b - a) * f

            def run(rest, *acc):  # one run of consecutive occluded sectors [first, end)
                first = tp.U64(dr.tzcnt(rest))
                end = first + tp.U64(dr.tzcnt(~(rest >> first)))
                rest = rest & ~((one << end) - (one << first))
                b0, b1 = at_boundary(U(first)), at_boundary(U(end))
                new = []
                if bent:
                    new += [acc[0] + b1.x - b0.x, acc[1] + b1.y - b0.y]
                if transfer:
                    run_moments = between(moments_of_angle(b1.z), moments_of_angle(b0.z))
                    new += [a + m for a, m in zip(acc[len(new):], run_moments)]
                return (rest, *new)

            start = (tp.U64(below),) + (F(0.0),) * ((2 if bent else 0) + (n_moments if transfer else 0))
            _, *acc = dr.while_loop(start, lambda rest, *_: rest != tp.U64(0), run)
            k_cut = dr.minimum(cut, prm["sector_count"] - 1)
            b_cut = at_boundary(k_cut)
            directions = moments = None
            if bent:
                # the sector the horizon cuts, with the part of it above the horizon
                frac = dr.select(cut_inside, straddle * n_sec, 0.0)
                b_next = at_boundary(k_cut + 1)
                p0 = acc[0] + frac * (b_next.x - b_cut.x)
                p1 = acc[1] + frac * (b_next.y - b_cut.y)
                directions = (sign * p0, p1)
            if transfer:
                # ... and in the transfer: from its lower boundary to the horizon where it is occupied
                cut_moments = between(at_horizons[half], moments_of_angle(b_cut.z))
                moments = tuple(a + dr.select(cut_occupied, m, 0.0) for a, m in zip(acc[-n_moments:], cut_moments))
            return occluded, directions, moments

        parts = [half_sectors(half, *h) for half, h in enumerate(horizons)]
        total = [part[0] for part in parts]
        (_, low_pos, _, _), (_, low_neg, _, _) = horizons
        if opts.weighting == "cosine":
            open_pos, open_neg = open_sides
            extra = n_len * (open_pos * total[0] + open_neg * total[1])
        else:
            extra = 0.5 * ((1.0 - low_pos) * total[0] + (1.0 - low_neg) * total[1])
        bent_extra = (parts[0][1][0] + parts[1][1][0], parts[0][1][1] + parts[1][1][1]) if bent else None
        return extra, bent_extra, [part[2] for part in parts]

    def march_both(sides):
        """The horizon model's march over the steps of both sides of a slice in one loop (its
        distances are the same on both sides where the radius is finite, and the loop's bookkeeping
        is paid once): per side its horizon cosine, its low end, no sectors and its measure."""
        if opts.thickness > 0:
            keeps = [prm["thickness_log"] / dr.maximum(sd.reach, 1.0) for sd in sides]

            def step(j, h0, h1, p0, p1):
                out = []
                for sd, keep, horizon, prev_t in zip(sides, keeps, (h0, h1), (p0, p1)):
                    t = sd.distance(F(j))
                    smp = sd.sample(t)
                    inside = (smp.weight > 0) & smp.hit
                    candidate = sd.low + smp.weight * (smp.cosine - sd.low)
                    blend = 1.0 - dr.exp(keep * dr.maximum(t - prev_t, 0.0))
                    updated = dr.select(candidate > horizon, candidate, horizon + blend * (candidate - horizon))
                    out.append((dr.select(inside, dr.maximum(updated, sd.low), horizon), t))
                return j + 1, out[0][0], out[1][0], out[0][1], out[1][1]

            start = (U(0), F(sides[0].low), F(sides[1].low), F(0.0), F(0.0))
            _, h0, h1, _, _ = dr.while_loop(start, lambda j, *_: (j < prm["steps"]) & valid, step)
            horizons = (h0, h1)
        else:
            def step(j, b0, b1):
                best = []
                for sd, b in zip(sides, (b0, b1)):
                    smp = sd.sample(sd.distance(F(j)))
                    best.append(dr.maximum(b, smp.weight * (smp.cosine - sd.low)))
                return j + 1, best[0], best[1]

            _, b0, b1 = dr.while_loop((U(0), F(-math.inf), F(-math.inf)), lambda j, *_: (j < prm["steps"]) & valid, step)
            horizons = tuple(sd.low + dr.maximum(b, 0.0) for sd, b in zip(sides, (b0, b1)))
        return [(h, sd.low, None, sd.measure) for h, sd in zip(horizons, sides)]

    def slice_body(s, occluded, bt_x, bt_y, bt_z, bv, *acc):
        tx, ty, tz = tangent_of(s)
        # the image-plane direction spanning the slice with V, on screen (w_u, w_v) unit
        ratio = tz / vz
        d_x, d_y = tx - ratio * vx, ty - ratio * vy
        su, sv = fx * d_x, fy * d_y
        screen_len = dr.sqrt(su * su + sv * sv + tiny)
        w_u, w_v = su / screen_len, sv / screen_len
        x_g = ndv
        y_g = tx * nx + ty * ny + tz * nz
        n_len = dr.sqrt(x_g * x_g + y_g * y_g + tiny)
        gamma = dr.atan2(y_g, dr.select((dr.abs(x_g) + dr.abs(y_g)) > 0, x_g, F(1.0)))
        sin_g, cos_g = y_g / n_len, x_g / n_len
        e_u, e_v = w_u / fx, w_v / fy
        along = (e_u * rx + e_v * ry) / ray_len
        across2 = (e_u * e_u + e_v * e_v + (e_u * ry - e_v * rx) ** 2) / (ray_len * ray_len)
        if finite:
            d_len = dr.sqrt(d_x * d_x + d_y * d_y + tiny)
            reach_both = dr.minimum(prm["radius"] * (screen_len / (d_len * zp)), prm["max_radius_px"])

        def one_side(side_index: int, side: float):
            """March one side of the slice with the bitmask model: its horizon cosine, its low end, its
            sectors and its cumulative measure; the horizon model's side before its march (the two
            sides march in one loop, march_both)."""
            du, dv = side * w_u, side * w_v
            if finite:
                reach = reach_both
            else:  # to the last texel centres along the side's direction
                bu = dr.select(du > 0, (wf - 1.0 - xf) / dr.maximum(du, tiny), xf / dr.maximum(-du, tiny))
                bv_ = dr.select(dv > 0, (hf - 1.0 - yf) / dr.maximum(dv, tiny), yf / dr.maximum(-dv, tiny))
                reach = dr.minimum(bu, bv_)
            slope = -side * along
            low = -side * sin_g
            measure = _Measure(dr, F, low, side_index, gamma, sin_g, cos_g, opts.weighting, tiny)

            def distance(jf):
                """Screen distance of (fractional) step ``jf`` (torchocc._scan.sample_distance)."""
                if opts.all_steps:
                    return jf + 1.0
                frac = dr.maximum((jf + step_noise) * prm["inv_steps"], 0.0)
                if opts.step_power != 1.0:
                    frac = _power(dr, frac, opts.step_power, prm["step_power"])
                return dr.maximum(frac * reach, 1.0)

            def sample(t):
                """The read at distance ``t`` and its horizon cosine (torchocc._scan.sample_cosines)."""
                su_, sv_ = base_u + t * du, base_v + t * dv
                if extend:  # beyond the border: read at the border, continue its surface (_scan.onto_image)
                    cu, cv = dr.clip(su_, 1.0, wf), dr.clip(sv_, 1.0, hf)
                    if nearest:
                        off_u, off_v = dr.round(su_) - dr.round(cu), dr.round(sv_) - dr.round(cv)
                    else:
                        off_u, off_v = su_ - cu, sv_ - cv
                    su_, sv_ = cu, cv
                quad = None
                if plane:  # the nearest texel's 1/z continued by its gradient (one packet gather)
                    texel, o_u, o_v = surface_at(su_, sv_, on_image=extend)
                    quad = (texel,)
                    on = texel.x + texel.y * o_u + texel.z * o_v
                    value = dr.select(texel.x > 0, dr.maximum(on, 0.0), F(0.0))
                elif inp.tex is None:  # 1/z from the surface texels, which surface_fit reads too
                    quad = quad_texels(su_, sv_)
                    (t00, t01, t10, t11), au, av = quad[0], quad[1], quad[2]
                    t00, t01, t10, t11 = (dr.select(c.x > 0, c.x, far_below) for c in (t00, t01, t10, t11))
                    value = lerp2(t00, t01, t10, t11, au, av)
                else:
                    value = read(inp.tex, su_, sv_, nearest)
                iz = inverse_depth(value)
                border_iz = iz
                if extend:
                    if plane:  # the read texel's own gradient
                        ext = iz + quad[0].y * off_u + quad[0].z * off_v
                    elif surfaces:  # the surface texture's gradient at the border (as surface_fit weighs it)
                        if quad is None:
                            quad = quad_texels(su_, sv_)
                        texels, au, av = quad
                        g_u = lerp2(*(c.y for c in texels), au, av)
                        g_v = lerp2(*(c.z for c in texels), au, av)
                        ext = iz + g_u * off_u + g_v * off_v
                    else:  # the border texels' outward slopes along the border, per axis the read left
                        # by (_scan.continue_beyond), read only where a lane of the packet is beyond that side
                        row_base = bi * (2 * size.h + 2 * size.w)

                        def slope_at(start, at, count, count_f):
                            at = dr.clip(at, 0.0, count_f - 1.0)
                            if nearest:
                                return dr.gather(F, inp.border, start + U(dr.round(at)))
                            i0 = dr.minimum(dr.floor(at), dr.maximum(count_f - 2.0, 0.0))
                            a = at - i0
                            i = U(i0)
                            return ((1.0 - a) * dr.gather(F, inp.border, start + i)
                                    + a * dr.gather(F, inp.border, start + dr.minimum(i + 1, count - 1)))

                        def along_u(e):
                            start = row_base + dr.select(off_u < 0.0, U(0), size.h)
                            return e + slope_at(start, sv_ - 1.0, size.h, hf) * dr.abs(off_u)

                        def along_v(e):
                            start = row_base + 2 * size.h + dr.select(off_v < 0.0, U(0), size.w)
                            return e + slope_at(start, su_ - 1.0, size.w, wf) * dr.abs(off_v)

                        ext = dr.if_stmt((iz,), off_u != 0.0, along_u, lambda e: e)
                        ext = dr.if_stmt((ext,), off_v != 0.0, along_v, lambda e: e)
                    iz = dr.select((iz > 0) & (ext > 0), ext, 0.0)
                hit = iz > 0
                if nearest:
                    o_x = (dr.round(dr.clip(su_, 0.0, size.twf - 1.0)) - base_u) / fx
                    o_y = (dr.round(dr.clip(sv_, 0.0, size.thf - 1.0)) - base_v) / fy
                    if extend:
                        o_x, o_y = o_x + off_u / fx, o_y + off_v / fy
                    cos_num = iz * point_len - ray_len - (o_x * rx + o_y * ry) / ray_len
                    across = (o_x * o_x + o_y * o_y + (o_x * ry - o_y * rx) ** 2) / (ray_len * ray_len)
                else:
                    cos_num = -ray_len + t * slope + iz * point_len
                    across = t * t * across2
                dist2 = across + cos_num * cos_num
                inv_dist = dr.rsqrt(dist2)
                return _Sample(su_, sv_, value, iz, hit, cos_num, across, inv_dist, cos_num * inv_dist,
                               falloff_weight(dist2 * inv_dist, iz, hit), quad, border_iz,
                               ((off_u != 0.0) | (off_v != 0.0)) if extend else None)

            if opts.occlusion == "horizon":  # marched with the other side (march_both)
                return _Side(distance, sample, reach, low, measure)
            lift, sectors = march_bitmask(distance, sample, measure, low, slope, across2, du, dv)
            return low + lift, low, sectors, measure

        horizons = [one_side(0, 1.0), one_side(1, -1.0)]
        if opts.occlusion == "horizon":
            horizons = march_both(horizons)

        (c_pos, low_pos, _, _), (c_neg, low_neg, _, _) = horizons
        # the unoccluded sides, arc(gamma ± pi/2) (torchocc._scan._open_sides)
        open_pos = 0.25 * (2.0 * cos_g + (2.0 * gamma + pi) * sin_g)
        open_neg = 0.25 * (2.0 * cos_g + (2.0 * gamma - pi) * sin_g)
        extra = bent_extra = None
        below_moments = [None, None]
        at_horizons = [moments_of_cosine(h[0]) for h in horizons] if transfer else None
        if opts.occlusion == "bitmask":
            extra, bent_extra, below_moments = sectors_above(horizons, gamma, n_len, (open_pos, open_neg), at_horizons)
        raised_pos, raised_neg = c_pos > low_pos, c_neg > low_neg
        h_pos = dr.acos(dr.clip(c_pos, -1 + acos_eps, 1 - acos_eps))
        h_neg = -dr.acos(dr.clip(c_neg, -1 + acos_eps, 1 - acos_eps))
        if opts.weighting == "cosine":

            def arc(hh):
                return 0.25 * (-dr.cos(2.0 * hh - gamma) + cos_g + 2.0 * hh * sin_g)

            occ = n_len * (dr.select(raised_pos, open_pos - arc(h_pos), 0.0) + dr.select(raised_neg, open_neg - arc(h_neg), 0.0))
        else:
            occ = 0.5 * (dr.select(raised_pos, c_pos - low_pos, 0.0) + dr.select(raised_neg, c_neg - low_neg, 0.0))
        if extra is not None:
            occ = occ + extra
        if bent:
            h0, h1, g = h_neg, h_pos, gamma
            t0 = (6 * dr.sin(h0 - g) - dr.sin(3 * h0 - g) + 6 * dr.sin(h1 - g) - dr.sin(3 * h1 - g)
                  + 16 * dr.sin(g) - 3 * (dr.sin(h0 + g) + dr.sin(h1 + g))) / 12
            t1 = (-dr.cos(3 * h0 - g) - dr.cos(3 * h1 - g) + 8 * dr.cos(g) - 3 * (dr.cos(h0 + g) + dr.cos(h1 + g))) / 12
            if bent_extra is not None:
                t0, t1 = t0 - bent_extra[0], t1 - bent_extra[1]
            bt_x, bt_y, bt_z = bt_x + n_len * t0 * tx, bt_y + n_len * t0 * ty, bt_z + n_len * t0 * tz
            bv = bv + n_len * t1
        if transfer:
            acc = blocked_transfer(acc, horizons, at_horizons, below_moments, (raised_pos, raised_neg), (tx, ty, tz), y_g,
                                   gamma, cos_g)
        if out.horizon is not None:
            for half, (c, lo, sec, measure) in enumerate(horizons):
                at = (bi * prm["slices"] + s) * size.hw + p
                dr.scatter(out.horizon[half], dr.select(c > lo, measure(c), 1.0), at, active)
                if out.sectors is not None:
                    dr.scatter(out.sectors[half], sec, at, active)
        return (s + 1, occluded + occ, bt_x, bt_y, bt_z, bv, *acc)

    def blocked_transfer(acc, horizons, at_horizons, below_moments, raised, t, y_g, gamma, cos_g):
        """Add one slice's blocked directions to the transfer's sums (torchocc._transfer.transfer_rows,
        regrouped so that V enters once per pixel): per half, its moments from the horizon to the
        tangent plane and over the occupied sectors below the horizon, weighted by
        ``n.w = a cos + b sin``, as ``A = sum w_c``, ``L = sum w_s t``, ``Qcc = sum w_cc``,
        ``C = sum w_cs t`` and the six entries of ``S = sum w_ss t t^T``."""
        w = []
        for half, side in ((0, 1.0), (1, -1.0)):
            low = horizons[half][1]
            # the tangent plane: theta_max = pi/2 + side gamma, whose cosine is the side's low end
            top = moments_at(0.5 * pi + side * gamma, low, cos_g)
            m = tuple(dr.select(raised[half], value, 0.0) for value in between(top, at_horizons[half]))
            if below_moments[half] is not None:
                m = tuple(a + b for a, b in zip(m, below_moments[half]))
            a, b = ndv, side * y_g
            w.append((a * m[0] + b * m[1], a * m[1] + b * m[2], a * m[3] + b * m[4], a * m[4] + b * m[5],
                      a * m[5] + b * m[6])
                     + ((a * m[7] + b * m[8], a * m[8] + b * m[9], a * m[9] + b * m[10], a * m[10] + b * m[11])
                        if cubic else ()))
        (c_p, s_p, cc_p, cs_p, ss_p, *cubic_p), (c_n, s_n, cc_n, cs_n, ss_n, *cubic_n) = w
        lin_t, cross_t, ss = s_p - s_n, cs_p - cs_n, ss_p + ss_n
        a_sum, l_x, l_y, l_z, qcc, c_x, c_y, c_z, *rest = acc
        s6, rest = rest[:6], rest[6:]
        tt = (t[0] * t[0], t[1] * t[1], t[2] * t[2], t[0] * t[1], t[0] * t[2], t[1] * t[2])
        new = (a_sum + c_p + c_n, l_x + lin_t * t[0], l_y + lin_t * t[1], l_z + lin_t * t[2], qcc + cc_p + cc_n,
               c_x + cross_t * t[0], c_y + cross_t * t[1], c_z + cross_t * t[2],
               *(entry + ss * value for entry, value in zip(s6, tt)))
        if not cubic:
            return new
        # band 3: per half w_vvv, w_vvt, w_vtt, w_ttt (the terms of (c v + s t)^3 with t^0..t^3); the
        # other half's t is -t, so the odd ones enter as differences
        (vvv_p, vvt_p, vtt_p, ttt_p), (vvv_n, vvt_n, vtt_n, ttt_n) = cubic_p, cubic_n
        one_t, two_t, three_t = vvt_p - vvt_n, vtt_p + vtt_n, ttt_p - ttt_n
        a3, b3, c6, d10 = rest[0], rest[1:4], rest[4:10], rest[10:20]
        ttt = tuple(t[i] * t[j] * t[k] for i, j, k in _CUBE)
        return new + (a3 + vvv_p + vvv_n, *(x + one_t * t[i] for i, x in enumerate(b3)),
                      *(x + two_t * value for x, value in zip(c6, tt)),
                      *(x + three_t * value for x, value in zip(d10, ttt)))

    start = (U(0), F(0.0), F(0.0), F(0.0), F(0.0), F(0.0)) + ((F(0.0),) * (34 if cubic else 14) if transfer else ())
    _, occluded, bt_x, bt_y, bt_z, bv, *acc = dr.while_loop(start, lambda s, *_: s < prm["slices"], slice_body)
    visibility = 1.0 - occluded * prm["inv_slices"]
    if opts.clamp:
        visibility = dr.clip(visibility, 0.0, 1.0)
    dr.scatter(out.visibility, dr.select(valid, visibility, 1.0), idx, active)
    if out.bent is not None:
        gx, gy, gz = bt_x + bv * vx, bt_y + bv * vy, bt_z + bv * vz
        length2 = gx * gx + gy * gy + gz * gz
        inv = dr.rsqrt(length2 + tiny)
        keep = (length2 > tiny) & valid
        for c, (comp, fallback) in enumerate(((gx, nx), (gy, ny), (gz, nz))):
            dr.scatter(out.bent[c], dr.select(keep, comp * inv, fallback), idx, active)
    if out.transfer is not None:
        # T = A_l Y(n) (the open hemisphere, closed form) - pi / S * Y(blocked sums), with
        # Y_i(w) = g_i . w + w^T Q_i w applied to the sums' linear and quadratic parts
        a_sum, l_x, l_y, l_z, qcc, c_x, c_y, c_z, s_xx, s_yy, s_zz, s_xy, s_xz, s_yz = acc[:14]
        v = (vx, vy, vz)
        linear = (a_sum * vx + l_x, a_sum * vy + l_y, a_sum * vz + l_z)
        cross = (c_x, c_y, c_z)
        s_of = {(0, 0): s_xx, (1, 1): s_yy, (2, 2): s_zz, (0, 1): s_xy, (0, 2): s_xz, (1, 2): s_yz}

        def quad(i, j):
            return qcc * v[i] * v[j] + v[i] * cross[j] + cross[i] * v[j] + s_of[(min(i, j), max(i, j))]

        normal = (nx, ny, nz)
        g_sh, q_sh = (x.tolist() for x in linear_quadratic(dtype=torch.float64))
        scale = pi * prm["inv_slices"]
        for i in range(COEFFICIENTS):  # bands 0..2
            lobe = F(0.0)
            blocked = F(0.0)
            for r in range(3):
                if g_sh[i][r] != 0.0:
                    lobe = lobe + g_sh[i][r] * normal[r]
                    blocked = blocked + g_sh[i][r] * linear[r]
                for col in range(r, 3):
                    weight = q_sh[i][r][col] * (1.0 if col == r else 2.0)  # Q symmetric: each pair once
                    if weight != 0.0:
                        lobe = lobe + weight * normal[r] * normal[col]
                        blocked = blocked + weight * quad(r, col)
            value = COSINE_BANDS[band_of(i)] * lobe - scale * blocked
            dr.scatter(out.transfer[i], dr.select(valid, value, 0.0), idx, active)
        if cubic:
            # band 3 (its cosine band is 0: only the blocked part): the sums of w_i w_j w_k over the
            # blocked directions, (c v + s t)^3 expanded, A v v v + 3 sym(B v v) + 3 sym(C v) + D
            a3, b3, c6, d10 = acc[14], acc[15:18], acc[18:24], acc[24:34]
            c_of = dict(zip(((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)), c6))
            d_of = dict(zip(_CUBE, d10))

            def cube(i, j, k):
                return (a3 * v[i] * v[j] * v[k] + b3[i] * v[j] * v[k] + b3[j] * v[i] * v[k] + b3[k] * v[i] * v[j]
                        + c_of[(min(i, j), max(i, j))] * v[k] + c_of[(min(i, k), max(i, k))] * v[j]
                        + c_of[(min(j, k), max(j, k))] * v[i] + d_of[(i, j, k)])

            for i, form in enumerate(cubic_forms()):
                blocked = F(0.0)
                for (r, c, u), factor in form.items():
                    blocked = blocked + factor * cube(r, c, u)
                dr.scatter(out.transfer[9 + i], dr.select(valid, -scale * blocked, 0.0), idx, active)


# the ten index triples i <= j <= k of a symmetric 3-tensor (band 3's sums)
_CUBE = tuple((i, j, k) for i in range(3) for j in range(i, 3) for k in range(j, 3))


class _Side(NamedTuple):
    """One side of a slice before its march: the step distance and the read at a distance."""

    distance: object
    sample: object
    reach: object
    low: object
    measure: object


class _Sample(NamedTuple):
    """One step's read on one side (torchocc._scan.Samples, per lane)."""

    u: object  # framed texel coordinates of the read
    v: object
    value: object  # the texture's value there
    iz: object
    hit: object
    cos_num: object
    across: object
    inv_dist: object
    cosine: object
    weight: object
    quad: object  # the surface texels the read gathered (quad_texels), or None
    border_iz: object  # iz as read (at the border where the sample lies beyond it; off_screen="extend")
    beyond: object  # the sample lies beyond the border (off_screen="extend"), or None


class SelectMinMax:
    """Dr.Jit, with ``maximum``, ``minimum`` and ``clip`` of floats as a comparison and a select.
    ``dr.maximum`` lowers to LLVM's IEEE 754-2019 maximum, which orders signed zeros and propagates
    NaN, several instructions each on AVX2; the march takes about ten per sample, and the select
    form made the 1080p scans 3-4% faster (docs/kernel.md, "Speed"). The two differ only for a
    NaN (the select returns the other operand) and for the sign of a zero result."""

    def __init__(self, dr):
        self._dr = dr

    def __getattr__(self, name):
        return getattr(self._dr, name)

    def _selects(self, a, b) -> bool:
        """Whether ``a`` and ``b`` are floats with at least one a Dr.Jit array (integers keep their
        single min/max instruction; two Python floats need no select)."""
        dr = self._dr
        return dr.is_float_v(a) and dr.is_float_v(b) and not (isinstance(a, float) and isinstance(b, float))

    def maximum(self, a, b):
        return self._dr.select(a > b, a, b) if self._selects(a, b) else self._dr.maximum(a, b)

    def minimum(self, a, b):
        return self._dr.select(a < b, a, b) if self._selects(a, b) else self._dr.minimum(a, b)

    def clip(self, x, lo, hi):
        return self.minimum(self.maximum(x, lo), hi)


def _power(dr, x, exponent: float, opaque_exponent):
    """``x ** exponent`` for ``x >= 0``: by multiplications and at most one square root where the
    exponent is a multiple of 1/2 (the presets' 1.5: ``x * sqrt(x)``), else ``dr.power`` with the
    exponent as a kernel parameter. A general power is an exponential of a logarithm, two polynomial
    evaluations per call, and the march takes one or two per sample (docs/kernel.md, "Speed")."""
    twice = 2.0 * exponent
    if twice != round(twice) or exponent > 16:
        return dr.power(x, opaque_exponent)
    whole, result, square = int(exponent), None, x
    while whole:  # square and multiply
        if whole & 1:
            result = square if result is None else result * square
        whole >>= 1
        if whole:
            square = square * square
    if twice % 2:
        result = dr.sqrt(x) if result is None else result * dr.sqrt(x)
    return result


class _Measure:
    """The cumulative measure ``u(c)`` of one side (torchocc._scan.side_measure), its per-pixel
    factors computed once."""

    def __init__(self, dr, F, low, half: int, gamma, sin_g, cos_g, weighting: str, tiny: float):
        self.dr, self.uniform = dr, weighting == "uniform"
        if self.uniform:
            self.scale = 1.0 / dr.maximum(1.0 - low, tiny)
            return
        side = 1.0 if half == 0 else -1.0
        inv_edge = 1.0 / dr.maximum(0.25 * (2.0 * cos_g + side * (2.0 * side * gamma + math.pi) * sin_g), tiny)
        self.sin2_factor, self.arc_factor = 0.5 * cos_g * inv_edge, 0.5 * side * sin_g * inv_edge

    def __call__(self, c):
        dr = self.dr
        if self.uniform:
            return dr.clip((1.0 - c) * self.scale, 0.0, 1.0)
        sin2 = dr.maximum(1.0 - c * c, 0.0)
        arc = dr.acos(dr.clip(c, -1.0, 1.0)) - c * dr.sqrt(sin2)
        return dr.clip(self.sin2_factor * sin2 + self.arc_factor * arc, 0.0, 1.0)

