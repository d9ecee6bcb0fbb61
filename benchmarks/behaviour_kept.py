"""Behaviour kept across a restructuring: the same commands run with an older checkout and with this
one, outputs compared.

    python benchmarks/behaviour_kept.py --old /tmp/base      # a `git worktree add /tmp/base <commit>`

Each side runs, with this venv's Python and ``PYTHONPATH`` set to its checkout (the old side may
use the import name ``eval`` or ``realy_eval``; it is only run through its CLIs):

1. ``realy-build synth --template hifi3d -n 2 --seed 5 --density 1 --predictions P``: every file
   compared byte for byte (JSON files are compared after mapping renamed keys, without "made_by"
   and paths);
2. ``realy-build wrap`` of subject 1's scan with its keypoints as landmarks: the largest vertex
   difference of ``retopo.obj`` in mm and the wrap errors;
3. ``realy-render`` of that scan at 64 x 64 with 1 sample: the cameras (K, R, t, size) of every view;
4. ``realy-build demo``: the evaluation tables it prints, line by line.

Prints a report and exits 1 when the synth data files, the cameras or the tables differ.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REALY_DATA = ROOT.parent / "shared" / "anchors" / "realy_data"
RENAMED = {"metrical_scale": "mm_per_unit", "scale_mm": "mm_per_unit", "mesh_unit_mm": "mm_per_unit",
           "units_mm": "mm_per_unit", "scan_unit_mm": "scan_mm_per_unit"}


def run_side(code: Path, out: Path) -> dict:
    """Run the four commands with the checkout ``code``; returns their exit codes."""
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(code), "REALY_CACHE": str(out / "cache")}
    build = [sys.executable, "-c", "import sys, realy_build.cli as c; sys.exit(c.main(sys.argv[1:]))"]
    render = [sys.executable, "-c", "import sys, realy_build.render as r; sys.exit(r.main(sys.argv[1:]))"]
    synth = out / "synth"
    cmds = {
        "synth": build + ["synth", "--template", "hifi3d", "--realy-data", str(REALY_DATA), "--out", str(synth),
                          "-n", "2", "--seed", "5", "--density", "1", "--predictions", str(out / "pred"), "--quiet"],
    }
    codes = {}
    for name, cmd in cmds.items():
        codes[name] = _run(cmd, env, out / f"{name}.log")
    mm = (synth / "metrical_scale.txt").read_text().split()[0]
    scan = synth / "ground_truth" / "1" / "scan.obj"
    more = {
        "wrap": build + ["wrap", "--scan", str(scan),
                         "--scan-landmarks", str(synth / "REALY_HIFI3D_keypoints" / "1.obj"),
                         "--template", "hifi3d", "--realy-data", str(REALY_DATA), "--out", str(out / "wrap"),
                         "--mm-per-unit", mm],
        "render": render + ["--mesh", str(scan), "--out", str(out / "render"), "--config", "realy",
                            *sum((["--set", s] for s in ("image.width=64", "image.height=64", "camera.fx=160",
                                                         "camera.fy=160", "camera.cx=32", "camera.cy=32",
                                                         "cycles.samples=1")), [])],
        "demo": build + ["demo", "--out", str(out / "demo")],
    }
    for name, cmd in more.items():
        codes[name] = _run(cmd, env, out / f"{name}.log")
    return codes


def _run(cmd: list[str], env: dict, log: Path) -> int:
    with open(log, "w") as fh:
        return subprocess.run(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, cwd=log.parent).returncode


def _json_normalised(path: Path, root: Path):
    def walk(x):
        if isinstance(x, dict):
            return {RENAMED.get(k, k): walk(v) for k, v in x.items() if k != "made_by"}
        if isinstance(x, list):
            return [walk(v) for v in x]
        if isinstance(x, str):
            for old, new in RENAMED.items():
                x = re.sub(rf"\b{old}\b", new, x)
            return x.replace(str(root), "ROOT")
        return x
    return walk(json.loads(path.read_text()))


def compare_synth(a: Path, b: Path) -> dict:
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    same, differ, json_same, json_differ, figures = 0, [], 0, [], []
    for rel in files:
        pa, pb = a / rel, b / rel
        if not pb.is_file():
            differ.append(f"{rel} (missing)")
        elif rel.suffix == ".json":
            ok = _json_normalised(pa, a.parent) == _json_normalised(pb, b.parent)
            json_same += ok
            if not ok:
                json_differ.append(str(rel))
        elif rel.suffix == ".png":
            figures.append(str(rel))  # figures: drawn by matplotlib, not data
        elif hashlib.sha256(pa.read_bytes()).digest() == hashlib.sha256(pb.read_bytes()).digest():
            same += 1
        else:
            differ.append(str(rel))
    return {"data_files_identical": same, "data_files_differing": differ, "json_equal_after_renames": json_same,
            "json_differing": json_differ, "figures_not_compared": figures}


def _obj_vertices(path: Path) -> np.ndarray:
    return np.array([ln.split()[1:4] for ln in path.read_text().splitlines() if ln.startswith("v ")], dtype=float)


def compare_wrap(a: Path, b: Path, mm_per_unit: float) -> dict:
    d = np.linalg.norm(_obj_vertices(a / "retopo.obj") - _obj_vertices(b / "retopo.obj"), axis=1) * mm_per_unit
    ra, rb = (json.loads((p / "wrap_report.json").read_text()) for p in (a, b))
    return {"retopo_max_diff_mm": float(d.max()), "retopo_median_diff_mm": float(np.median(d)),
            "wrap_error_mm": [ra["wrap_error_mm"], rb["wrap_error_mm"]]}


def compare_cameras(a: Path, b: Path) -> dict:
    va, vb = (json.loads((p / "views.json").read_text())["views"] for p in (a, b))
    worst = 0.0
    for x, y in zip(va, vb, strict=True):
        for k in ("K", "R", "t"):
            worst = max(worst, float(np.abs(np.array(x[k]) - np.array(y[k])).max()))
        if (x["width"], x["height"]) != (y["width"], y["height"]):
            worst = float("inf")
    return {"views": len(va), "max_abs_difference": worst}


def _tables(log: Path) -> list[str]:
    keep = re.compile(r"^(REALY evaluation|\s+nose|mean|median|std|== method)")
    return [ln.rstrip() for ln in log.read_text().splitlines() if keep.match(ln)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old", type=Path, required=True, help="the older checkout (e.g. a git worktree)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/realy_behaviour_kept"), help="work folder")
    ap.add_argument("--reuse", action="store_true", help="compare outputs already in --work")
    ap.add_argument("--out", type=Path, help="write the report as JSON here")
    args = ap.parse_args(argv)
    sides = {"old": args.old.resolve(), "new": ROOT}
    codes = {}
    if not args.reuse:
        for name, code in sides.items():
            print(f"behaviour_kept: running the {name} checkout ({code})", flush=True)
            codes[name] = run_side(code, args.work / name)
    old, new = args.work / "old", args.work / "new"
    mm = float((old / "synth" / "metrical_scale.txt").read_text().split()[0])
    report = {
        "exit_codes": codes,
        "synth": compare_synth(old / "synth", new / "synth") | {
            "predictions": compare_synth(old / "pred", new / "pred")["data_files_differing"]},
        "wrap": compare_wrap(old / "wrap", new / "wrap", mm),
        "render_cameras": compare_cameras(old / "render", new / "render"),
    }
    ta, tb = _tables(old / "demo.log"), _tables(new / "demo.log")
    report["demo_tables"] = {"lines": len(ta), "identical": ta == tb}
    print(json.dumps(report, indent=1))
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))
    ok = (not report["synth"]["data_files_differing"] and not report["synth"]["predictions"]
          and report["render_cameras"]["max_abs_difference"] == 0 and report["demo_tables"]["identical"]
          and all(c == 0 for side in codes.values() for c in side.values()))
    print("behaviour kept: " + ("yes" if ok else "NO"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
