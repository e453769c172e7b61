"""OpenEXR G-buffers and outputs, and PNG previews.

Channel layout of a torchocc G-buffer EXR (one frame per file, scanline, ZIP):

==================  =======  =====================================================
channel             type     meaning
==================  =======  =====================================================
``Z``               float32  view-space depth; 0 = background (docs/conventions.md)
``N.x N.y N.z``     float32  view-space normal, OpenCV frame
``Z.back``          float32  view-space depth of the second surface (optional; 0 = none)
``albedo.R/G/B``    half     linear albedo (optional)
``roughness``       half     perceptual roughness (optional)
==================  =======  =====================================================

Output layers use ``visibility`` (1 channel), ``bent_normal.x/y/z``, ``multibounce.R/G/B``,
``specular_occlusion``, ``transfer.0`` .. ``transfer.8`` (SH transfer, view space; ``transfer.0`` ..
``transfer.15``, the layer ``transfer_sh3``, for bands 0..3) and
``radiance.R/G/B`` (the lit frame, linear). Header attributes: ``torchocc.intrinsics`` (3x3 float64),
``torchocc.world_from_view`` (4x4 float64, optional), ``torchocc.layout`` (layout version) and
``torchocc.frame`` (int, optional).

Every write goes to a temporary file in the destination folder and is renamed into place, so an
interrupted write never leaves a partial file under the final name. Reading a missing,
truncated or non-EXR file, or one that lacks a required channel, raises :class:`EXRError`
naming the file (and the channel). This module is the codec and the format; reading a G-buffer
(torchocc's or another renderer's, with its checks) is :func:`torchocc.layouts.read_gbuffer`
(also ``torchocc.read_gbuffer``).
"""

from __future__ import annotations

import os
import struct
import tempfile
import zlib
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from .gbuffer import GBuffer

__all__ = [
    "EXRError",
    "MissingChannelError",
    "LAYOUT_VERSION",
    "LAYER_CHANNELS",
    "write_exr",
    "read_exr",
    "read_exr_parts",
    "write_gbuffer",
    "write_outputs",
    "read_torchocc",
    "written_layers",
    "torchocc_header",
    "write_png",
    "linear_to_srgb",
    "tonemap",
    "read_layers",
    "normal_preview",
    "depth_preview",
    "visibility_preview",
    "write_previews",
    "atomic_write_bytes",
]

LAYOUT_VERSION = 1

# Named multi-channel layers: name -> channel names, in tensor channel order.
LAYER_CHANNELS: dict[str, tuple[str, ...]] = {
    "depth": ("Z",),
    "normal": ("N.x", "N.y", "N.z"),
    "back_depth": ("Z.back",),
    "albedo": ("albedo.R", "albedo.G", "albedo.B"),
    "roughness": ("roughness",),
    "visibility": ("visibility",),
    "bent_normal": ("bent_normal.x", "bent_normal.y", "bent_normal.z"),
    "multibounce": ("multibounce.R", "multibounce.G", "multibounce.B"),
    "specular_occlusion": ("specular_occlusion",),
    "transfer": tuple(f"transfer.{i}" for i in range(9)),
    # the transfer of bands 0..3 (shading.transfer: sh3); its first nine channels are the layer above
    "transfer_sh3": tuple(f"transfer.{i}" for i in range(16)),
    "radiance": ("radiance.R", "radiance.G", "radiance.B"),
}


class EXRError(OSError):
    """An EXR file could not be read or written; the message names the file."""


class MissingChannelError(EXRError):
    """A required channel is absent from an EXR file."""


def _require_openexr():
    try:
        import OpenEXR  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "torchocc.io needs OpenEXR: install the 'exr' extra (pip install 'torchocc[exr]')"
        ) from exc
    return OpenEXR


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


