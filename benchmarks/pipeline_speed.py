"""Throughput of ``realy-build run``: scans per hour for the full pipeline with five rendered views.

Scans: synthetic raw scans of the HIFI3D template (``realy-build synth``, random frames and
scales, no texture: ``--shaded``), alternately of density 4 and 5 (167k and 261k vertices, 214k on
average). Runs, each on a new benchmark folder, the same scans:

1. ``--workers 2`` (a LocalCluster of two single-threaded processes): the throughput figure;
2. ``--workers 1``;
3. ``--no-dask``: the same tasks in one process, one after another (the plain loop): the Dask
   overhead is run 2 against run 3 (one worker, the same work, with and without Dask).

Per run: wall time from the command's start to its exit (cluster start, template and detector
loading, the report, everything), scans per hour, and the per-stage seconds (mean over subjects,
from report/summary.json). The detector's calibration for HIFI3D is made once before the runs
(cached, as on any machine after its first run).

Usage:
  .venv/bin/python benchmarks/pipeline_speed.py [--scans 4] [--runs 2,1,loop] [--work /tmp/realy_pipeline_speed]
      [--out results.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _machine import machine_info, write_results  # noqa: E402

BIN = ROOT / ".venv" / "bin"


def make_scans(realy_data: Path, work: Path, n: int) -> tuple[Path, Path, int]:
    """``n`` raw scans in ``work/scans`` and their units file; returns (scans, units, mean vertex count)."""
    scans, units = work / "scans", work / "units.txt"
    if scans.is_dir() and len(list(scans.glob("*.obj"))) == n and units.is_file():
        counts = [sum(1 for line in open(p, "rb") if line.startswith(b"v ")) for p in sorted(scans.glob("*.obj"))]
        return scans, units, int(sum(counts) / len(counts))
    shutil.rmtree(scans, ignore_errors=True)
    scans.mkdir(parents=True)
    lines, counts = [], []
    for density, seed in ((4, 1), (5, 2)):
        k = (n + (density == 4)) // 2
        if k == 0:
            continue
        synth = work / f"synth_d{density}"
        subprocess.run([str(BIN / "realy-build"), "synth", "--template", "hifi3d", "--realy-data", str(realy_data),
                        "--out", str(synth), "-n", str(k), "--density", str(density), "--seed", str(seed), "--quiet"],
                       check=True)
        for i in range(1, k + 1):
            name = f"d{density}_{i:03d}"
            shutil.copy(synth / "ground_truth" / str(i) / "scan_raw.obj", scans / f"{name}.obj")
            t = json.loads((synth / "ground_truth" / str(i) / "transform.json").read_text())
            lines.append(f"{name} {t['mm_per_unit'] / t['s']!r}")
            counts.append(sum(1 for line in open(scans / f"{name}.obj", "rb") if line.startswith(b"v ")))
    units.write_text("\n".join(lines) + "\n")
    return scans, units, int(sum(counts) / len(counts))


def warm_calibration(realy_data: Path) -> None:
    from realy_build.align import AlignSettings, template_targets
    from realy_build.data import load_template
    from realy_build.landmarks import get_detector

    det = get_detector("mediapipe")
    try:
        template_targets(load_template("hifi3d", realy_data), det, AlignSettings(shaded=True), None, None, print)
    finally:
        det.close()


def one_run(kind: str, scans: Path, units: Path, realy_data: Path, bench: Path) -> dict:
    shutil.rmtree(bench, ignore_errors=True)
    cmd = [str(BIN / "realy-build"), "run", "--scans", str(scans), "--realy-data", str(realy_data),
           "--out", str(bench), "--shaded", "--scan-unit-mm", str(units), "--quiet"]
    cmd += ["--no-dask"] if kind == "loop" else ["--workers", kind]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{kind}: exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")
    summary = json.loads((bench / "report" / "summary.json").read_text())
    subjects = [s for s in summary["subjects"] if s["status"] == "built"]
    stages = {st: round(sum(s["seconds"].get(st, 0.0) for s in subjects) / len(subjects), 2)
              for st in ("align", "wrap", "masks", "render")}
    return {"run": kind, "subjects": len(subjects), "wall_s": round(wall, 1),
            "scans_per_hour": round(3600 * len(subjects) / wall, 1), "stage_mean_s": stages,
            "stage_sum_per_subject_s": round(sum(stages.values()), 1),
            "wrap_error_mm_mean": round(sum(s["wrap"]["wrap_error_mm"] for s in subjects) / len(subjects), 4)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=4)
    ap.add_argument("--runs", default="2,1,loop", help="comma-separated: worker counts and/or 'loop'")
    ap.add_argument("--realy-data", type=Path, default=Path(os.environ.get("REALY_DATA", ROOT.parent / "shared" /
                                                                           "anchors" / "realy_data")))
    ap.add_argument("--work", type=Path, default=Path("/tmp/realy_pipeline_speed"))
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    info = machine_info(("dask", "distributed", "bpy", "mediapipe"))
    scans, units, mean_v = make_scans(args.realy_data, args.work, args.scans)
    warm_calibration(args.realy_data)
    print(f"{args.scans} scans, {mean_v} vertices on average", flush=True)
    rows = []
    for kind in args.runs.split(","):
        row = one_run(kind, scans, units, args.realy_data, args.work / f"bench_{kind}")
        rows.append(row)
        print(json.dumps(row), flush=True)
    by = {r["run"]: r for r in rows}
    res = {"machine": info, "scans": args.scans, "mean_vertices": mean_v, "runs": rows}
    if "1" in by and "loop" in by:
        res["dask_overhead"] = round(by["1"]["wall_s"] / by["loop"]["wall_s"] - 1, 4)
        print(f"Dask overhead (1 worker against the plain loop): {100 * res['dask_overhead']:+.1f} %")
    if "2" in by and "1" in by:
        res["speedup_2_vs_1"] = round(by["1"]["wall_s"] / by["2"]["wall_s"], 3)
        print(f"2 workers against 1: x{res['speedup_2_vs_1']}")
    if args.out:
        write_results(args.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
