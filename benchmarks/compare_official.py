#!/usr/bin/env python
"""Compare ``realy-eval --protocol realy`` with the official REALY code on the same synthetic inputs.

Builds (or reuses, --bench) a synthetic REALY benchmark and predictions in several topologies
(benchmarks/parity_case.py), runs our ``realy-eval --protocol realy`` and the official
``main.py`` (github czh-98/REALY, run from its own root as its README says) on the same REALY
layout, metrical scales and prediction files, parses both REALY_error.txt files and reports,
per topology, subject and region: official, ours and the relative difference
100 * (ours - official) / official, with the largest |difference| per topology and the wall time
of each side.

The official code is NOT part of this project: point --official-root at a runnable copy (with
--official-python its interpreter). When it is not there the script says so and exits 0.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import parity_case as pc  # noqa: E402

DEFAULT_WORK = Path("/tmp/realy_compare")
DEFAULT_OFFICIAL_ROOT = Path("/tmp/official/REALY")
DEFAULT_OFFICIAL_PYTHON = Path("/tmp/official/venv/bin/python")

EPILOG = """\
what it does
  1. benchmark   realy-build synth --template hifi3d -n N --seed S --density D into WORK/bench
                 (or --bench ROOT: an existing synthetic benchmark; its first N subjects, all if -n is not given)
  2. predictions WORK/predictions/<T>/<id>.obj for every topology T:
                   HIFI3D  perturbed S_L of each subject in a random frame (realy_build.synth.make_sample_predictions)
                   other   the topology's mean shape <realy-data>/<T>.obj under a seeded random similarity
  3. ours        <venv>/bin/realy-eval --protocol realy --template_topology T --template_dir <realy-data>
                 -> WORK/ours/<T>/REALY_error.txt (+ results.json with per-subject seconds)
  4. official    cd <official-root> && <official-python> main.py --template_topology T ...
                 -> WORK/official/<T>/REALY_error.txt (+ official.log); per-subject time from the
                 timestamps of region_align_save/<subject>/error_cheek.obj, the subject's last output
                 (the first subject's time includes the interpreter start-up)
  5. report      markdown table on stdout and in --markdown; all numbers in --out (JSON)

exit status
  0  every |relative difference| <= --tolerance (or the official code is not present: skipped)
  1  some |relative difference| > --tolerance
  2  a run failed or a subject is missing from a REALY_error.txt

examples
  .venv/bin/python benchmarks/compare_official.py
  .venv/bin/python benchmarks/compare_official.py -n 1 --topologies HIFI3D
  .venv/bin/python benchmarks/compare_official.py --bench /tmp/realy_compare/bench --reuse-official
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="compare_official.py", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG)
    p.add_argument("--bench", type=Path, metavar="ROOT",
                   help="reuse this synthetic benchmark (made by realy-build synth) instead of building one")
    p.add_argument("--work", type=Path, default=DEFAULT_WORK, metavar="DIR",
                   help="working folder: bench/, predictions/, ours/, official/ (default: %(default)s)")
    p.add_argument("-n", "--subjects", type=int, default=None, metavar="N",
                   help=f"number of subjects (default: {pc.N_SUBJECTS}; with --bench: all of the benchmark's)")
    p.add_argument("--seed", type=int, default=pc.SEED, metavar="S",
                   help="seed of the benchmark and of the predictions (default: %(default)s)")
    p.add_argument("--density", type=int, default=pc.DENSITY, metavar="D",
                   help="scan density of the synthetic benchmark (default: %(default)s)")
    p.add_argument("--topologies", default=",".join(pc.TOPOLOGIES), metavar="T[,T...]",
                   help="prediction topologies; each needs <T>.obj/.txt in --realy-data and in the official "
                        "data/ folder (default: %(default)s)")
    p.add_argument("--realy-data", type=Path, default=pc.REALY_DATA, metavar="DIR",
                   help="REALY's public data/ folder for our side (default: %(default)s)")
    p.add_argument("--official-root", type=Path, default=DEFAULT_OFFICIAL_ROOT, metavar="DIR",
                   help="runnable copy of github czh-98/REALY (main.py, utils/, data/) (default: %(default)s)")
    p.add_argument("--official-python", type=Path, default=DEFAULT_OFFICIAL_PYTHON, metavar="PY",
                   help="Python interpreter with the official code's dependencies (default: %(default)s)")
    p.add_argument("--out", type=Path, default=DEFAULT_WORK / "compare.json", metavar="JSON",
                   help="where to write all numbers as JSON (default: %(default)s)")
    p.add_argument("--markdown", type=Path, default=None, metavar="MD",
                   help="where to write the markdown report (default: --out with the suffix .md)")
    p.add_argument("--tolerance", type=float, default=1.0, metavar="PCT",
                   help="largest allowed |relative difference| in percent (default: %(default)s)")
    p.add_argument("--reuse-official", action="store_true",
                   help="do not rerun the official code for a topology whose earlier results in WORK/official/<T> "
                        "were made from byte-identical inputs (checked by SHA-256)")
    return p


