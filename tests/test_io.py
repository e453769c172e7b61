import os
import struct
import zlib

import numpy as np
import pytest
import torch
from conftest import needs_exr

import torchocc
from torchocc import GBuffer

pytestmark = needs_exr


@pytest.fixture()
def io():
    from torchocc import io

    return io


def gbuf(h=5, w=7, pose=True):
    torch.manual_seed(1)
    return GBuffer(
        depth=torch.rand(1, 1, h, w) * 4 + 0.1,
        normal=torch.nn.functional.normalize(torch.randn(1, 3, h, w), dim=1),
        intrinsics=torch.tensor([[9.1, 0, 3.0], [0, 9.3, 2.0], [0, 0, 1.0]]),
        albedo=torch.rand(1, 3, h, w),
        roughness=torch.rand(1, 1, h, w),
        world_from_view=torch.tensor([[0.0, 1, 0, 1.25], [1, 0, 0, -2], [0, 0, -1, 3], [0, 0, 0, 1]])[None] if pose else None,
    )


@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_exr_round_trip_bit_exact(tmp_path, io, dtype):
    rng = np.random.default_rng(0)
    a = (rng.standard_normal((9, 11)) * 100).astype(dtype)
    b = rng.random((9, 11)).astype(dtype)
    a[0, 0], a[0, 1] = np.inf, 0.0
    io.write_exr(tmp_path / "x.exr", {"A": a, "B.x": b})
    back, header = io.read_exr(tmp_path / "x.exr")
    assert back["A"].dtype == dtype and back["B.x"].dtype == dtype
    assert back["A"].tobytes() == a.tobytes() and back["B.x"].tobytes() == b.tobytes()


def test_strided_input_written_correctly(tmp_path, io):
    # OpenEXR silently mis-writes strided arrays: write_exr must copy them.
    base = np.arange(3 * 4 * 5, dtype=np.float32).reshape(4, 5, 3)
    io.write_exr(tmp_path / "s.exr", {"C": base[..., 1]})
    back, _ = io.read_exr(tmp_path / "s.exr")
    assert np.array_equal(back["C"], base[..., 1])


def test_gbuffer_round_trip(tmp_path, io):
    g = gbuf()
    out = {"visibility": torch.rand(1, 1, 5, 7), "bent_normal": torch.randn(1, 3, 5, 7)}
    io.write_gbuffer(tmp_path / "g.exr", g, outputs=out, frame=12, half_material=False)
    r = torchocc.read_gbuffer(tmp_path / "g.exr")
    for name in ("depth", "normal", "intrinsics", "albedo", "roughness", "world_from_view"):
        assert torch.equal(getattr(r, name), getattr(g, name).float()), name
    layers = io.read_layers(tmp_path / "g.exr", ("visibility", "bent_normal"))
    assert torch.equal(layers["visibility"], out["visibility"])
    assert torch.equal(layers["bent_normal"], out["bent_normal"])
    _, header = io.read_exr(tmp_path / "g.exr")
    assert header["torchocc.frame"] == 12 and header["torchocc.layout"] == io.LAYOUT_VERSION
    names, _ = io.read_exr(tmp_path / "g.exr")
    assert {"Z", "N.x", "N.y", "N.z", "albedo.R", "albedo.G", "albedo.B", "roughness"} <= set(names)


def test_gbuffer_half_material_and_no_pose(tmp_path, io):
    g = gbuf(pose=False)
    io.write_gbuffer(tmp_path / "g.exr", g)
    chans, _ = io.read_exr(tmp_path / "g.exr")
    assert chans["albedo.R"].dtype == np.float16 and chans["Z"].dtype == np.float32
    r = torchocc.read_gbuffer(tmp_path / "g.exr")
    assert r.world_from_view is None
    assert torch.equal(r.albedo, g.albedo.half().float())


def test_missing_file(tmp_path, io):
    with pytest.raises(io.EXRError, match=r"nope\.exr: no such file"):
        torchocc.read_gbuffer(tmp_path / "nope.exr")


def test_not_exr(tmp_path, io):
    p = tmp_path / "text.exr"
    p.write_text("hello, not an image")
    with pytest.raises(io.EXRError, match=r"text\.exr: not an OpenEXR file"):
        torchocc.read_gbuffer(p)