def _tmp_path(path: Path) -> Path:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, _FILE_MODE)  # mkstemp makes 0600; the final file gets the usual permissions
    return Path(tmp)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write bytes to ``path`` through a temporary file and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _to_numpy(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        if x.dtype == torch.bfloat16:
            x = x.float()
        x = x.numpy()
    a = np.asarray(x)
    if a.dtype not in (np.float16, np.float32):
        if np.issubdtype(a.dtype, np.floating):
            a = a.astype(np.float32)
        else:
            raise EXRError(f"layer {name!r}: expected float16/float32 data, got {a.dtype}")
    # OpenEXR ignores strides: a strided view would be written wrongly with no error.
    return np.ascontiguousarray(a)


def write_exr(
    path: str | os.PathLike,
    channels: Mapping[str, object],
    header: Mapping[str, object] | None = None,
    *,
    compression: str = "zip",
) -> None:
    """Write named single channels ``{name: (H,W) array}`` (float16 or float32) atomically.

    A ``(C,H,W)`` tensor under a name listed in :data:`LAYER_CHANNELS` is split into that
    layer's channels. Extra header attributes (str, int, float, numpy matrices) are stored as
    they are.
    """
    OpenEXR = _require_openexr()
    path = Path(path)
    flat: dict[str, np.ndarray] = {}
    for name, value in channels.items():
        arr = _to_numpy(value, name)
        if arr.ndim == 3 and arr.shape[0] == 1 and name not in LAYER_CHANNELS:
            arr = arr[0]
        if arr.ndim == 3:
            names = LAYER_CHANNELS.get(name)
            if names is None or len(names) != arr.shape[0]:
                raise EXRError(f"{path}: layer {name!r} has shape {arr.shape}; give (H,W) arrays or a known layer")
            for i, cname in enumerate(names):
                flat[cname] = np.ascontiguousarray(arr[i])
        elif arr.ndim == 2:
            flat[name] = arr
        else:
            raise EXRError(f"{path}: channel {name!r} must be (H,W), got shape {arr.shape}")
    shapes = {a.shape for a in flat.values()}
    if len(shapes) != 1:
        raise EXRError(f"{path}: channels have different sizes {sorted(shapes)}")
    comp = {
        "zip": OpenEXR.ZIP_COMPRESSION,
        "piz": OpenEXR.PIZ_COMPRESSION,
        "none": OpenEXR.NO_COMPRESSION,
    }[compression]
    hdr = {"compression": comp, "type": OpenEXR.scanlineimage}
    if header:
        hdr.update(header)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    try:
        # OpenEXR.File replaces the values of the dict it is given: pass a fresh one.
        with OpenEXR.File(hdr, dict(flat)) as f:
            f.write(str(tmp))
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, RuntimeError):
            raise EXRError(f"{path}: could not write EXR: {exc}") from exc
        raise


def read_exr(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, object]]:
    """Read every channel of an EXR file: ``({channel: (H,W) array}, header)``. A multi-part file's
    parts are merged (channel names as :func:`read_exr_parts` gives them; the header of the first
    part, then any attribute only a later part has)."""
    parts = read_exr_parts(path)
    channels: dict[str, np.ndarray] = {}
    header: dict[str, object] = {}
    for part in parts:
        for key, value in part["header"].items():
            header.setdefault(key, value)
        channels.update(part["channels"])
    return channels, header


def _part_channel_names(part_name: str | None, names, several: bool) -> dict:
    """``{name in the part: name in the merged file}``. A multi-part file (Blender 5 writes one part
    per pass, ``ViewLayer.Depth`` holding ``Z``) keeps a channel's name where it already carries its
    layer (``ViewLayer.Depth.Z``), else prefixes the part's name, so that the merged names are those
    of the same passes written as one part."""
    if not several or not part_name:
        return {n: n for n in names}
    return {n: (n if n.startswith(part_name + ".") or n == part_name else f"{part_name}.{n}") for n in names}


