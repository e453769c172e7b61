"""Thickness from the faces around a pixel: does bounding the visible-extent prior by each pixel's
faces (thin at its object's silhouette, a plate as thick as its rim is tall) bring the bitmask's slabs
closer to the mesh, and does the estimator follow? A design study of ``thickness_model="faces"``
against ``"extent"`` (docs/bitmask.md, "Thickness from the faces around it"), without a second depth
layer, at R = 1 on every built-in scene.

    python scripts/thickness_prior_study.py --out docs/results        # ~30 min on 2 cores
    python scripts/thickness_prior_study.py --quick --out /tmp/tp       # smoke run

Three parts:

* **the grid**: the faces prior's two parameters, the crease (the cosine between neighbouring
  normals below which they lie on two faces) and the silhouette slope (how fast the thickness may
  grow with the world distance to the object's outline; ``inf``: no bound), at "ultra" (4 x 32),
  "high" (2 x 16) and 2 x 64 steps, against the Embree AO of the mesh. The parameters are chosen on
  the procedural scenes (mean MAE at "ultra"), the meshes held out. The grid passes each variant's
  thickness to GTAO as a second layer (``back_depth = z + thickness``), which reads it as the
  library reads its own estimate; the rows marked "library" run ``thickness_model`` itself.
* **the floor**: the Monte Carlo of each prior's slabs (``heightfield_ao(..., thickness=)``: every ray
  marched through them every half pixel, no steps) against the mesh, the error of the prior alone.
* the per-scene table of both.

``--timings`` (~2 min, on an otherwise idle machine) adds the cost at 1920x1080 to an existing
report: each prior alone (tensor ops, and as the kernel's texture build) and the "high" and
"ultra" calls with either, on the benchmark scene of ``bench_speed.py``.

Writes thickness_prior_study.json and thickness_prior_study.md.
"""

from __future__ import annotations

import argparse
import math
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

from torchocc import GTAO, scenes
from torchocc.camera import prepare_normals, valid_depth
from torchocc.evaluation import load_frames, machine, mae_bias_cells, mean_and_worst, write_report
from torchocc.metrics import error_metrics
from torchocc.options import SILHOUETTE_SLOPE
from torchocc.reference import heightfield_ao
from torchocc.thickness import CREASE_COSINE, extent_thickness, face_thickness

RADIUS = 1.0
CAP = 0.3 * RADIUS  # the default object_thickness (docs/bitmask.md, "Parameters")
PRESETS = {"ultra": dict(preset="ultra"), "high": dict(preset="high"), "2x64": dict(preset="high", steps=64)}


def thickness_of(g, crease, slope) -> torch.Tensor:
    """The prior of one variant (``crease=None``: the extent prior), in double precision."""
    z, k = g.depth.double(), g.intrinsics.double()
    valid = valid_depth(z)
    if crease is None:
        return extent_thickness(z, valid, k, CAP)
    return face_thickness(z, valid, k, prepare_normals(g.normal.double(), z, k), CAP, crease=crease, slope=slope)


def mae_bias(estimate: torch.Tensor, fr) -> dict:
    """MAE and bias of ``estimate`` against frame ``fr``'s Embree AO at RADIUS."""
    e = error_metrics(estimate, fr.reference(RADIUS), fr.mask)
    return dict(mae=e["mae"], bias=e["bias"])


def per_preset(frames, back, **options) -> dict:
    """``{preset: {scene: mae_bias}}`` of GTAO at each of PRESETS with ``options``; ``back(gbuffer)``
    (computed once per frame) the second layer it is given, or ``None``."""
    per = {p: {} for p in PRESETS}
    for fr in frames:
        g = fr.gbuffer
        layer = None if back is None else back(g)
        for p, opts in PRESETS.items():
            o = dict(opts)
            est = GTAO.preset(o.pop("preset"), radius=RADIUS, **options, **o)(g.depth, g.normal, g.intrinsics, back_depth=layer)
            per[p][fr.name] = mae_bias(est.visibility, fr)
    return per


def chosen(rows: list, procedural: list) -> list:
    """The faces rows of the lowest mean MAE on the procedural scenes over the presets of 32 steps
    or more per slice ("ultra", 2 x 64; the prior's use), ties to 1e-5 all listed."""
    def score(r):
        return round(sum(r["presets"][p][n]["mae"] for p in ("ultra", "2x64") for n in procedural) / (2 * len(procedural)), 5)

    faces = [r for r in rows if r["crease"] is not None]
    best = min(score(r) for r in faces)
    return [r["label"] for r in faces if score(r) == best]