@pytest.mark.parametrize("keep", [0.3, 0.6, 0.95])
def test_truncated(tmp_path, io, keep):
    io.write_gbuffer(tmp_path / "g.exr", gbuf(40, 50))
    data = (tmp_path / "g.exr").read_bytes()
    (tmp_path / "t.exr").write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(io.EXRError, match=r"t\.exr: unreadable or truncated EXR"):
        torchocc.read_gbuffer(tmp_path / "t.exr")


def test_missing_channel(tmp_path, io):
    g = gbuf()
    io.write_exr(tmp_path / "m.exr", {"Z": g.depth[0], "N.x": g.normal[0, 0], "N.y": g.normal[0, 1]},
                 {"torchocc.intrinsics": g.intrinsics[0].double().numpy()})
    with pytest.raises(io.MissingChannelError, match=r"m\.exr: missing channel 'N\.z' of layer 'normal'"):
        torchocc.read_gbuffer(tmp_path / "m.exr")
    io.write_exr(tmp_path / "k.exr", {"Z": g.depth[0], "N.x": g.normal[0, 0], "N.y": g.normal[0, 1], "N.z": g.normal[0, 2]})
    with pytest.raises(ValueError, match=r"k\.exr: no camera intrinsics in the files \(no 'torchocc\.intrinsics' header\); "
                                         r"give `fov`"):
        torchocc.read_gbuffer(tmp_path / "k.exr")


def test_nan_depth_in_file_names_the_file(tmp_path, io):
    g = gbuf()
    d = g.depth.clone()
    d[0, 0, 0, 0] = float("nan")
    io.write_exr(tmp_path / "n.exr", {"depth": d[0], "normal": g.normal[0]}, {"torchocc.intrinsics": g.intrinsics[0].double().numpy()})
    with pytest.raises(ValueError, match=r"n\.exr: GBuffer\.depth: 1 NaN"):
        torchocc.read_gbuffer(tmp_path / "n.exr")


def test_atomic_write_leaves_no_partial_file(tmp_path, io, monkeypatch):
    target = tmp_path / "a.exr"
    io.write_exr(target, {"Z": np.ones((4, 4), np.float32)})
    before = target.read_bytes()
    import OpenEXR

    class Boom(RuntimeError):
        pass

    real = OpenEXR.File

    class Failing:
        def __init__(self, *a, **k):
            self.f = real(*a, **k)

        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

        def write(self, path):
            with open(path, "wb") as f:
                f.write(b"partial")
            raise Boom("disk full")

    monkeypatch.setattr(OpenEXR, "File", Failing)
    with pytest.raises(io.EXRError, match="could not write"):
        io.write_exr(target, {"Z": np.zeros((4, 4), np.float32)})
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr"]


def _decode_png(data: bytes) -> np.ndarray:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        tag, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + length]
        assert struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])[0] == zlib.crc32(tag + body) & 0xFFFFFFFF
        if tag == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat += body
        pos += 12 + length
    w, h, _, ctype, *_ = header
    ch = 3 if ctype == 2 else 1
    raw = zlib.decompress(idat)
    rows = [raw[y * (w * ch + 1) + 1 : (y + 1) * (w * ch + 1)] for y in range(h)]
    return np.frombuffer(b"".join(rows), np.uint8).reshape(h, w, ch)


def test_png_previews(tmp_path, io):
    g = gbuf()
    files = io.write_previews(tmp_path / "p", g, {"visibility": torch.full((1, 1, 5, 7), 0.5)})
    assert {os.path.basename(f) for f in files} == {"p_normal.png", "p_depth.png", "p_albedo.png", "p_visibility.png"}
    vis = _decode_png((tmp_path / "p_visibility.png").read_bytes())
    assert vis.shape == (5, 7, 1) and np.all(vis == 128)
    nrm = _decode_png((tmp_path / "p_normal.png").read_bytes())
    expected = np.round((0.5 * g.normal[0].permute(1, 2, 0).numpy() + 0.5) * 255).astype(np.uint8)
    assert np.abs(nrm.astype(int) - expected.astype(int)).max() <= 1
