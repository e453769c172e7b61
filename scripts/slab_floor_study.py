"""What the bitmask could reach with the slabs it is given: its error split into the slab model's own
(the depth buffer's slabs, traced exactly, against the mesh) and the estimator's (GTAO against those
traced slabs), on every built-in scene at R = 1.

    python scripts/slab_floor_study.py --out docs/results        # ~50 min on 2 cores
    python scripts/slab_floor_study.py --quick --out /tmp/sf       # smoke run

The bitmask reads the depth buffer as slabs: each pixel's surface with a back behind it, the second
depth layer's where the G-buffer has one, else the thickness estimated from the visible extent
(``torchocc.thickness.extent_thickness``, capped at the default 0.3 x R). ``heightfield_ao`` with the
same backs (``back_depth=``, ``thickness=``) marches cosine rays through those slabs every half pixel
(docs/ground_truth.md, "Slabs"), so it is what the model would give with every sample seen. Per scene
and thickness source this writes:

* **slabs vs mesh**: the Monte Carlo of the slabs against the Embree AO of the mesh, the error that no
  estimator of this model can remove (what neither layer shows, and thickness priors that are wrong);
* **GTAO vs slabs**: the "high" (2 x 16) and "ultra" (4 x 32) presets, with the extent thickness
  (which "ultra" no longer uses by default), against that Monte Carlo, the
  estimator's own error (steps that miss thin slabs, footprints, sectors);
* **GTAO vs mesh**, the sum as the other reports measure it.

The slabs' Monte Carlo continues the border's patches beyond the image (``off_screen="extend"``), as
GTAO's default does. The horizon model's counterpart is the heightfield Monte Carlo (``heightfield_ao``
without slabs, which lets a ray that leaves the image escape), in the same table. Both Monte Carlo references and the mesh's have noise: the "slabs, second seed" row is
the same Monte Carlo with another seed, against the first, so the noise floor is on the page.
Writes slab_floor_study.json and slab_floor_study.md.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import torch

from torchocc import GTAO, scenes
from torchocc.camera import valid_depth
from torchocc.evaluation import load_frames, machine, mae_bias_cells, mean_and_worst, write_report
from torchocc.metrics import error_metrics
from torchocc.reference import heightfield_ao
from torchocc.thickness import extent_thickness

RADIUS = 1.0
CAP = 0.3 * RADIUS  # the default object_thickness (docs/bitmask.md, "Parameters")


def slab_inputs(g, thickness: torch.Tensor, layer: bool) -> dict:
    """The backs the bitmask reads: the extent ``thickness`` everywhere, and the second layer where it has one."""
    out = dict(thickness=thickness, off_screen="extend")  # as GTAO's default continues the border
    if layer:
        out["back_depth"] = g.back_depth
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    torch.set_grad_enabled(False)
    w, h, spp, mc_spp = (64, 48, 32, 32) if args.quick else (256, 192, 256, 128)
    names = ["plane", "shelves"] if args.quick else scenes.names()
    frames = load_frames(names, w, h, spp=spp, seed=5)
    labels = [f.name for f in frames]
    rows = {}

    def add(key, name, est, ref, mask):
        e = error_metrics(est, ref, mask)
        rows.setdefault(key, {})[name] = dict(mae=e["mae"], bias=e["bias"])

    for fr in frames:
        g, mesh, mask = fr.gbuffer, fr.reference(RADIUS), fr.mask
        hf = heightfield_ao(g.depth, g.normal, g.intrinsics, radius=RADIUS, spp=mc_spp, seed=1)
        thickness = extent_thickness(g.depth.double(), valid_depth(g.depth), g.intrinsics.double(), CAP)
        add(("horizon", "floor"), fr.name, hf, mesh, mask)
        for preset in ("high", "ultra"):
            est = GTAO.preset(preset, radius=RADIUS, occlusion="horizon")(g.depth, g.normal, g.intrinsics).visibility
            add(("horizon", f"{preset} vs floor"), fr.name, est, hf, mask)
            add(("horizon", f"{preset} vs mesh"), fr.name, est, mesh, mask)
        for layer in (False, True):
            source = "second layer" if layer else "extent"
            if layer and g.back_depth is None:
                continue
            slabs = heightfield_ao(g.depth, g.normal, g.intrinsics, radius=RADIUS, spp=mc_spp, seed=1, **slab_inputs(g, thickness, layer))
            add((source, "floor"), fr.name, slabs, mesh, mask)
            if not layer:
                again = heightfield_ao(g.depth, g.normal, g.intrinsics, radius=RADIUS, spp=mc_spp, seed=2, **slab_inputs(g, thickness, layer))
                add((source, "second seed"), fr.name, again, slabs, mask)
            for preset in ("high", "ultra"):
                # the slabs traced are the extent's (or the layer's): the estimator reads the same ones
                # ("ultra" itself now estimates its thickness from the faces, docs/bitmask.md)
                est = GTAO.preset(preset, radius=RADIUS, occlusion="bitmask", thickness_model="extent")(
                    g.depth, g.normal, g.intrinsics, back_depth=g.back_depth if layer else None).visibility
                add((source, f"{preset} vs floor"), fr.name, est, slabs, mask)
                add((source, f"{preset} vs mesh"), fr.name, est, mesh, mask)
        print(fr.name, {f"{k[0]} {k[1]}": round(v[fr.name]["mae"], 4) for k, v in rows.items() if fr.name in v}, flush=True)

    command = "python scripts/slab_floor_study.py" + (" --quick" if args.quick else "") + f" --out {args.out}"
    result = dict(command=command, machine=machine(), size=[w, h], mesh_spp=spp, mc_spp=mc_spp, radius=RADIUS,
                  scenes=labels, rows=[dict(model=k[0], what=k[1], scenes=v) for k, v in rows.items()])
    write_report(args.out, "slab_floor_study", result, markdown(result))


WHAT = {"floor": "Monte Carlo of the model's surfaces vs mesh (the floor)", "second seed": "the same Monte Carlo, second seed, vs the first",
        "high vs floor": '"high" (2 x 16) vs the Monte Carlo', "ultra vs floor": '"ultra" (4 x 32, extent thickness) vs the Monte Carlo',
        "high vs mesh": '"high" vs mesh', "ultra vs mesh": '"ultra" vs mesh'}
MODEL = {"horizon": "horizon (heightfield)", "extent": "bitmask, extent thickness", "second layer": "bitmask, second layer"}


def markdown(r: dict) -> str:
    names = r["scenes"]
    lines = [f"Command: `{r['command']}`; machine {r['machine']['platform']}, {r['machine']['threads']} threads, torch "
             f"{r['machine']['torch']}; {r['size'][0]}x{r['size'][1]}, R = {r['radius']}, mesh AO from Embree "
             f"({r['mesh_spp']} rays per pixel), the depth buffer's Monte Carlo ({r['mc_spp']} rays per pixel, "
             "`heightfield_ao`, with the bitmask's backs for its rows). The floor rows are what the model's "
             "surfaces give when every ray is marched through them; the estimator rows are GTAO against that.", "",
             "| model | what | mean MAE | worst scene (MAE, bias) |", "|---|---|---|---|"]
    for row in r["rows"]:
        per = row["scenes"]
        lines.append(f"| {MODEL[row['model']]} | {WHAT[row['what']]} | {mean_and_worst(per, [n for n in names if n in per])} |")
    lines += ["", "MAE (bias) per scene:", "", "| model | what | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for row in r["rows"]:
        lines.append(f"| {MODEL[row['model']]} | {row['what']} | " + mae_bias_cells(row["scenes"], names, 4) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