def read_exr_parts(path: str | os.PathLike) -> list[dict]:
    """Every part of an EXR file (single- or multi-part, scanline or tiled, half or float): a list of
    ``{"name", "type", "size": (W, H), "header", "channels": {merged name: (H,W) array}}``; see
    :func:`read_exr` for how the channels of several parts are named."""
    OpenEXR = _require_openexr()
    path = Path(path)
    if not path.is_file():
        raise EXRError(f"{path}: no such file")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != b"\x76\x2f\x31\x01":
        raise EXRError(f"{path}: not an OpenEXR file (bad magic number)")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            if not f.parts:  # OpenEXR drops a part whose pixels it cannot read (a truncated file) with a warning
                raise RuntimeError("no part with readable pixels")
            several = len(f.parts) > 1
            out = []
            for index, part in enumerate(f.parts):
                header = dict(part.header)
                name = header.get("name") if isinstance(header.get("name"), str) else None
                mapping = _part_channel_names(name, list(part.channels), several)
                channels = {mapping[n]: np.array(ch.pixels) for n, ch in part.channels.items()}
                clash = set(channels) & {c for p in out for c in p["channels"]}
                if clash:  # the same channel in two parts (a stereo file's views): keep both, by part
                    channels = {(f"{name or index}.{c}" if c in clash else c): a for c, a in channels.items()}
                out.append({"name": name or f"part {index}", "type": str(part.type()).split(".")[-1],
                            "size": (int(part.width()), int(part.height())), "header": header, "channels": channels})
    except Exception as exc:  # OpenEXR raises RuntimeError for truncated / damaged files
        raise EXRError(f"{path}: unreadable or truncated EXR ({exc})") from exc
    return out


def _layer(channels: dict[str, np.ndarray], layer: str, path: Path, required: bool) -> np.ndarray | None:
    names = LAYER_CHANNELS[layer]
    present = [n in channels for n in names]
    if not all(present):
        if required or any(present):
            missing = [n for n, p in zip(names, present) if not p]
            raise MissingChannelError(f"{path}: missing channel {missing[0]!r} of layer {layer!r}")
        return None
    return np.stack([channels[n].astype(np.float32) for n in names], axis=0)


def write_gbuffer(
    path: str | os.PathLike,
    gbuffer: GBuffer,
    *,
    outputs: Mapping[str, torch.Tensor] | None = None,
    frame: int | None = None,
    half_material: bool = True,
) -> None:
    """Write a one-frame G-buffer (batch size 1) with optional output layers (``(1,C,H,W)`` each).

    Depth and normals are float32; albedo and roughness are half unless ``half_material=False``.
    Output layers keep their dtype (float16 stays half, anything else is written as float32).
    """
    if gbuffer.batch_size != 1:
        raise EXRError(f"{path}: write_gbuffer writes one frame; got batch size {gbuffer.batch_size} (use gbuffer[i])")
    channels: dict[str, object] = {
        "depth": gbuffer.depth[0].float(),
        "normal": gbuffer.normal[0].float(),
    }
    mat_dtype = torch.float16 if half_material else torch.float32
    if gbuffer.albedo is not None:
        channels["albedo"] = gbuffer.albedo[0].to(mat_dtype)
    if gbuffer.roughness is not None:
        channels["roughness"] = gbuffer.roughness[0].to(mat_dtype)
    if gbuffer.back_depth is not None:
        channels["back_depth"] = gbuffer.back_depth[0].float()
    for name, value in (outputs or {}).items():
        if value.dim() == 4:
            value = value[0]
        if value.dtype != torch.float16:
            value = value.float()
        channels[name] = value
    # Background depth is stored as 0 (inf also round-trips, but 0 previews better).
    for name in ("depth", "back_depth"):
        if name in channels:
            depth = channels[name]
            channels[name] = torch.where(torch.isfinite(depth), depth, torch.zeros_like(depth))
    write_exr(path, channels, torchocc_header(gbuffer.intrinsics[0], gbuffer.world_from_view, frame))


