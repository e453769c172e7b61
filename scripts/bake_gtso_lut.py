"""Bake the GTSO tables shipped in torchocc/data/gtso_tables.npz (deterministic, torch only).

    python scripts/bake_gtso_lut.py            # ~3 min on 2 cores; prints the file's sha256

Tables, all float16: the cone/lobe specular occlusion for the real view S(r, θ_v, β, cos α_v)
(16 x 16 x 32 x 32, method cone_lobe), the paper's normal-incidence one S(cos α_v, β, r) (32^3,
method cone_lobe_3d) and the split-sum environment BRDF (A, B)(n·v, r) (32^2). After a bake,
copy the printed sha256 into torchocc/gtso.py (TABLE_SHA256); tests/test_gtso.py checks the
shipped file against it.
"""

from __future__ import annotations

import argparse
import time

from torchocc.gtso import TABLE_FILE
from torchocc.gtso_bake import bake_cone_lobe, bake_cone_lobe_view, bake_env_brdf, save_tables


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=32, help="points per axis of the 3-D table and the env BRDF")
    parser.add_argument("--lobe-samples", type=int, default=1 << 18, help="lobe samples per roughness (3-D table)")
    parser.add_argument("--view-samples", type=int, default=1 << 17, help="lobe samples per (roughness, view angle)")
    parser.add_argument("--env-samples", type=int, default=1 << 14)
    parser.add_argument("--out", default=str(TABLE_FILE))
    args = parser.parse_args()
    start = time.perf_counter()
    view = bake_cone_lobe_view(samples=args.view_samples)
    lobe = bake_cone_lobe(args.size, args.lobe_samples)
    env = bake_env_brdf(args.size, args.env_samples)
    digest = save_tables(args.out, view, lobe, env)
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s; sha256 {digest}")


if __name__ == "__main__":
    main()
