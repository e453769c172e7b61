"""Deferred shading with occlusion: image-based lighting of a G-buffer (docs/shading.md).

:class:`EnvironmentLight` is a world-space lat-long radiance map (read from an HDR EXR or one of
the procedural lights) with its SH projection (bands 0..2, :mod:`torchocc.sh`) and a
roughness-prefiltered specular map. :class:`DeferredShading` turns a G-buffer, the occlusion
outputs and a light into linear HDR radiance ``(B,3,H,W)`` with its diffuse and specular parts:

* diffuse ``albedo (1 - metalness) / pi * E``, the irradiance ``E`` by ``diffuse`` mode:
  ``"none"`` the light's SH irradiance at the normal, ``"ao"`` times the visibility,
  ``"multibounce"`` times the multi-bounce fit of the visibility and albedo, ``"bent_normal"`` the
  SH irradiance at the bent normal times the visibility, ``"sh_transfer"`` the dot product of the
  pixel's SH transfer vector (``gtao(..., transfer="sh2")``) with the light's SH;
* specular: the prefiltered radiance along the mirror direction at the pixel's roughness times
  the split-sum ``F0 A + B`` (``env_brdf``), times the specular occlusion of ``specular`` mode
  (``"none"``, or a GTSO method computed from the occlusion outputs).

World frame: the scenes' (y up). Lat-long map, row ``i`` of ``H``, column ``j`` of ``W``: polar
angle from +y ``theta = pi (i + 1/2) / H``, azimuth ``phi = 2 pi (j + 1/2) / W - pi``, direction
``(sin theta sin phi, cos theta, -sin theta cos phi)``: the map's centre column looks along -z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Optional, Union

import torch
import torch.nn as nn

from . import sh as _sh
from ._checks import InputError, check_tensor, compute_dtype
from ._kernel import use_kernel
from .camera import channel_norm, valid_depth, view_vectors
from .ggx import alpha_from_roughness, ggx_d, orthonormal_basis
from .options import LIGHTS, METHODS, SHADING_DIFFUSE, TRANSFER_ORDER

__all__ = ["EnvironmentLight", "DeferredShading", "ShadingResult", "PROCEDURAL_LIGHTS", "DIFFUSE_MODES",
           "SPECULAR_MODES", "latlong_directions", "directions_to_latlong"]

PROCEDURAL_LIGHTS = LIGHTS
DIFFUSE_MODES = SHADING_DIFFUSE
SPECULAR_MODES = ("none",) + METHODS  # or a GTSO method
DIELECTRIC_F0 = 0.04  # the common default reflectance of non-metals (Karis 2013; Lagarde and de Rousiers 2014)


# ------------------------------------------------------------------------------------- lat-long
def latlong_directions(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """``(H, W, 3)`` world directions of the lat-long texel centres (the module's convention)."""
    theta = (torch.arange(height, device=device, dtype=torch.float64) + 0.5) * (math.pi / height)
    phi = (torch.arange(width, device=device, dtype=torch.float64) + 0.5) * (2.0 * math.pi / width) - math.pi
    st, ct = torch.sin(theta)[:, None], torch.cos(theta)[:, None]
    d = torch.stack([st * torch.sin(phi)[None], ct.expand(height, width), -st * torch.cos(phi)[None]], dim=-1)
    return d.to(dtype)


def directions_to_latlong(d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Continuous texel coordinates ``(x, y)`` in [0,1) x [0,1] of unit directions ``(..., 3)``."""
    x = (torch.atan2(d[..., 0], -d[..., 2]) + math.pi) / (2.0 * math.pi)
    y = torch.acos(d[..., 1].clamp(-1.0, 1.0)) / math.pi
    return x, y


def _texel_solid_angles(height: int, width: int, device, dtype) -> torch.Tensor:
    """``(H, 1)``: each texel's exact solid angle (its band of polar angle over ``W`` columns)."""
    edges = torch.arange(height + 1, device=device, dtype=torch.float64) * (math.pi / height)
    band = torch.cos(edges[:-1]) - torch.cos(edges[1:])
    return (band * (2.0 * math.pi / width)).to(dtype)[:, None]


def _bilinear(image: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """``(..., C)``: bilinear read of a lat-long ``image (C, H, W)`` along directions ``(..., 3)``,
    wrapping in azimuth and clamped at the poles (differentiable in the image)."""
    c, h, w = image.shape
    x, y = directions_to_latlong(d)
    size = torch.tensor([h, w], device=d.device)
    return _bilinear_at(image.reshape(c, -1).T, size, torch.zeros((), dtype=torch.long, device=d.device), x, y)


def _bilinear_at(flat: torch.Tensor, size: torch.Tensor, offset: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``(..., C)``: the bilinear read of :func:`_bilinear` at lat-long coordinates ``(x, y)``
    (:func:`directions_to_latlong`) of lat-long images stored one after another in ``flat (N, C)``,
    each element read in the image of its own ``size`` ``(..., 2)`` (H, W) at ``offset`` ``(...)``
    into ``flat`` (one image: a ``(2,)`` size and a zero offset)."""
    h, w = size[..., 0], size[..., 1]
    hf, wf = h.to(x.dtype), w.to(x.dtype)
    fx = x * wf - 0.5
    fy = torch.minimum(torch.maximum(y * hf - 0.5, torch.zeros_like(y)), hf - 1.0)
    x0, y0 = torch.floor(fx), torch.minimum(torch.floor(fy), torch.clamp_min(hf - 2.0, 0.0))
    ax, ay = (fx - x0)[..., None], (fy - y0)[..., None]
    x0, y0 = x0.long(), y0.long()
    x1, y1 = x0 + 1, torch.minimum(y0 + 1, h - 1)
    x0, x1 = x0 % w, x1 % w

    def at(yy, xx):
        return flat[offset + yy * w + xx]

    return ((1 - ay) * ((1 - ax) * at(y0, x0) + ax * at(y0, x1)) + ay * ((1 - ax) * at(y1, x0) + ax * at(y1, x1)))


def _downsample2(image: torch.Tensor) -> torch.Tensor:
    """A lat-long image at half resolution, each texel the solid-angle-weighted mean of its four."""
    c, h, w = image.shape
    if h < 2 or w < 2:
        return image
    omega = _texel_solid_angles(h, w, image.device, image.dtype)
    weighted = (image * omega).reshape(c, h // 2, 2, w // 2, 2).sum((2, 4))
    total = omega.reshape(h // 2, 2).sum(1)[:, None] * 2.0
    return weighted / total


# ------------------------------------------------------------------------------------- the light
def _lobe(d: torch.Tensor, axis, power: float) -> torch.Tensor:
    a = torch.tensor(axis, dtype=torch.float64, device=d.device)
    a = (a / a.norm()).to(d.dtype)
    return (d @ a).clamp_min(0.0) ** power


def _sky(d: torch.Tensor) -> torch.Tensor:
    # the CIE standard overcast sky (Moon and Spencer 1942): L = L_z (1 + 2 cos theta) / 3, three
    # times brighter at the zenith than at the horizon; L_z = 3 (a slightly blue tint), a dark
    # ground (0.2) below the horizon
    y = d[..., 1:2]
    zenith = torch.tensor([2.8, 3.0, 3.3], dtype=d.dtype, device=d.device)
    ground = torch.tensor([0.2, 0.19, 0.18], dtype=d.dtype, device=d.device)
    sky = zenith * (1.0 + 2.0 * y.clamp_min(0.0)) / 3.0
    return torch.where(y >= 0, sky, ground.expand_as(sky))


def _procedural(name: str, height: int, width: int, dtype) -> torch.Tensor:
    d = latlong_directions(height, width, dtype=torch.float64)
    if name == "white":
        out = torch.ones(height, width, 3, dtype=torch.float64)
    elif name == "sky":
        out = _sky(d)
    elif name == "sky_sun":
        # the sky plus a soft sun: a cosine lobe of power 8 at 35 degrees elevation, 12 times the
        # sky's horizon radiance at its centre
        sun = (math.cos(math.radians(35.0)) * math.sin(math.radians(40.0)), math.sin(math.radians(35.0)),
               -math.cos(math.radians(35.0)) * math.cos(math.radians(40.0)))
        out = _sky(d) + 12.0 * _lobe(d, sun, 8.0)[..., None] * torch.tensor([1.0, 0.92, 0.8], dtype=torch.float64)
    elif name == "studio":
        # a key light (lobe of power 32) above one side, a dimmer, wider fill (power 8) on the other,
        # a faint ambient
        key = 20.0 * _lobe(d, (0.6, 0.75, -0.3), 32.0)[..., None] * torch.tensor([1.0, 0.95, 0.9], dtype=torch.float64)
        fill = 3.0 * _lobe(d, (-0.7, 0.35, -0.5), 8.0)[..., None] * torch.tensor([0.8, 0.9, 1.0], dtype=torch.float64)
        out = 0.08 + key + fill
    else:
        raise InputError(f"EnvironmentLight: unknown procedural light {name!r}; expected one of {', '.join(PROCEDURAL_LIGHTS)}")
    return out.permute(2, 0, 1).to(dtype).contiguous()


class EnvironmentLight:
    """Distant lighting as a world-space lat-long radiance map ``(3, H, W)`` (the module's
    convention, module docstring), linear HDR.

    Derived once per light and cached (recomputed while ``radiance`` requires grad, so that
    gradients flow to it): :meth:`sh` the projection on bands 0..2, ``(9, 3)``, and
    :meth:`prefiltered` the specular maps at ``levels`` roughnesses ``0, 1/(L-1), .., 1``, each the
    radiance convolved with the GGX lobe around the mirror direction (normal = view = reflection,
    Karis 2013's split-sum assumption), by filtered importance sampling (Křivánek and Colbert
    2008): ``samples`` GGX directions per texel read from the mip level whose texel covers the
    sample's solid angle; each level's map has a texel per half lobe width, at most
    ``prefilter_size``.
    """

    def __init__(self, radiance: torch.Tensor, *, name: str = "custom", levels: int = 9,
                 prefilter_size: tuple[int, int] = (128, 256), samples: int = 128) -> None:
        check_tensor(radiance, "EnvironmentLight.radiance")
        if radiance.dim() != 3 or radiance.shape[0] != 3 or radiance.shape[1] < 2 or radiance.shape[2] < 2:
            raise InputError(f"EnvironmentLight.radiance: expected a (3, H, W) lat-long image, got {tuple(radiance.shape)}")
        if not bool(torch.isfinite(radiance).all()) or bool((radiance < 0).any()):
            bad = int((~torch.isfinite(radiance) | (radiance < 0)).sum())
            raise InputError(f"EnvironmentLight.radiance: {bad} values are negative or not finite; radiance is >= 0")
        if levels < 2:
            raise InputError(f"EnvironmentLight: levels = {levels}: expected >= 2")
        self.radiance = radiance
        self.name = name
        self.levels = int(levels)
        self.prefilter_size = (int(prefilter_size[0]), int(prefilter_size[1]))
        self.samples = int(samples)
        self._cache: dict = {}

    @classmethod
    def procedural(cls, name: str, height: int = 128, width: int = 256, dtype=torch.float32, **kwargs) -> "EnvironmentLight":
        """One of :data:`PROCEDURAL_LIGHTS`: ``"white"`` (uniform radiance 1), ``"sky"`` (brighter
        toward the zenith: the CIE overcast sky over a dark ground), ``"sky_sun"`` (the sky and a soft sun), ``"studio"`` (a key
        and a fill light over a faint ambient)."""
        return cls(_procedural(name, height, width, dtype), name=name, **kwargs)

    @classmethod
    def from_exr(cls, path: Union[str, Path], **kwargs) -> "EnvironmentLight":
        """A lat-long HDR image (channels ``R, G, B``, or a layer's ``*.R/G/B``) in the module's convention."""
        from .io import read_exr

        channels, _ = read_exr(path)
        for prefix in ("", *sorted({k.rsplit(".", 1)[0] + "." for k in channels if "." in k})):
            names = [prefix + c for c in "RGB"]
            if all(n in channels for n in names):
                import numpy as np

                rgb = np.stack([channels[n] for n in names]).astype("float32")
                return cls(torch.from_numpy(rgb), name=Path(path).stem, **kwargs)
        raise InputError(f"{path}: an environment light needs R, G, B channels; the file has {', '.join(sorted(channels))}")

    @staticmethod
    def names() -> tuple:
        """The procedural lights' names."""
        return PROCEDURAL_LIGHTS

    def to(self, device=None, dtype=None) -> "EnvironmentLight":
        """This light on ``device`` in ``dtype`` (itself, with its caches, where nothing changes)."""
        if (device is None or self.radiance.device == torch.device(device)) and (dtype is None or self.radiance.dtype == dtype):
            return self
        return EnvironmentLight(self.radiance.to(device=device, dtype=dtype), name=self.name, levels=self.levels,
                                prefilter_size=self.prefilter_size, samples=self.samples)

    def _cached(self, key, build):
        if self.radiance.requires_grad and torch.is_grad_enabled():
            return build()
        stamp = (key, self.radiance._version)
        if stamp not in self._cache:
            self._cache = {k: v for k, v in self._cache.items() if k[1] == self.radiance._version}
            self._cache[stamp] = build()
        return self._cache[stamp]

    def radiance_at(self, d: torch.Tensor) -> torch.Tensor:
        """``(..., 3)``: the radiance arriving from world directions ``d (..., 3)`` (bilinear)."""
        return _bilinear(self.radiance.to(d.dtype), d)

    def sh(self, order: int = 2) -> torch.Tensor:
        """``(9, 3)`` (``order`` 3: ``(16, 3)``): ``L_i = ∫ L(w) Y_i(w) dw`` over the texels (exact solid angles)."""
        def build():
            _, h, w = self.radiance.shape
            d = latlong_directions(h, w, self.radiance.device, self.radiance.dtype)
            weight = _texel_solid_angles(h, w, self.radiance.device, self.radiance.dtype)  # (H,1)
            y = _sh.basis(d, order) * weight[..., None]  # (H,W,9|16)
            return torch.einsum("hwi,chw->ic", y, self.radiance)
        return self._cached("sh" if order == 2 else f"sh{order}", build)

    def irradiance(self, normal: torch.Tensor) -> torch.Tensor:
        """``(..., 3)``: the unoccluded irradiance of the light's SH at world normals ``(..., 3)``."""
        return _sh.irradiance(self.sh().to(normal.dtype), normal)

    def prefiltered(self) -> list:
        """The specular maps: level 0 the radiance itself (a mirror), level ``k`` ``(3, h, w)`` the
        radiance convolved with the GGX lobe of roughness ``k / (levels - 1)``."""
        return self._cached("prefiltered", self._prefilter)

    def _prefilter(self) -> list:
        src = self.radiance
        mips = [src]
        while mips[-1].shape[1] >= 4 and mips[-1].shape[2] >= 4:
            mips.append(_downsample2(mips[-1]))
        u = _hammersley(self.samples, src.device, src.dtype)  # (K,2)
        out = [src]
        for k in range(1, self.levels):
            alpha = alpha_from_roughness(torch.tensor(k / (self.levels - 1), dtype=src.dtype, device=src.device))
            # the map's resolution follows the lobe's width (about alpha radians): a texel per
            # alpha / 2, between 16 rows and prefilter_size
            h = int(min(self.prefilter_size[0], max(16, 2 ** math.ceil(math.log2(2.0 / float(alpha))))))
            w = int(min(self.prefilter_size[1], 2 * h))
            d = latlong_directions(h, w, src.device, src.dtype).reshape(-1, 3)  # normal = view = reflection
            t1, t2 = orthonormal_basis(d)
            a2 = alpha * alpha
            # GGX half vectors about the normal (D(h) cos(h) sampling), reflected about them
            cos_h = torch.sqrt((1.0 - u[:, 0]) / (1.0 + (a2 - 1.0) * u[:, 0]))
            sin_h = torch.sqrt((1.0 - cos_h * cos_h).clamp_min(0.0))
            phi = 2.0 * math.pi * u[:, 1]
            hx, hy = sin_h * torch.cos(phi), sin_h * torch.sin(phi)
            half = hx[None, :, None] * t1[:, None] + hy[None, :, None] * t2[:, None] + cos_h[None, :, None] * d[:, None]
            light = 2.0 * cos_h[None, :, None] * half - d[:, None]  # (N,K,3): v = n, so v.h = cos_h
            n_dot_l = (2.0 * cos_h * cos_h - 1.0)[None, :].expand(d.shape[0], -1)
            # the sample's solid angle 1/(K pdf), pdf = D/4 for v = n; its mip level by texel solid angle
            pdf = ggx_d(cos_h, alpha) / 4.0
            omega_s = 1.0 / (self.samples * pdf)
            weight = n_dot_l.clamp_min(0.0)
            radiance = self._mip_read(mips, light, omega_s[None, :].expand_as(weight))
            value = (radiance * weight[..., None]).sum(1) / weight.sum(1, keepdim=True).clamp_min(1e-30)
            out.append(value.T.reshape(3, h, w))
        return out

    @staticmethod
    def _mip_read(mips: list, d: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """Trilinear read of the mip chain: the level whose texel solid angle (at the sample's polar
        angle) matches ``omega``, bilinear in each."""
        _, h0, w0 = mips[0].shape
        sin_t = torch.sqrt((1.0 - d[..., 1] * d[..., 1]).clamp_min(1e-4))
        texel = (2.0 * math.pi / w0) * (math.pi / h0) * sin_t
        level = (0.5 * torch.log2(omega / texel)).clamp(0.0, len(mips) - 1.0)
        lo = torch.floor(level).clamp(max=len(mips) - 2)
        frac = (level - lo)[..., None]
        out = torch.zeros(d.shape[:-1] + (3,), dtype=d.dtype, device=d.device)
        for i in range(len(mips) - 1):
            here = lo == i
            if bool(here.any()):
                out[here] = (1 - frac[here]) * _bilinear(mips[i], d[here]) + frac[here] * _bilinear(mips[i + 1], d[here])
        return out

    def specular(self, reflection: torch.Tensor, roughness: torch.Tensor) -> torch.Tensor:
        """``(..., 3)``: the prefiltered radiance along world directions ``(..., 3)`` at perceptual
        roughness ``(...)`` (linear between the two nearest levels).

        The levels (of different sizes) are read from one flat buffer, each pixel at its own level's
        offset and size, so that a frame reads every pixel in one pass (no mask per level)."""
        maps = [m.to(reflection.dtype) for m in self.prefiltered()]
        x = roughness.clamp(0.0, 1.0) * (self.levels - 1)
        lo = torch.floor(x).clamp(max=self.levels - 2)
        frac = (x - lo)[..., None]
        lo = lo.long()
        sizes = torch.tensor([[m.shape[1], m.shape[2]] for m in maps], device=reflection.device)
        offsets = torch.cumsum(torch.tensor([0] + [m.shape[1] * m.shape[2] for m in maps[:-1]], device=reflection.device), 0)
        flat = torch.cat([m.reshape(3, -1) for m in maps], dim=1).T  # (sum of H W, 3)
        if self.levels >= 2 and reflection.dtype in (torch.float32, torch.float64) \
                and use_kernel("auto", False, reflection, roughness, flat, caller="shading", what="the specular lookup"):
            from . import _kernel_shading

            return _kernel_shading.specular_lookup(flat, sizes, offsets, reflection, roughness, self.levels)
        u, v = directions_to_latlong(reflection)
        lower = _bilinear_at(flat, sizes[lo], offsets[lo], u, v)
        upper = _bilinear_at(flat, sizes[lo + 1], offsets[lo + 1], u, v)
        return (1 - frac) * lower + frac * upper

    def __repr__(self) -> str:
        return f"EnvironmentLight({self.name!r}, {tuple(self.radiance.shape)})"


@lru_cache(maxsize=8)
def _hammersley_cpu(count: int) -> torch.Tensor:
    i = torch.arange(count, dtype=torch.int64)
    rev = torch.zeros(count, dtype=torch.float64)
    bit, scale, x = 0, 0.5, i.clone()
    while bool((x > 0).any()):
        rev += (x & 1).double() * scale
        x, scale, bit = x >> 1, scale * 0.5, bit + 1
    return torch.stack([(i.double() + 0.5) / count, rev], dim=-1)


def _hammersley(count: int, device, dtype) -> torch.Tensor:
    return _hammersley_cpu(int(count)).to(device=device, dtype=dtype)


# ------------------------------------------------------------------------------------- shading
@dataclass(frozen=True)
class ShadingResult:
    """Output of :class:`DeferredShading`: linear HDR ``(B,3,H,W)`` each. ``radiance`` is the frame
    (the light's radiance at background pixels); ``diffuse`` and ``specular`` its two parts at the
    surface pixels (0 at the background)."""

    radiance: torch.Tensor
    diffuse: torch.Tensor
    specular: torch.Tensor


class DeferredShading(nn.Module):
    """Image-based lighting of a G-buffer with the occlusion outputs (module docstring; docs/shading.md).

    Args:
        diffuse: one of :data:`DIFFUSE_MODES` (default ``"sh_transfer"``).
        specular: ``"none"`` or a GTSO method (default ``"bitmask"``: the lobe over the slices).
        metalness: the metalness where the G-buffer has none (default 0: dielectrics, ``F0 = 0.04``).
        roughness: the perceptual roughness where the G-buffer has none (default 0.5).
        transfer: the SH transfer that ``"sh_transfer"`` asks of the estimator (:meth:`needs`):
            ``"sh2"`` (bands 0..2, the default) or ``"sh3"`` (bands 0..3); forward reads either, by
            the transfer's channel count (9 or 16).

    Forward: ``(gbuffer, light, occlusion=None, *, specular_occlusion=None, metalness=None)`` with
    ``occlusion`` the :class:`~torchocc.GTAOResult` of the same G-buffer (it must hold what the modes
    read: ``visibility``; ``bent_normal`` for ``"bent_normal"`` and the cone methods; ``transfer`` for
    ``"sh_transfer"``; ``slices`` for ``specular="bitmask"``), ``specular_occlusion`` a ``(B,1,H,W)``
    map that replaces the specular mode's (a ray-traced one, say), ``metalness`` ``(B,1,H,W)``.
    The G-buffer needs ``albedo`` and ``world_from_view``.
    """

    def __init__(self, diffuse: str = "sh_transfer", specular: str = "bitmask", *, metalness: float = 0.0,
                 roughness: float = 0.5, transfer: str = "sh2") -> None:
        super().__init__()
        if transfer not in TRANSFER_ORDER:
            raise InputError(f"DeferredShading: transfer = {transfer!r}: expected one of {', '.join(map(repr, TRANSFER_ORDER))}")
        self.transfer = transfer
        if diffuse not in DIFFUSE_MODES:
            raise InputError(f"DeferredShading: diffuse = {diffuse!r}: expected one of {', '.join(DIFFUSE_MODES)}")
        if specular not in SPECULAR_MODES:
            raise InputError(f"DeferredShading: specular = {specular!r}: expected one of {', '.join(SPECULAR_MODES)}")
        for key, value in (("metalness", metalness), ("roughness", roughness)):
            if not 0.0 <= float(value) <= 1.0:
                raise InputError(f"DeferredShading: {key} = {value!r}: expected a value in [0, 1]")
        self.diffuse_mode, self.specular_mode = diffuse, specular
        self.metalness, self.roughness = float(metalness), float(roughness)

    def extra_repr(self) -> str:
        extra = f", transfer={self.transfer!r}" if self.transfer != "sh2" else ""
        return f"diffuse={self.diffuse_mode!r}, specular={self.specular_mode!r}{extra}"

    def needs(self) -> dict:
        """What the modes read from the estimator: ``gtao`` options to request (``bent_normals``,
        ``transfer``, ``return_slices``)."""
        return {"bent_normals": self.diffuse_mode == "bent_normal" or self.specular_mode.startswith("cone"),
                "transfer": self.transfer if self.diffuse_mode == "sh_transfer" else "none",
                "return_slices": self.specular_mode == "bitmask"}

    def forward(self, gbuffer, light: EnvironmentLight, occlusion=None, *, specular_occlusion: Optional[torch.Tensor] = None,
                metalness: Optional[torch.Tensor] = None) -> ShadingResult:
        depth, normal, k = gbuffer.depth, gbuffer.normal, gbuffer.intrinsics
        b, _, h, w = depth.shape
        if gbuffer.world_from_view is None:
            raise InputError("DeferredShading: the GBuffer needs world_from_view (the camera pose): the light is in world space")
        if gbuffer.albedo is None:
            raise InputError("DeferredShading: the GBuffer needs albedo")
        work = compute_dtype(depth.dtype)
        pose = gbuffer.world_from_view.to(device=depth.device, dtype=work)
        rot = pose[:, :3, :3]
        valid = valid_depth(depth)
        normal = normal.to(work)
        n = normal / channel_norm(normal).clamp_min(1e-12)  # (as F.normalize, whose vector_norm is slow on CPU)
        view = view_vectors(k.to(work), h, w)

        def world(x):  # (B,3,H,W) view -> (B,H,W,3) world
            # three multiply-adds a channel (an einsum went through a batched matmul: 36 ms at 1080p)
            r = rot[:, :, :, None, None]
            return torch.stack([(r[:, i, 0] * x[:, 0]).addcmul_(r[:, i, 1], x[:, 1]).addcmul_(r[:, i, 2], x[:, 2])
                                for i in range(3)], dim=-1)

        albedo = gbuffer.albedo.to(work)
        rough = gbuffer.roughness.to(work) if gbuffer.roughness is not None else torch.full_like(depth, self.roughness, dtype=work)
        metal = metalness.to(work) if metalness is not None else torch.full_like(rough, self.metalness)
        diffuse_albedo = albedo * (1.0 - metal)
        f0 = DIELECTRIC_F0 * (1.0 - metal) + albedo * metal
        irradiance = self._irradiance(light, occlusion, n, world, rot, albedo, work)
        diffuse = diffuse_albedo / math.pi * irradiance
        # specular: split sum, prefiltered radiance along the mirror direction
        n_dot_v = (n * view).sum(1, keepdim=True).clamp(1e-4, 1.0)
        mirror = 2.0 * n_dot_v * n - view
        from .gtso import env_brdf

        ab = env_brdf(n_dot_v, rough)
        scale = f0 * ab[:, :1] + ab[:, 1:2]
        spec_radiance = light.specular(world(mirror), rough[:, 0]).permute(0, 3, 1, 2)
        so = specular_occlusion
        if so is None and self.specular_mode != "none":
            so = self._specular_occlusion(occlusion, gbuffer, n, rough, work)
        specular = spec_radiance * scale * (1.0 if so is None else so.to(work))
        diffuse = torch.where(valid, diffuse, torch.zeros_like(diffuse))
        specular = torch.where(valid, specular, torch.zeros_like(specular))
        radiance = diffuse + specular
        background = ~valid[:, 0]
        if bool(background.any()):  # the light seen along the ray of each background pixel (only there)
            at = background.nonzero(as_tuple=True)
            ray = -view.permute(0, 2, 3, 1)[at]  # (pixels, 3), view space: turned to the world's only there
            sky = light.radiance_at((rot[at[0]] @ ray[..., None])[..., 0]).to(work)
            radiance.permute(0, 2, 3, 1)[at] = sky
        dtype = depth.dtype
        return ShadingResult(radiance.to(dtype), diffuse.to(dtype), specular.to(dtype))

    def _irradiance(self, light, occlusion, n, world, rot, albedo, work) -> torch.Tensor:
        mode = self.diffuse_mode
        coefficients = light.sh().to(device=n.device, dtype=work)

        def need(name):
            return self._needed(occlusion, name, f"diffuse={mode!r}").to(work)

        if mode == "sh_transfer":
            # T_world . L = (M T_view) . L = T_view . (M^T L) for the SH rotation M (orthogonal): the
            # light's nine coefficients turn into each view's frame instead of every pixel's transfer
            # into the world's (which took about 230 ms of a 1080p frame)
            transfer = need("transfer")  # (B,9|16,H,W), view space
            b, count, h, w = transfer.shape
            order = _sh.order_of(count, "DeferredShading(diffuse='sh_transfer'): occlusion.transfer")
            if order != 2:
                coefficients = light.sh(order).to(device=n.device, dtype=work)
            light_view = _sh.rotation(rot, order).to(work).transpose(1, 2) @ coefficients  # (B,9|16,3)
            return torch.bmm(light_view.transpose(1, 2), transfer.reshape(b, count, h * w)).reshape(b, 3, h, w)
        if mode == "bent_normal":
            bent = need("bent_normal")
            bent = world(bent / channel_norm(bent).clamp_min(1e-12))
            return _sh.irradiance(coefficients, bent).permute(0, 3, 1, 2) * need("visibility")
        e = _sh.irradiance(coefficients, world(n)).permute(0, 3, 1, 2)
        if mode == "none":
            return e
        ao = need("visibility")
        if mode == "ao":
            return e * ao
        from .multibounce import multibounce

        return e * multibounce(ao, albedo)

    def _needed(self, occlusion, name: str, what: str):
        """``occlusion.<name>``, or an error that says which ``gtao`` options produce it."""
        value = None if occlusion is None else getattr(occlusion, name, None)
        if value is None:
            raise InputError(f"DeferredShading({what}): occlusion.{name} is missing; run gtao with "
                             f"{self.needs()} (DeferredShading.needs())")
        return value

    def _specular_occlusion(self, occlusion, gbuffer, n, rough, work) -> torch.Tensor:
        from .gtso import gtso

        method = self.specular_mode
        what = f"specular={method!r}"
        visibility = self._needed(occlusion, "visibility", what).to(work)
        # the cone methods read the bent normal, the lobe over the slices the slices; lagarde and ao
        # the visibility only
        bent = self._needed(occlusion, "bent_normal", what).to(work) if method.startswith("cone") else n
        slices = self._needed(occlusion, "slices", what) if method == "bitmask" else None
        return gtso(visibility, bent, n, rough, gbuffer.depth.to(work), gbuffer.intrinsics.to(work),
                    method=method, slices=slices)