def torchocc_header(intrinsics, world_from_view=None, frame: int | None = None, layers=None) -> dict:
    """The header attributes of a torchocc EXR, G-buffer or batch output alike: the layout version,
    ``K`` (3x3 float64), the pose (4x4, optional), the frame number and the output layers written."""
    header: dict[str, object] = {
        "torchocc.layout": LAYOUT_VERSION,
        "torchocc.intrinsics": torch.as_tensor(intrinsics).detach().cpu().double().reshape(3, 3).numpy().copy(),
    }
    if world_from_view is not None:
        header["torchocc.world_from_view"] = torch.as_tensor(world_from_view).detach().cpu().double().reshape(-1, 4, 4)[0] \
            .numpy().copy()
    if frame is not None:
        header["torchocc.frame"] = int(frame)
    if layers is not None:
        header["torchocc.layers"] = ",".join(layers)
    return header


def read_torchocc(path: str | os.PathLike) -> dict:
    """A torchocc EXR's layers as float64 numpy arrays and its header parsed: ``{"depth" (H,W),
    "normal" (3,H,W) or None, "albedo", "roughness" (1,H,W), "back_depth" (1,H,W) (each None where
    absent), "intrinsics" 3x3 or None, "world_from_view" 4x4 or None, "half_depth"}``. Part of a layer (``N.x`` without ``N.z``) is a :class:`MissingChannelError`; the
    checks and the conversion are :func:`torchocc.layouts.read_gbuffer`'s."""
    path = Path(path)
    channels, header = read_exr(path)
    if "Z" not in channels:
        raise MissingChannelError(f"{path}: no depth channel 'Z' (the file has {', '.join(sorted(channels)) or 'none'})")

    def layer(name):
        data = _layer(channels, name, path, False)
        return None if data is None else data.astype(np.float64)

    def matrix(key, shape):
        m = np.asarray(header[key], dtype=np.float64) if key in header else None
        return m if m is not None and m.shape == shape else None

    return {"depth": channels["Z"].astype(np.float64), "normal": layer("normal"), "albedo": layer("albedo"),
            "roughness": layer("roughness"), "back_depth": layer("back_depth"),
            "intrinsics": matrix("torchocc.intrinsics", (3, 3)), "world_from_view": matrix("torchocc.world_from_view", (4, 4)),
            "half_depth": channels["Z"].dtype == np.float16}


def written_layers(header: Mapping) -> list:
    """The output layers a torchocc EXR's header says were written (its ``torchocc.layers``)."""
    return [name for name in str(header.get("torchocc.layers", "")).split(",") if name in LAYER_CHANNELS]


def write_outputs(path: str | os.PathLike, layers: Mapping[str, torch.Tensor], intrinsics, frame: int | None = None) -> None:
    """Write a frame's output layers (``{name: (C,H,W)}``, names of :data:`LAYER_CHANNELS`) with the
    torchocc header, which lists the layers (``torchocc.layers``: a resumed run checks them)."""
    write_exr(path, dict(layers), torchocc_header(intrinsics, frame=frame, layers=list(layers)))


def read_layers(path: str | os.PathLike, layers: tuple[str, ...], *, missing_ok: bool = False) -> dict[str, torch.Tensor]:
    """Read named layers (see :data:`LAYER_CHANNELS`) as ``(1,C,H,W)`` float32 tensors.

    With ``missing_ok``, layers absent from the file are left out of the result (a layer with
    only some of its channels still raises :class:`MissingChannelError`).
    """
    path = Path(path)
    channels, _ = read_exr(path)
    out = {}
    for name in layers:
        data = _layer(channels, name, path, not missing_ok)
        if data is not None:
            out[name] = torch.from_numpy(data)[None]
    return out


