"""``realy-eval keypoints`` against REALY's official keypoint files, and what it changes downstream.

Accuracy: for each official topology (BFM09, Deep3D, 3DDFA_v2, FLAME in --realy-data), run the
command on the OBJ as given and on a copy under a seeded random similarity (rotation uniform over
SO(3), scale log-uniform in [0.1, 10], translation up to 3 bounding-box diagonals), and measure
each automatic keypoint's distance to the official one on the same mesh. Millimetres: the 90 mm
outer eye-corner rule on the official keypoints (``mm-eye``); for the BFM topologies, whose unit is
the millimetre, also the known unit (``mm-known``). Reported over the keypoints the evaluation uses
(REALY's gICP 7 and every region's rICP set: 52), the jaw points separately. The baseline in the
same run: HIFI3D's keypoints carried by the alignment alone (rigid similarity, closest point on
the template), no wrap.

Downstream (``--downstream``): a synthetic benchmark (``realy-build synth``, 3 subjects), predictions
in BFM09 and FLAME topology (their mean shapes under random similarities) and in HIFI3D topology
(S_L plus a smooth error), and the paper's region-replacement predictions (HIFI3D topology);
each evaluated with the official keypoint file and with the automatic one (the automatic HIFI3D
file is the command run on HIFI3D.obj itself). Prints every per-region mean and the relative
change.

Usage:
  .venv/bin/python benchmarks/template_keypoints.py [--topologies BFM09 FLAME] [--downstream]
      [--work /tmp/realy_keypoints] [--out results.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _machine import machine_info, write_results  # noqa: E402

from realy_build.template_keypoints import EVALUATED, JAW  # noqa: E402

REALY_DATA = ROOT.parent / "shared" / "anchors" / "realy_data"
TOPOLOGIES = ("BFM09", "Deep3D", "3DDFA_v2", "FLAME")
KNOWN_MM_PER_UNIT = {"BFM09": 1.0, "Deep3D": 1.0, "3DDFA_v2": 1.0}
REGIONS = ("nose", "mouth", "forehead", "cheek")


def posed_copy(src: Path, dst: Path, seed: int) -> float:
    """``src`` under a seeded random similarity, written to ``dst`` (no material); returns its scale."""
    from realy_build.core.obj import read_obj, write_obj
    from realy_build.core.transforms import random_pose

    mesh = read_obj(src)
    diag = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    rng = np.random.default_rng(seed)
    sim = random_pose(rng, (0.1, 10.0), 3.0 * diag, scale_law="log-uniform", translation_law="radial")
    posed = mesh.copy(sim.apply(mesh.vertices))
    posed.mtllib = None
    dst.parent.mkdir(parents=True, exist_ok=True)
    write_obj(dst, posed)
    return sim.scale


def run_command(obj: Path, out: Path, realy_data: Path) -> tuple[int, float]:
    cmd = [sys.executable, "-c", "import sys; from realy_build.cli import realy_eval; sys.exit(realy_eval())",
           "keypoints", "--template", str(obj), "--template_dir", str(realy_data),
           "--out", str(out / f"{obj.stem}.txt"),
           "--face-mask", str(out / f"{obj.stem}_mask.txt"), "--plot", str(out / f"{obj.stem}_keypoints.png"),
           "--report", str(out / f"{obj.stem}_keypoints.json"), "--quiet"]
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(out / "command.log", "w") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
    return rc, time.perf_counter() - t0


def distances(obj: Path, auto_txt: Path, official_txt: Path, report: dict, known: float | None, scale: float
              ) -> dict:
    """Per keypoint: automatic and rigid-baseline distances to the official keypoint, in mm."""
    from realy_build.core.geometry import SurfaceQuery
    from realy_build.core.keypoints import read_keypoint_definition
    from realy_build.core.obj import read_obj
    from realy_build.core.transforms import Similarity
    from realy_build.data import load_template

    mesh = read_obj(obj)
    official = read_keypoint_definition(official_txt, mesh.faces).evaluate(mesh.vertices, mesh.faces)
    auto = read_keypoint_definition(auto_txt, mesh.faces).evaluate(mesh.vertices, mesh.faces)
    mm_eye = 90.0 / float(np.linalg.norm(official[36] - official[45]))
    a = report["alignment"]
    T = Similarity(a["scale"], np.asarray(a["R"]), np.asarray(a["t"]))
    hifi = load_template("hifi3d", REALY_DATA)
    # the rigid baseline: HIFI3D's keypoints taken back into the template's frame, closest point on it
    back = (np.asarray(hifi.keypoints) - T.t) @ T.R / T.scale
    rigid = SurfaceQuery(mesh.vertices, mesh.faces).closest(back).points
    out = {"mm_per_unit_eye": mm_eye,
           "auto_mm_eye": (np.linalg.norm(auto - official, axis=1) * mm_eye).tolist(),
           "rigid_mm_eye": (np.linalg.norm(rigid - official, axis=1) * mm_eye).tolist()}
    if known is not None:
        out["auto_mm_known"] = (np.linalg.norm(auto - official, axis=1) * known / scale).tolist()
    return out


def summarise(d: list[float]) -> dict:
    d = np.asarray(d)
    ev, jaw = d[list(EVALUATED)], d[list(JAW)]
    over = [int(EVALUATED[i]) for i in np.flatnonzero(ev > 4.0)]
    return {"median": float(np.median(ev)), "max": float(ev.max()), "argmax": int(EVALUATED[int(ev.argmax())]),
            "over_4mm": over, "jaw_median": float(np.median(jaw)), "jaw_max": float(jaw.max())}


def accuracy(args) -> dict:
    rows = {}
    for k, topo in enumerate(args.topologies):
        src = args.realy_data / f"{topo}.obj"
        for variant in ("as given", "posed"):
            work = args.work / "accuracy" / topo / variant.replace(" ", "_")
            shutil.rmtree(work, ignore_errors=True)
            if variant == "posed":
                scale = posed_copy(src, work / "in" / f"{topo}.obj", args.seed + k)
                obj = work / "in" / f"{topo}.obj"
            else:
                scale, obj = 1.0, src
            rc, secs = run_command(obj, work / "out", args.realy_data)
            if rc != 0:
                print(f"{topo:9s} {variant:9s} FAILED (exit {rc}); see {work / 'out' / 'command.log'}")
                rows[f"{topo} {variant}"] = {"exit_code": rc}
                continue
            report = json.loads((work / "out" / f"{topo}_keypoints.json").read_text())
            d = distances(obj, work / "out" / f"{topo}.txt", args.realy_data / f"{topo}.txt", report,
                          KNOWN_MM_PER_UNIT.get(topo), scale)
            row = {"seconds": secs, "scale": scale, "auto": summarise(d["auto_mm_eye"]),
                   "rigid baseline": summarise(d["rigid_mm_eye"]), "per_keypoint_mm_eye": d["auto_mm_eye"],
                   "wrap_error_mm": report["wrap"]["wrap_error_mm"], "unreliable": report["summary"]["unreliable"]}
            if "auto_mm_known" in d:
                row["auto known units"] = summarise(d["auto_mm_known"])
            rows[f"{topo} {variant}"] = row
            s, b = row["auto"], row["rigid baseline"]
            known = (f"  [mm-known: median {row['auto known units']['median']:.2f} max "
                     f"{row['auto known units']['max']:.2f}]" if "auto known units" in row else "")
            print(f"{topo:9s} {variant:9s} {secs:5.1f} s  evaluated 52: median {s['median']:.2f} mm, max "
                  f"{s['max']:.2f} (kp {s['argmax']}), > 4 mm: {s['over_4mm']}; jaw median {s['jaw_median']:.1f} "
                  f"max {s['jaw_max']:.1f} | rigid baseline median {b['median']:.2f} max {b['max']:.2f}{known}",
                  flush=True)
    return rows


# --------------------------------------------------------------------------------- downstream


def downstream(args) -> dict:
    import parity_case as pc

    from realy_build.template_masks import load_template_masks
    from realy_eval.pipeline import load_topology
    from realy_eval.protocol import PROTOCOLS

    work = args.work / "downstream"
    bench = work / "bench"
    if not (bench / pc.SCALE_FILE).is_file():
        pc.build_benchmark(bench, n_subjects=3, realy_data=args.realy_data)
    ids = pc.subject_ids(bench)
    auto_dir = work / "auto_data"
    auto_dir.mkdir(parents=True, exist_ok=True)
    for topo in ("HIFI3D", "BFM09", "FLAME"):
        shutil.copy(args.realy_data / f"{topo}.obj", auto_dir / f"{topo}.obj")
        txt = auto_dir / f"{topo}.txt"
        if not txt.is_file():
            rc, secs = run_command(args.realy_data / f"{topo}.obj", work / "auto_out" / topo, args.realy_data)
            assert rc == 0, f"keypoints failed on {topo}"
            shutil.copy(work / "auto_out" / topo / f"{topo}.txt", txt)
    from compare_official import run_ours

    moved_dir, moved_mm = work / "moved_data", {}
    moved_dir.mkdir(parents=True, exist_ok=True)
    for topo in ("HIFI3D", "BFM09", "FLAME"):
        shutil.copy(args.realy_data / f"{topo}.obj", moved_dir / f"{topo}.obj")
        moved_mm[topo] = moved_official(args.realy_data, topo, auto_dir / f"{topo}.txt", moved_dir / f"{topo}.txt",
                                        args.seed)
    sides = (("official", args.realy_data), ("automatic", auto_dir), ("official moved", moved_dir))
    results = {}
    for topo in ("HIFI3D", "BFM09", "FLAME"):
        pred = work / "predictions" / topo
        if not pred.is_dir():
            pc.write_predictions(bench, topo, pred, ids, realy_data=args.realy_data)
        got = {}
        for side, data in sides:
            r = run_ours(topo, bench, pred, data, work / "eval" / topo / side)
            assert r["exit_code"] == 0, r
            got[side] = {g: float(np.mean([r["errors_mm"][s][g] for s in r["errors_mm"]])) for g in REGIONS}
        results[f"{topo} predictions"] = got
    # region replacement (HIFI3D topology): every subject, every replaced region, bICP errors
    from realy_build.replacement import run_experiment

    masks = None
    for side, data in sides:
        topology = load_topology("HIFI3D", data)
        masks = masks or load_template_masks(bench / "template_masks", topology.mesh.n_vertices,
                                             faces=topology.mesh.faces)
        rows = run_experiment(bench, topology, masks, PROTOCOLS["realy"])
        for rep in REGIONS:
            sel = [r for r in rows if r.replaced == rep]
            results.setdefault(f"replaced {rep}", {})[side] = {
                g: float(np.mean([r.errors_mm["bICP"][g] for r in sel])) for g in REGIONS}
    worst = {"automatic": 0.0, "official moved": 0.0}
    print("\nper-region means (mm): official file -> automatic file (change) | official keypoints moved by the "
          "automatic file's median distance (change)")
    print("median distance automatic to official (mm): " + ", ".join(f"{t} {v:.2f}" for t, v in moved_mm.items()))
    for case, got in results.items():
        cells = []
        for g in REGIONS:
            o = got["official"][g]
            rel = {k: 100.0 * (got[k][g] - o) / o for k in worst}
            for k in worst:
                worst[k] = max(worst[k], abs(rel[k]))
                got.setdefault(f"change_percent {k}", {})[g] = rel[k]
            cells.append(f"{g} {o:.3f} -> {got['automatic'][g]:.3f} ({rel['automatic']:+.1f} %) | "
                         f"{got['official moved'][g]:.3f} ({rel['official moved']:+.1f} %)")
        print(f"{case:18s} " + "; ".join(cells))
    print(f"largest |change|: automatic file {worst['automatic']:.2f} % (target <= 2 %); official keypoints moved "
          f"as far: {worst['official moved']:.2f} %")
    results["largest_change_percent"] = worst
    results["moved_mm"] = moved_mm
    return results


def moved_official(realy_data: Path, topo: str, auto_txt: Path, out_txt: Path, seed: int) -> float:
    """The official keypoints, each moved by the median distance between the automatic and the
    official file (a random direction, then back onto the surface): the evaluation's own
    sensitivity to keypoints that differ by as much. Returns that distance in mm."""
    from realy_build.core.keypoints import format_barycentric, read_keypoint_definition
    from realy_build.core.obj import read_obj
    from realy_build.data import keypoints_on_surface

    mesh = read_obj(realy_data / f"{topo}.obj")
    off = read_keypoint_definition(realy_data / f"{topo}.txt", mesh.faces).evaluate(mesh.vertices, mesh.faces)
    auto = read_keypoint_definition(auto_txt, mesh.faces).evaluate(mesh.vertices, mesh.faces)
    mm = 90.0 / float(np.linalg.norm(off[36] - off[45]))
    dist = float(np.median(np.linalg.norm(auto - off, axis=1)[list(EVALUATED)]))
    rng = np.random.default_rng(seed)
    d = rng.normal(size=off.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    out_txt.write_text(format_barycentric(keypoints_on_surface(mesh, off + dist * d)))
    return dist * mm


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--realy-data", type=Path, default=REALY_DATA)
    ap.add_argument("--topologies", nargs="+", default=list(TOPOLOGIES))
    ap.add_argument("--work", type=Path, default=Path("/tmp/realy_keypoints"))
    ap.add_argument("--seed", type=int, default=15)
    ap.add_argument("--downstream", action="store_true", help="also the downstream comparison")
    ap.add_argument("--no-accuracy", action="store_true", help="only the downstream comparison")
    ap.add_argument("--out", type=Path, default=None, help="write all numbers as JSON here")
    args = ap.parse_args(argv)
    if not (args.realy_data / "HIFI3D.obj").is_file():
        print(f"template_keypoints: no HIFI3D.obj in {args.realy_data}; pass --realy-data", file=sys.stderr)
        return 2
    summary = {"machine": machine_info(("numpy", "scipy", "bpy", "mediapipe"))}
    if not args.no_accuracy:
        summary["accuracy"] = accuracy(args)
    if args.downstream:
        summary["downstream"] = downstream(args)
    write_results(args.out, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
