"""The paper's region-replacement experiment (Tables 3 and 4) on synthetic subjects.

For every subject A (B = the next subject) and every region, A's S_L gets that region from B and
is evaluated against A's scan (eval/replacement.py). Prints, per replaced region, the bICP error
of every region, and the alignment and correspondence errors of gICP, rICP and bICP (mm, means
over subjects and the four regions), then checks the acceptance criteria. Two variants: B's
region as it is in the common template frame (the default, used by the tests), and B's region
first fitted rigidly onto A's (shape change only).

Usage: python benchmarks/region_replacement.py [--subjects 5] [--seed 3] [--density 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from realy_build.replacement import format_table, run_experiment  # noqa: E402
from realy_eval.pipeline import load_topology  # noqa: E402
from realy_eval.protocol import PROTOCOLS, REGIONS  # noqa: E402


def criteria(rows) -> list[str]:
    out = []
    for rep in REGIONS:
        sel = [r for r in rows if r.replaced == rep]
        err = {g: float(np.mean([r.errors_mm["bICP"][g] for r in sel])) for g in REGIONS}
        others = np.mean([err[g] for g in REGIONS if g != rep])
        al = {m: float(np.mean([r.mean("alignment_mm", m) for r in sel])) for m in ("gICP", "rICP")}
        co = {m: float(np.mean([r.mean("correspondence_mm", m) for r in sel])) for m in ("gICP", "rICP", "bICP")}
        out.append(f"{rep:9s} largest: {err[rep] == max(err.values())!s:5s}  ratio to others {err[rep] / others:4.2f} "
                   f"(>= 2)  align rICP < gICP: {al['rICP'] < al['gICP']!s:5s}  corr gICP > rICP: "
                   f"{co['gICP'] > co['rICP']!s:5s}  corr bICP / rICP {co['bICP'] / co['rICP']:.3f} (<= 1.02)")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--realy-data", type=Path, default=ROOT.parent / "shared" / "anchors" / "realy_data")
    ap.add_argument("--work", type=Path, default=Path("/tmp/realy_region_replacement"))
    ap.add_argument("--subjects", type=int, default=5)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--density", type=int, default=2)
    ap.add_argument("--protocol", choices=sorted(PROTOCOLS), default="realy")
    ap.add_argument("--out", type=Path, default=None, help="write all numbers as JSON here")
    args = ap.parse_args(argv)
    if not (args.realy_data / "HIFI3D.obj").is_file():
        print(f"region_replacement: no HIFI3D.obj in {args.realy_data}; pass --realy-data", file=sys.stderr)
        return 2
    from realy_build.cli import main as build_main
    from realy_build.synth import has_default_shape_model
    from realy_build.template_masks import load_template_masks

    bench = args.work / f"bench_n{args.subjects}_s{args.seed}_d{args.density}"
    if not has_default_shape_model(bench):
        assert build_main(["synth", "--template", "hifi3d", "--realy-data", str(args.realy_data), "--out", str(bench),
                           "-n", str(args.subjects), "--seed", str(args.seed), "--density", str(args.density),
                           "--quiet"]) == 0
    topology = load_topology("HIFI3D", args.realy_data)
    masks = load_template_masks(bench / "template_masks", topology.mesh.n_vertices, faces=topology.mesh.faces)
    report = {}
    for variant, align in (("common frame", False), ("rigidly fitted", True)):
        t0 = time.perf_counter()
        rows = run_experiment(bench, topology, masks, PROTOCOLS[args.protocol], align_swapped=align)
        print(f"\n### replaced region: {variant} ({args.protocol} protocol, {args.subjects} subjects, "
              f"{time.perf_counter() - t0:.0f} s)\n")
        print(format_table(rows))
        print("\n".join(criteria(rows)))
        report[variant] = [{"subject": r.subject, "replaced": r.replaced, "errors_mm": r.errors_mm,
                            "alignment_mm": r.alignment_mm, "correspondence_mm": r.correspondence_mm} for r in rows]
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
