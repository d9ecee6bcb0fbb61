"""The public REALY code on a benchmark that ``realy-build run`` built, against ``realy-eval``.

Evaluates one prediction set (HIFI3D topology, files ``<id>.obj``) on a built benchmark BENCH
(REALY_HIFI3D_keypoints/, REALY_scan_region/, metrical_scale.txt) with ``realy-eval --protocol
realy`` and with the official ``main.py`` (github czh-98/REALY; see benchmarks/compare_official.py
for how it is run and what it needs), and prints per subject and region both numbers and their
relative difference. Exit code 0 when every |difference| <= --tolerance percent (or the official
code is not there: skipped), 1 otherwise.

Usage:
  .venv/bin/python benchmarks/pipeline_official.py --bench BENCH --prediction DIR [--work /tmp/realy_pipeline_official]
      [--official-root /tmp/official/REALY] [--official-python /tmp/official/venv/bin/python] [--out results.json]
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import compare_official as co  # noqa: E402
import parity_case as pc  # noqa: E402
from _machine import machine_info, write_results  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", type=Path, required=True)
    ap.add_argument("--prediction", type=Path, required=True)
    ap.add_argument("--realy-data", type=Path, default=pc.REALY_DATA)
    ap.add_argument("--work", type=Path, default=Path("/tmp/realy_pipeline_official"))
    ap.add_argument("--official-root", type=Path, default=co.DEFAULT_OFFICIAL_ROOT)
    ap.add_argument("--official-python", type=Path, default=co.DEFAULT_OFFICIAL_PYTHON)
    ap.add_argument("--tolerance", type=float, default=1.0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    missing = co.official_missing(args.official_root, args.official_python)
    if missing:
        print(f"skipped: {missing}")
        return 0
    args.work.mkdir(parents=True, exist_ok=True)
    # the official code evaluates every prediction it finds against line <id> of the scale file
    pred = args.work / "predictions"
    shutil.rmtree(pred, ignore_errors=True)
    pred.mkdir()
    for p in sorted(args.prediction.glob("*.obj")):
        if (args.bench / "REALY_HIFI3D_keypoints" / f"{p.stem.split('_')[0]}.obj").is_file():
            shutil.copy(p, pred / p.name)
    ours = co.run_ours("HIFI3D", args.bench, pred, args.realy_data, args.work / "ours")
    fingerprints = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(pred.glob("*.obj"))}
    official = co.run_official("HIFI3D", args.bench, pred, args.official_root, args.official_python,
                               args.work / "official", fingerprints, reuse=False)
    rows, worst = [], 0.0
    print(f"{'subject':8s} {'region':9s} {'official':>10s} {'ours':>10s} {'diff %':>8s}")
    for subject, regions in sorted(official["errors_mm"].items(), key=lambda kv: int(kv[0])):
        for region, off in regions.items():
            our = ours["errors_mm"][subject][region]
            diff = 100 * (our - off) / off
            worst = max(worst, abs(diff))
            rows.append({"subject": subject, "region": region, "official": off, "ours": our, "diff_pct": diff})
            print(f"{subject:8s} {region:9s} {off:10.5f} {our:10.5f} {diff:+8.4f}")
    print(f"largest |difference| {worst:.4f} % over {len(rows)} numbers (tolerance {args.tolerance} %); official "
          f"{official['wall_seconds']:.0f} s, ours {ours['wall_seconds']:.0f} s")
    write_results(args.out, {"machine": machine_info(("numpy", "scipy")), "bench": str(args.bench),
                             "prediction": str(args.prediction), "rows": rows, "max_abs_diff_pct": worst,
                             "official_seconds": official["wall_seconds"], "ours_seconds": ours["wall_seconds"]})
    return 0 if worst <= args.tolerance else 1


if __name__ == "__main__":
    sys.exit(main())