# ---------------------------------------------------------------------------- PNG previews
def _png_bytes(image: np.ndarray) -> bytes:
    """Encode an 8-bit (H,W) or (H,W,3) array as PNG (no third-party dependency)."""
    if image.ndim == 2:
        color_type, channels = 0, 1
        image = image[:, :, None]
    else:
        color_type, channels = 2, image.shape[2]
        if channels != 3:
            raise ValueError(f"PNG preview expects 1 or 3 channels, got {channels}")
    h, w = image.shape[:2]
    raw = b"".join(b"\x00" + np.ascontiguousarray(image[y]).tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, color_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")


def _as_hwc(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().float().cpu()
        if x.dim() == 4:
            x = x[0]
        x = x.permute(1, 2, 0).numpy()
    a = np.asarray(x, dtype=np.float32)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    return a


def linear_to_srgb(a: np.ndarray) -> np.ndarray:
    """The sRGB transfer curve of linear values in [0,1] (clipped)."""
    a = np.clip(a, 0.0, 1.0)
    return np.where(a <= 0.0031308, 12.92 * a, 1.055 * np.power(a, 1 / 2.4) - 0.055)


def tonemap(radiance: torch.Tensor, exposure: float = 1.0, white: float = 4.0):
    """A display image ``(H,W,3)`` numpy array in [0,1] (sRGB-encoded) of one frame's linear radiance
    ``(3,H,W)``: times ``exposure``, extended Reinhard ``x (1 + x / white^2) / (1 + x)`` (Reinhard et
    al. 2002; ``white`` maps to 1), then the sRGB curve."""
    x = radiance.detach().double().cpu().clamp_min(0.0).permute(1, 2, 0).numpy() * float(exposure)
    x = x * (1.0 + x / (white * white)) / (1.0 + x)
    return linear_to_srgb(x.clip(0.0, 1.0))


def write_png(path: str | os.PathLike, image, *, srgb: bool = False) -> None:
    """Write a float image in [0,1] (``(H,W)``, ``(H,W,3)`` or a ``(1,C,H,W)``/``(C,H,W)`` tensor) as PNG."""
    a = np.nan_to_num(_as_hwc(image), nan=0.0)
    a = np.clip(a, 0.0, 1.0)
    if srgb:
        a = linear_to_srgb(a)
    atomic_write_bytes(path, _png_bytes((a * 255.0 + 0.5).astype(np.uint8)))


def normal_preview(normal: torch.Tensor, depth: torch.Tensor | None = None) -> np.ndarray:
    """``0.5 n + 0.5`` colour coding of view-space normals, black at background."""
    n = _as_hwc(normal)
    img = 0.5 * n + 0.5
    if depth is not None:
        d = _as_hwc(depth)
        img = np.where(((d > 0) & np.isfinite(d))[..., None], img, 0.0)
    return img


def depth_preview(depth: torch.Tensor) -> np.ndarray:
    """Inverse depth normalised to [0,1] over the valid pixels (near = bright), black background."""
    d = _as_hwc(depth)
    valid = (d > 0) & np.isfinite(d)
    inv = np.where(valid, 1.0 / np.where(valid, d, 1.0), 0.0)
    if valid.any():
        lo, hi = inv[valid].min(), inv[valid].max()
        inv = np.where(valid, 0.1 + 0.9 * (inv - lo) / max(hi - lo, 1e-12), 0.0)
    return inv


def visibility_preview(visibility: torch.Tensor) -> np.ndarray:
    return np.clip(_as_hwc(visibility), 0.0, 1.0)


def write_previews(prefix: str | os.PathLike, gbuffer: GBuffer, outputs: Mapping[str, torch.Tensor] | None = None):
    """Write ``<prefix>_normal.png``, ``_depth.png``, ``_albedo.png`` and one PNG per output layer."""
    prefix = str(prefix)
    written = []
    for i in range(gbuffer.batch_size):
        tag = "" if gbuffer.batch_size == 1 else f"_{i}"
        g = gbuffer[i]
        items = {
            "normal": normal_preview(g.normal, g.depth),
            "depth": depth_preview(g.depth),
        }
        if g.albedo is not None:
            items["albedo"] = _as_hwc(g.albedo)
        for name, value in (outputs or {}).items():
            v = value[i : i + 1]
            if name == "transfer":
                continue  # nine (or sixteen) SH coefficients, no picture (band 0 is the visibility's)
            if name == "radiance":
                items[name] = tonemap(v[0])  # already sRGB-encoded
            else:
                items[name] = normal_preview(v, g.depth) if name == "bent_normal" else _as_hwc(v)
        for name, img in items.items():
            p = f"{prefix}{tag}_{name}.png"
            write_png(p, img, srgb=name in ("albedo", "multibounce"))
            written.append(p)
    return written
