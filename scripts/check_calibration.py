"""The layout checks' figures on frames written the way production renderers write them.

Every built-in procedural scene rendered supersampled (2x2, 4x4, 8x8 samples per pixel) and
filtered down with a box or a Gaussian filter, or with one jittered sample per pixel, with and
without bump-mapped shading normals, stored as float32 or half, written in every layout's files,
read back with the checks on: the worst figure of each kind, and every frame that a check refused
(there should be none: CHECK_LIMITS in torchocc/layouts.py and docs/gbuffers.md quote this
table). Then the wrong conventions of the tests, on the same filtered frames, which every check
must still refuse.

    python scripts/check_calibration.py --out docs/results    # ~3 min on 2 cores
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from layout_writers import write_layout, write_opengl, write_vray  # noqa: E402

from torchocc import scenes  # noqa: E402
from torchocc.layouts import CHECK_LIMITS, Layout, LayoutError, check_gbuffer, convert, read_raw  # noqa: E402
from torchocc.layouts.checks import _angle_deg, _normal_figures, _position_figures  # noqa: E402

# the figure each wrong convention is judged by (its value measured without raising)
WRONG_FIGURE = {
    "opengl normals read as opencv": "facing_fraction",
    "vray fov 2% wide": "focal_error",
    "vray signed normals read as unit": "unit_deviation",
    "vray principal point half a pixel off": "principal_offset_px",
    "opengl ray distance read as z": "normal_angle_deg",
}


def wrong_figure(path, options, key):
    layout = Layout.of(options)
    raw = read_raw(path, layout)
    g = convert(raw, layout, dtype=torch.float64)
    if key == "normal_angle_deg":
        return _angle_deg(g)
    if key in ("facing_fraction", "unit_deviation"):
        return _normal_figures(g).get(key)
    return _position_figures(raw, g, layout.position_frame or raw.position_frame).get(key)

LAYOUTS = ("torchocc", "vray", "blender", "opengl", "nerf")
CASES = [(f, flt) for f in (2, 4, 8) for flt in ("box", "gaussian")] + [(8, "jitter")]


def figures_of(path, options):
    layout = Layout.of(options)
    return check_gbuffer(read_raw(path, layout), layout)


def run(width: int, height: int, scene_names, out: Path | None) -> dict:
    worst: dict = {}
    nearest_wrong: dict = {}  # per wrong convention: the figure nearest to passing
    refused = []
    wrong = []
    count = tried = 0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name in scene_names:
            for factor, flt in CASES:
                for bump, period in ((0.0, 4), (8.0, 4), (8.0, 10)):
                    frame = scenes.render_filtered(name, width, height, factor, flt, bump_deg=bump, bump_period=period,
                                                   seed=count)
                    for half in (False, True):
                        for layout in LAYOUTS:
                            label = (f"{name} {factor}x{factor} {flt} bump {bump:g} deg / {period} px {'half' if half else 'float'} "
                                     f"{layout}")
                            folder = tmp / f"c{count}"
                            count += 1
                            path, options = write_layout(layout, folder, frame, half=half)
                            try:
                                figures = figures_of(path, options)
                            except LayoutError as exc:
                                refused.append(f"{label}: {exc}")
                                continue
                            for key, value in figures.items():
                                lo = key == "facing_fraction"
                                if key not in worst or (value < worst[key][0] if lo else value > worst[key][0]):
                                    worst[key] = (value, label)
                    # the wrong conventions, on this filtered frame (float storage)
                    z, n, k = frame["depth"], frame["normal"], frame["K"]
                    hfov = math.degrees(2 * math.atan(width / 2 / k[0, 0]))
                    cases = {
                        "opengl normals read as opencv": (write_opengl(tmp / f"w{count}a", z, n),
                                                          {"layout": "opengl", "fov": hfov, "normal_frame": "view_opencv"}),
                        "vray fov 2% wide": (write_vray(_mk(tmp / f"w{count}b"), z, n, k, fov=hfov * 1.02,
                                                        position=frame["position"]), {"layout": "vray"}),
                        "vray signed normals read as unit": (write_vray(_mk(tmp / f"w{count}c"), z, n, k, signed_normals=True,
                                                                        position=frame["position"]), {"layout": "vray"}),
                        "vray principal point half a pixel off": (
                            write_vray(_mk(tmp / f"w{count}d"), z, n, k, position=frame["position"]),
                            {"layout": "vray", "intrinsics": [[k[0, 0], 0, k[0, 2] + 0.5], [0, k[1, 1], k[1, 2] + 0.5],
                                                              [0, 0, 1]]}),
                    }
                    jj, ii = np.meshgrid(np.arange(width), np.arange(height))
                    rays = np.sqrt(((jj - k[0, 2]) / k[0, 0]) ** 2 + ((ii - k[1, 2]) / k[1, 1]) ** 2 + 1.0)
                    cases["opengl ray distance read as z"] = (write_opengl(tmp / f"w{count}e", z, n, depth=z * rays),
                                                              {"layout": "opengl", "fov": hfov})
                    for what, (path, options) in cases.items():
                        tried += 1
                        key = WRONG_FIGURE[what]
                        value = wrong_figure(path, options, key)
                        lo = key != "facing_fraction"
                        if value is not None and (what not in nearest_wrong or
                                                  (value < nearest_wrong[what][1] if lo else value > nearest_wrong[what][1])):
                            nearest_wrong[what] = (key, value, f"{name} {factor}x{factor} {flt} bump {bump:g} deg / {period} px")
                        try:
                            figures_of(path, options)
                            wrong.append(f"{name} {factor}x{factor} {flt} bump {bump:g} deg / {period} px: {what} PASSED (should fail)")
                        except LayoutError:
                            pass
    report = {"frames": count, "wrong_convention_frames": tried, "size": [width, height], "scenes": list(scene_names), "limits": CHECK_LIMITS,
              "worst": {k: {"value": v, "frame": lab} for k, (v, lab) in worst.items()}, "refused": refused,
              "wrong_conventions_passed": wrong,
              "wrong_nearest_to_passing": {w: {"figure": k, "value": v, "frame": lab} for w, (k, v, lab) in nearest_wrong.items()}}
    lines = [f"# Layout checks on production-style frames ({count} frames, {width}x{height})", "",
             "`python scripts/check_calibration.py --out docs/results`", "",
             "| figure | worst over every frame | limit | frame |", "|---|---|---|---|"]
    for key, (value, label) in sorted(worst.items()):
        lines.append(f"| {key} | {value:.4g} | {CHECK_LIMITS.get(key, '-')} | {label} |")
    lines += ["", f"Refused: {len(refused)} of {count} correctly described frames.", ""]
    lines += [f"- {r}" for r in refused[:20]]
    lines += ["", f"Wrong conventions that passed: {len(wrong)} of {tried} (OpenGL normals read as OpenCV's, ray "
              "distance read as z, signed normals read as unit-encoded, a 2% wider field of view in the V-Ray header, "
              "a principal point half a pixel off).", ""]
    lines += [f"- {w}" for w in wrong[:20]]
    lines += ["", "Each wrong convention at its nearest to passing:", "", "| wrong convention | figure | nearest value | limit | frame |",
              "|---|---|---|---|---|"]
    for what, (key, value, label) in nearest_wrong.items():
        lines.append(f"| {what} | {key} | {value:.4g} | {CHECK_LIMITS[key]} | {label} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "check_calibration.json").write_text(json.dumps(report, indent=1, default=str))
        (out / "check_calibration.md").write_text(text)
    return report


def _mk(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="64x48", help="WIDTHxHEIGHT of the filtered frames (default 64x48)")
    parser.add_argument("--scenes", nargs="*", default=scenes.procedural_names())
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    run(w, h, args.scenes, args.out)


if __name__ == "__main__":
    main()