# ------------------------------------------------------------------------------------ helpers


def git_blob_sha1(path: Path) -> str:
    data = path.read_bytes()
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


def official_missing(root: Path, python: Path) -> str | None:
    if not (root / "main.py").is_file() or not (root / "utils").is_dir():
        return f"official REALY code not found at {root} (no main.py / utils/)"
    if not python.is_file() or not os.access(python, os.X_OK):
        return f"official Python interpreter not found: {python}"
    return None


def realy_eval_command() -> list[str]:
    exe = Path(sys.executable).parent / "realy-eval"
    if exe.is_file():
        return [str(exe)]
    return [sys.executable, "-c", "import sys; from realy_eval.cli import main; sys.exit(main())"]


def run_logged(cmd: list[str], cwd: Path | None, log: Path) -> tuple[int, float, float]:
    """Run ``cmd`` with stdout+stderr into ``log``; returns (exit code, start epoch, wall seconds)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as fh:
        fh.write("$ " + " ".join(cmd) + (f"\n(cwd {cwd})" if cwd else "") + "\n")
        fh.flush()
        start_epoch = time.time()
        t0 = time.perf_counter()
        rc = subprocess.call(cmd, cwd=cwd, stdout=fh, stderr=subprocess.STDOUT)
        wall = time.perf_counter() - t0
    return rc, start_epoch, wall


def clear_dir(folder: Path) -> None:
    import shutil

    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)


# ---------------------------------------------------------------------------------- the sides


def run_ours(topo: str, root: Path, pred: Path, realy_data: Path, save: Path) -> dict:
    clear_dir(save)
    cmd = realy_eval_command() + [
        "--REALY_HIFI3D_keypoints", str(root / pc.KEYPOINT_DIR), "--REALY_scan_region", str(root / pc.REGION_DIR),
        "--prediction", str(pred), "--template_topology", topo, "--template_dir", str(realy_data),
        "--scale_path", str(root / pc.SCALE_FILE), "--save", str(save), "--protocol", "realy",
        "--workers", "1", "--no_plots", "--quiet"]
    rc, _, wall = run_logged(cmd, None, save / "ours.log")
    per_subject = {}
    if (save / "results.json").is_file():
        per_subject = {s["subject"]: s["seconds"] for s in json.loads((save / "results.json").read_text())["subjects"]}
    errors = pc.parse_realy_error(save / "REALY_error.txt") if (save / "REALY_error.txt").is_file() else {}
    return {"exit_code": rc, "wall_seconds": wall, "subject_seconds": per_subject, "errors_mm": errors,
            "save": str(save), "command": cmd}


def run_official(topo: str, root: Path, pred: Path, official_root: Path, python: Path, save: Path,
                 fingerprints: dict[str, str], reuse: bool) -> dict:
    stamp = save / "inputs.json"
    if reuse and stamp.is_file() and (save / "REALY_error.txt").is_file():
        old = json.loads(stamp.read_text())
        errors = pc.parse_realy_error(save / "REALY_error.txt")
        if old.get("fingerprints") == fingerprints and set(errors) >= set(fingerprints):
            res = old["result"]
            res["errors_mm"] = errors
            res["reused"] = True
            return res
    clear_dir(save)
    cmd = [str(python), "main.py", "--REALY_HIFI3D_keypoints", str((root / pc.KEYPOINT_DIR).resolve()),
           "--REALY_scan_region", str((root / pc.REGION_DIR).resolve()), "--prediction", str(pred.resolve()),
           "--template_topology", topo, "--scale_path", str((root / pc.SCALE_FILE).resolve()),
           "--save", str(save.resolve())]
    rc, start, wall = run_logged(cmd, official_root, save / "official.log")
    errors = pc.parse_realy_error(save / "REALY_error.txt") if (save / "REALY_error.txt").is_file() else {}
    per_subject, prev = {}, start
    for subject in errors:  # REALY_error.txt is written in evaluation order
        last = save / "region_align_save" / subject / "error_cheek.obj"
        if last.is_file():
            t = last.stat().st_mtime
            per_subject[subject] = round(t - prev, 3)
            prev = t
    res = {"exit_code": rc, "wall_seconds": wall, "subject_seconds": per_subject, "errors_mm": errors,
           "save": str(save), "command": cmd, "cwd": str(official_root), "reused": False}
    if rc == 0:
        stamp.write_text(json.dumps({"fingerprints": fingerprints, "result": res}, indent=1) + "\n")
    return res


# -------------------------------------------------------------------------------------- report


def compare(topo_results: dict, tolerance: float) -> tuple[list[dict], dict, list[str]]:
    rows, per_topo, problems = [], {}, []
    for topo, res in topo_results.items():
        off, ours = res["official"]["errors_mm"], res["ours"]["errors_mm"]
        worst = 0.0
        for sid in res["subjects"]:
            if sid not in off or sid not in ours:
                problems.append(f"{topo}: subject {sid} missing from the "
                                f"{'official' if sid not in off else 'our'} REALY_error.txt")
                continue
            for region in pc.REGIONS:
                o, u = off[sid][region], ours[sid][region]
                rel = 100.0 * (u - o) / o if o != 0 else float("inf")
                worst = max(worst, abs(rel))
                rows.append({"topology": topo, "subject": sid, "region": region, "official_mm": o, "ours_mm": u,
                             "rel_diff_pct": rel, "within_tolerance": abs(rel) <= tolerance})
        per_topo[topo] = {"max_abs_rel_diff_pct": worst, "within_tolerance": worst <= tolerance}
    return rows, per_topo, problems


def _secs(d: dict) -> str:
    return ", ".join(f"{k}: {v:.1f}" for k, v in d.items()) or "-"


def markdown(report: dict) -> str:
    tol = report["tolerance_pct"]
    out = [f"# realy-eval --protocol realy vs official REALY ({report['date']})", "",
           f"Benchmark `{report['bench']}` (seed {report['seed']}, density {report['density']}, subjects "
           f"{', '.join(report['subjects'])}); tolerance {tol} %. Errors in mm; "
           "rel. diff = 100 (ours - official) / official.", "",
           "| topology | subject | region | official | ours | rel. diff % |",
           "|---|---|---|---:|---:|---:|"]
    for r in report["rows"]:
        flag = "" if r["within_tolerance"] else " **>tol**"
        out.append(f"| {r['topology']} | {r['subject']} | {r['region']} | {r['official_mm']:.7f} | "
                   f"{r['ours_mm']:.7f} | {r['rel_diff_pct']:+.4f}{flag} |")
    out += ["", "| topology | max abs rel. diff % | official wall s | ours wall s | official s/subject | "
                "ours s/subject |", "|---|---:|---:|---:|---|---|"]
    for topo, t in report["per_topology"].items():
        res = report["runs"][topo]
        off, ours = res["official"], res["ours"]
        reused = " (reused)" if off.get("reused") else ""
        out.append(f"| {topo} | {t['max_abs_rel_diff_pct']:.4f} | {off['wall_seconds']:.1f}{reused} | "
                   f"{ours['wall_seconds']:.1f} | {_secs(off['subject_seconds'])} | {_secs(ours['subject_seconds'])} |")
    tot_off = sum(r["official"]["wall_seconds"] for r in report["runs"].values())
    tot_ours = sum(r["ours"]["wall_seconds"] for r in report["runs"].values())
    out += ["", f"Total wall time: official {tot_off:.1f} s, ours {tot_ours:.1f} s. Official per-subject times are "
                "differences of output timestamps (the first includes interpreter start-up); ours are the "
                "per-subject evaluation times of results.json (without start-up and file writing)."]
    if report["problems"]:
        out += ["", "Problems:", *(f"- {p}" for p in report["problems"])]
    verdict = "PASS" if report["ok"] else "FAIL"
    out += ["", f"**{verdict}**: overall max |rel. diff| = {report['max_abs_rel_diff_pct']:.4f} % (tolerance {tol} %)."]
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    topologies = [t.strip() for t in args.topologies.split(",") if t.strip()]
    why = official_missing(args.official_root, args.official_python)
    if why:
        print(f"compare_official: skipped: {why}")
        return 0
    usable = []
    for topo in topologies:
        missing = [str(f) for f in (args.official_root / "data" / f"{topo}.obj",
                                    args.official_root / "data" / f"{topo}.txt",
                                    args.realy_data / f"{topo}.obj", args.realy_data / f"{topo}.txt")
                   if not f.is_file()]
        if missing:
            print(f"compare_official: topology {topo} skipped: missing {', '.join(missing)}", file=sys.stderr)
        else:
            usable.append(topo)
    if not usable:
        print("compare_official: skipped: no usable topology")
        return 0
    if "HIFI3D" not in usable and args.bench is None and not (args.realy_data / "HIFI3D.obj").is_file():
        print("compare_official: skipped: the synthetic benchmark needs HIFI3D in --realy-data")
        return 0

    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    n = args.subjects if (args.subjects is not None or args.bench is not None) else pc.N_SUBJECTS
    # the synthetic case depends on these files (the region masks are generated from the template)
    project_files = {str(f.relative_to(pc.REPO)): hashlib.sha256(f.read_bytes()).hexdigest()
                     for f in (*sorted((pc.REPO / "realy_build" / "synth").glob("*.py")),
                               pc.REPO / "realy_build" / "template_masks.py",
                               Path(__file__).resolve().parent / "parity_case.py")}
    t0 = time.perf_counter()
    root, ids, pred_dirs = pc.build_case(work, n, usable, args.seed, args.density, args.realy_data, bench=args.bench)
    t_inputs = time.perf_counter() - t0
    print(f"inputs: benchmark {root} ({len(ids)} subjects), predictions in {work / 'predictions'} "
          f"({t_inputs:.1f} s)", file=sys.stderr)

    runs, topo_files = {}, {}
    for topo in usable:
        pred = pred_dirs[topo]
        fps = {sid: pc.subject_fingerprint(root, pred / f"{sid}.obj", sid) for sid in ids}
        topo_files[topo] = {ext: {"ours": md5(args.realy_data / f"{topo}.{ext}"),
                                  "official": md5(args.official_root / "data" / f"{topo}.{ext}")}
                            for ext in ("obj", "txt")}
        if any(v["ours"] != v["official"] for v in topo_files[topo].values()):
            print(f"compare_official: warning: {topo}.obj/.txt differ between {args.realy_data} and the official "
                  "data/ folder", file=sys.stderr)
        print(f"[{topo}] ours ...", file=sys.stderr, flush=True)
        ours = run_ours(topo, root, pred, args.realy_data, work / "ours" / topo)
        print(f"[{topo}] ours: exit {ours['exit_code']}, {ours['wall_seconds']:.1f} s; official ...",
              file=sys.stderr, flush=True)
        off = run_official(topo, root, pred, args.official_root, args.official_python, work / "official" / topo,
                           fps, args.reuse_official)
        print(f"[{topo}] official: exit {off['exit_code']}, {off['wall_seconds']:.1f} s"
              + (" (reused)" if off.get("reused") else ""), file=sys.stderr, flush=True)
        runs[topo] = {"subjects": ids, "fingerprints": fps, "ours": ours, "official": off}

    rows, per_topo, problems = compare(runs, args.tolerance)
    for topo, r in runs.items():
        for side in ("ours", "official"):
            if r[side]["exit_code"] != 0:
                problems.append(f"{topo}: the {side} run exited with {r[side]['exit_code']} (see {r[side]['save']})")
    overall = max((t["max_abs_rel_diff_pct"] for t in per_topo.values()), default=0.0)
    utils = sorted((args.official_root / "utils").glob("*.py"))
    report = {
        "date": _dt.date.today().isoformat(), "bench": str(root), "seed": args.seed,
        "density": json.loads((root / "synth.json").read_text())["options"]["density"],
        "subjects": ids, "topologies": usable, "tolerance_pct": args.tolerance,
        "official": {"root": str(args.official_root), "python": str(args.official_python),
                     "git_blob_sha1": {str(p.relative_to(args.official_root)): git_blob_sha1(p)
                                       for p in [args.official_root / "main.py", *utils]}},
        "project_files_sha256": project_files, "topology_files_md5": topo_files, "inputs_seconds": t_inputs,
        "runs": runs, "rows": rows, "per_topology": per_topo, "max_abs_rel_diff_pct": overall,
        "problems": problems, "ok": not problems and overall <= args.tolerance,
    }
    text = markdown(report)
    sys.stdout.write(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    md = args.markdown or args.out.with_suffix(".md")
    md.write_text(text)
    print(f"written: {args.out}, {md}", file=sys.stderr)
    if problems:
        return 2
    return 0 if overall <= args.tolerance else 1


if __name__ == "__main__":
    sys.exit(main())