def timings(width: int, height: int) -> dict:
    """Median seconds of each prior and of the "ultra" call with either, at ``width x height``."""
    import torch.utils.benchmark as tb

    from torchocc._kernel_texture import surface_texels
    from torchocc.evaluation import synthetic_inputs

    torch.set_grad_enabled(False)
    depth, normal, k, _ = synthetic_inputs(width, height)
    k = k.expand(1, 3, 3)  # (B,3,3), as gtao hands it on
    valid = valid_depth(depth)
    n = prepare_normals(normal, depth, k)

    def median(fn) -> float:
        fn()  # first call: compiles the kernel or fills the caches
        return tb.Timer(stmt="fn()", globals={"fn": fn}, num_threads=torch.get_num_threads()).blocked_autorange(min_run_time=3.0).median

    ultra = {m: GTAO.preset("ultra", radius=RADIUS, thickness_model=m) for m in ("extent", "faces")}
    # "high" as the library runs it (the faces without the silhouette bound) and with the extent
    high = {m: GTAO.preset("high", radius=RADIUS, thickness_model=m) for m in ("extent", "faces")}
    return {"size": [width, height],
            "extent, tensor ops": median(lambda: extent_thickness(depth, valid, k, CAP)),
            "extent, kernel texture (with the gradient planes)": median(lambda: surface_texels(depth, valid, k, CAP)),
            "gradient planes alone, kernel": median(lambda: surface_texels(depth, valid, k, None)),
            "faces, tensor ops": median(lambda: face_thickness(depth, valid, k, n, CAP)),
            "faces, kernel texture (with the gradient planes)": median(lambda: surface_texels(depth, valid, k, CAP, normal=n)),
            "faces without the silhouette bound, kernel texture": median(
                lambda: surface_texels(depth, valid, k, CAP, normal=n, slope=math.inf)),
            "high, extent": median(lambda: high["extent"](depth, normal, k)),
            "high, faces without the silhouette bound (the library's)": median(lambda: high["faces"](depth, normal, k)),
            "ultra, extent": median(lambda: ultra["extent"](depth, normal, k)),
            "ultra, faces": median(lambda: ultra["faces"](depth, normal, k))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--markdown-only", action="store_true", help="rewrite the .md from the .json in --out")
    parser.add_argument("--timings", action="store_true", help="add the 1080p timings to the .json in --out")
    args = parser.parse_args()
    if args.markdown_only or args.timings:
        import json
        from pathlib import Path

        result = json.loads((Path(args.out) / "thickness_prior_study.json").read_text())
        result["chosen"] = chosen(result["grid"], result["procedural"])
        if args.timings:
            result["timings_1080p"] = timings(1920, 1080)
            result["timings_machine"] = machine()
        write_report(args.out, "thickness_prior_study", result, markdown(result))
        return
    torch.set_grad_enabled(False)
    w, h, spp, mc_spp = (64, 48, 32, 16) if args.quick else (256, 192, 256, 64)
    names = ["plane", "slats", "mesh:spot"] if args.quick else scenes.names()
    frames = load_frames(names, w, h, spp=spp, seed=5)
    procedural = [f.name for f in frames if not f.name.startswith("mesh:")]
    grid = [(None, None)] + [(c, s) for c in ((0.5,) if args.quick else (0.3, 0.5, 0.7))
                             for s in ((8.0, math.inf) if args.quick else (4.0, 8.0, 16.0, math.inf))]
    rows = []
    for crease, slope in grid:
        label = "extent" if crease is None else f"faces, crease {crease}, slope {slope:g}"
        def back(g, crease=crease, slope=slope):
            return torch.where(valid_depth(g.depth), g.depth + thickness_of(g, crease, slope).float(), torch.zeros_like(g.depth))

        per = per_preset(frames, back)
        rows.append(dict(label=label, crease=crease, slope=slope, presets=per))
        print(label, {p: round(sum(v[n]["mae"] for n in procedural) / len(procedural), 4) for p, v in per.items()}, flush=True)
    # the library's own path, at its defaults
    library = {}
    for model in ("extent", "faces"):
        library[model] = per_preset(frames, None, thickness_model=model)
    # the floor: each prior's slabs traced
    floor = {}
    for label, crease, slope in (("extent", None, None), ("faces (library defaults)", CREASE_COSINE, SILHOUETTE_SLOPE),
                                 ("faces, no silhouette bound", CREASE_COSINE, math.inf)):
        floor[label] = {}
        for fr in frames:
            g = fr.gbuffer
            mc = heightfield_ao(g.depth, g.normal, g.intrinsics, radius=RADIUS, spp=mc_spp, seed=1,
                                thickness=thickness_of(g, crease, slope).float(), off_screen="extend")
            floor[label][fr.name] = mae_bias(mc, fr)
        print("floor", label, round(sum(v["mae"] for v in floor[label].values()) / len(frames), 4), flush=True)
    command = "python scripts/thickness_prior_study.py" + (" --quick" if args.quick else "") + f" --out {args.out}"
    result = dict(command=command, machine=machine(), size=[w, h], mesh_spp=spp, mc_spp=mc_spp, radius=RADIUS,
                  scenes=[f.name for f in frames], procedural=procedural, grid=rows, chosen=chosen(rows, procedural),
                  library_defaults=dict(crease=CREASE_COSINE, slope=SILHOUETTE_SLOPE), library=library, floor=floor)
    write_report(args.out, "thickness_prior_study", result, markdown(result))


def markdown(r: dict) -> str:
    names, proc = r["scenes"], r["procedural"]
    meshes = [n for n in names if n not in proc]

    def mean(per, which):
        return sum(per[n]["mae"] for n in which) / max(len(which), 1)

    def worst_bias(per, which):
        n = max(which, key=lambda n: abs(per[n]["bias"]))
        return f"{n} {per[n]['bias']:+.3f}"

    lines = [f"Command: `{r['command']}`; machine {r['machine']['platform']}, {r['machine']['threads']} threads, torch "
             f"{r['machine']['torch']}; {r['size'][0]}x{r['size'][1]}, R = {r['radius']}, no second depth layer, against "
             f"Embree ({r['mesh_spp']} rays per pixel). Procedural scenes tune, meshes held out.", "",
             "**The grid** (mean MAE over the procedural scenes | over the meshes; the largest |bias| of all scenes):", "",
             "| prior | " + " | ".join(r["grid"][0]["presets"]) + " |", "|---|" + "---|" * len(r["grid"][0]["presets"])]
    for row in r["grid"]:
        cells = [f"{mean(per, proc):.4f} \\| {mean(per, meshes):.4f} ({worst_bias(per, names)})" for per in row["presets"].values()]
        lines.append(f"| {row['label']} | " + " | ".join(cells) + " |")
    lines += ["", "Lowest mean MAE on the procedural scenes over \"ultra\" and 2 x 64 (the presets of 32 steps or more "
              f"per slice, where the prior is meant to be used; ties to 1e-5): **{'; '.join(r['chosen'])}**. The "
              f"library's defaults: crease {r['library_defaults']['crease']}, slope {r['library_defaults']['slope']:g}.", "",
              "**The library** (`thickness_model`; with the faces, \"high\" and 2 x 64 take the high preset's "
              "`silhouette_slope`, inf, and \"ultra\" the default, "
              f"{r['library_defaults']['slope']:g}), mean MAE and worst scene over all scenes:", "",
              "| model | " + " | ".join(r["library"]["extent"]) + " |", "|---|" + "---|" * len(r["library"]["extent"])]
    for model, per in r["library"].items():
        lines.append(f"| {model} | " + " | ".join(mean_and_worst(v, names).replace(" | ", " / ") for v in per.values()) + " |")
    lines += ["", f"**The floor**: the Monte Carlo of each prior's slabs ({r['mc_spp']} rays per pixel) against the mesh, "
              "mean MAE | worst scene:", "", "| prior | mean MAE | worst scene (MAE, bias) |", "|---|---|---|"]
    for label, per in r["floor"].items():
        lines.append(f"| {label} | {mean_and_worst(per, names)} |")
    if "timings_1080p" in r:
        t = r["timings_1080p"]
        lines += ["", f"**Cost** at {t['size'][0]}x{t['size'][1]} (`--timings`; the benchmark scene of bench_speed.py, "
                  f"float32, {r['timings_machine']['threads']} threads, median):", "", "| what | time |", "|---|---|"]
        lines += [f"| {key} | {value * 1000:.1f} ms |" for key, value in t.items() if key != "size"]
    lines += ["", "MAE (bias) per scene:", "", "| what | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, per in r["floor"].items():
        lines.append(f"| floor: {label} | " + mae_bias_cells(per, names) + " |")
    for model, per in r["library"].items():
        for p, v in per.items():
            lines.append(f"| {model} at {p} | " + mae_bias_cells(v, names) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
