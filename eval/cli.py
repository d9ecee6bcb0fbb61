"""``realy-eval``: evaluate predicted meshes region by region against REALY ground truth.

Accepts the flags of the public REALY ``main.py`` verbatim, so it can replace
``python main.py ...``, and runs from any folder.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from realy_build.core.console import logging_as
from realy_build.core.errors import InputError
from realy_build.core.keypoints import read_points
from realy_build.core.mesh import Mesh
from realy_build.core.obj import read_obj, write_obj

from .pipeline import Topology, evaluate_subject, load_ground_truth, load_topology
from .protocol import PROTOCOLS, REGIONS
from .report import SubjectRecord, format_summary, write_error_map, write_reports

EPILOG = """\
inputs
  ground truth   REALY layout: <REALY_HIFI3D_keypoints>/<id>.obj (85 keypoints as 'v' rows),
                 <REALY_scan_region>/<id>/{nose,mouth,forehead,cheek}.obj, and the metrical
                 scale file (one mm-per-unit value per subject, line <id>).
  predictions    one OBJ per image, <id>[_<suffix>].obj, all in one topology, for instance
                 1.obj or 1_side.obj; quads are split (0,1,2),(0,2,3).
  topology       --template_topology NAME looks up NAME.obj and NAME.txt (85 or 68 barycentric
                 keypoints) in --template_dir; or give the path of the OBJ, its .txt beside it.

outputs in --save
  REALY_error.txt       the official per-subject file (subject, nose, mouth, forehead, cheek; mm)
  results.json/.csv     per subject and region: bICP error, gICP and rICP point-to-surface errors
                        in both directions (h2p: scan->prediction, p2h: prediction->scan), iterations
  summary.txt/.json     mean, median, std (ddof=1) per region and "all" (mean of regional means)
  error_maps/<subject>/<region>.ply   scan region with per-vertex error_mm and colour (0-4 mm)
  per_region_errors.png, error_histogram.png

protocols
  realy   reproduces the public REALY code, quirks included (default)
  paper   follows the paper where the code differs (see README, "Protocols")

realy-eval basis --meshes DIR --out NAME.npz exports a PCA 3DMM basis (realy-eval basis --help).

The exit code is 0 when every subject was evaluated, 1 when some failed (they are listed in
summary.txt and results.json; the others are still evaluated), 2 for unusable arguments.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="realy-eval", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG,
        description="Region-aware bidirectional evaluation of 3D face reconstructions (REALY, ECCV 2022): "
                    "gICP, then per region rICP and bICP; errors in mm.")
    p.add_argument("--REALY_HIFI3D_keypoints", default="./data/REALY_HIFI3D_keypoints",
                   help="folder of ground-truth keypoint OBJs <id>.obj (default: %(default)s)")
    p.add_argument("--REALY_scan_region", default="./data/REALY_scan_region",
                   help="folder of ground-truth scan regions <id>/<region>.obj (default: %(default)s)")
    p.add_argument("--prediction", required=True, help="folder of predicted meshes <id>[_<suffix>].obj")
    p.add_argument("--template_topology", default="HIFI3D",
                   help="topology of the predictions: a name looked up in --template_dir, or a path to its OBJ "
                        "(default: %(default)s)")
    p.add_argument("--template_dir", default="./data", help="where topology names are looked up (default: %(default)s)")
    p.add_argument("--template_mask", default=None,
                   help="optional 0/1 per template vertex (comma or newline separated): only faces with all "
                        "vertices 1 are used for the bICP correspondences, as in the REALY code")
    p.add_argument("--scale_path", default="./data/metrical_scale.txt",
                   help="metrical scale file, mm per scan unit, one line per subject (default: %(default)s)")
    p.add_argument("--save", required=True, help="output folder")
    p.add_argument("--protocol", choices=sorted(PROTOCOLS), default="realy", help="default: %(default)s")
    p.add_argument("--prediction_keypoints", default=None,
                   help="optional folder of per-prediction keypoints <stem>.txt/.npy (68 or 85 'x y z' rows) used "
                        "instead of the topology's barycentric keypoints")
    p.add_argument("--workers", type=int, default=1, help="subjects evaluated in parallel (default: %(default)s)")
    p.add_argument("--save_meshes", action="store_true",
                   help="also write the aligned predictions and deformed scan regions (region_align_save/)")
    p.add_argument("--no_plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--no_error_maps", action="store_true", help="skip the per-region PLY error maps")
    p.add_argument("--quiet", action="store_true", help="no progress bar (warnings and errors only)")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more detail (debug messages)")
    return p


def subject_id_of(stem: str) -> int | None:
    head = stem.split("_")[0]
    return int(head) if head.isdigit() else None


def discover_predictions(folder: Path) -> list[tuple[str, Path]]:
    if not folder.is_dir():
        raise InputError("prediction folder not found", folder)
    files = sorted(folder.glob("*.obj"), key=lambda p: (subject_id_of(p.stem) or 0, p.stem))
    if not files:
        raise InputError("no .obj predictions in the folder", folder)
    return [(p.stem, p) for p in files]


# Worker state: each process loads the topology and the scale file once.
_STATE: dict = {}


def _init_worker(args_dict: dict, pooled: bool = False) -> None:
    _STATE.clear()
    if pooled:
        # One BLAS thread per worker process: with the default two, OpenBLAS's idle threads spin
        # and take the other worker's core (BENCHMARKS.md: --workers 2 ran 18 % faster so).
        from threadpoolctl import threadpool_limits

        _STATE["blas_limit"] = threadpool_limits(limits=1)
    _STATE["args"] = args_dict
    _STATE["topology"] = load_topology(args_dict["template_topology"], args_dict["template_dir"],
                                       args_dict["template_mask"])
    _STATE["scales"] = load_scales(Path(args_dict["scale_path"]))


def load_scales(path: Path) -> np.ndarray:
    if not path.is_file():
        raise InputError("metrical scale file not found", path)
    try:
        return np.loadtxt(path, ndmin=1, dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"cannot parse metrical scales ({exc})", path) from None


def _read_prediction(path: Path, stem: str, topology: Topology) -> Mesh:
    mesh = read_obj(path, stem, allow_degenerate=False)
    if mesh.n_vertices != topology.mesh.n_vertices or mesh.n_faces != topology.mesh.n_faces:
        raise InputError(f"prediction has {mesh.n_vertices} vertices and {mesh.n_faces} triangles but topology "
                         f"{topology.name} has {topology.mesh.n_vertices} and {topology.mesh.n_faces} "
                         "(prediction topology does not match the keypoint file)", path, stem)
    return mesh


def evaluate_one(stem: str, path: str) -> SubjectRecord:
    """Evaluate one prediction file; never raises for bad input (returns a failed record)."""
    args = _STATE["args"]
    topology: Topology = _STATE["topology"]
    protocol = PROTOCOLS[args["protocol"]]
    sid = subject_id_of(stem)
    t0 = time.perf_counter()
    try:
        if sid is None:
            raise InputError("file name must start with the numeric subject id, as in 12.obj or 12_side.obj",
                             path, stem)
        pred = _read_prediction(Path(path), stem, topology)
        kp = None
        if args["prediction_keypoints"]:
            kdir = Path(args["prediction_keypoints"])
            cands = [kdir / f"{stem}.npy", kdir / f"{stem}.txt"]
            found = next((c for c in cands if c.is_file()), None)
            if found is None:
                raise InputError(f"no keypoint file {stem}.txt or {stem}.npy", kdir, stem)
            kp = read_points(found, stem, expected=(68, 85))
        gt = load_ground_truth(sid, args["REALY_HIFI3D_keypoints"], args["REALY_scan_region"], _STATE["scales"],
                               protocol, subject=stem, scale_path=args["scale_path"])
        res = evaluate_subject(pred.vertices, topology, gt, protocol, pred_keypoints=kp, subject=stem)
        save = Path(args["save"])
        if not args["no_error_maps"]:
            for region in REGIONS:
                write_error_map(save / "error_maps" / stem / f"{region}.ply", gt.regions[region],
                                res.regions[region].vertex_error_mm)
        if args["save_meshes"]:
            out = save / "region_align_save" / stem
            write_obj(out / "at_global.obj", Mesh(res.gicp_transform.apply(pred.vertices), topology.mesh.faces))
            for region in REGIONS:
                rr = res.regions[region]
                Vr = rr.ricp_transform.apply(res.gicp_transform.apply(pred.vertices))
                write_obj(out / f"at_{region}.obj", Mesh(Vr, topology.mesh.faces))
                write_obj(out / f"deform_{region}.obj", Mesh(rr.deformed_region, gt.regions[region].faces))
        details = {r: {"gicp_h2p_mm": x.gicp_h2p_mm, "gicp_p2h_mm": x.gicp_p2h_mm, "ricp_h2p_mm": x.ricp_h2p_mm,
                       "ricp_p2h_mm": x.ricp_p2h_mm, "ricp_iterations": x.ricp_iterations,
                       "nicp_steps": x.nicp_steps, "n_scan_vertices": int(x.vertex_error_mm.size)}
                   for r, x in res.regions.items()}
        return SubjectRecord(stem, sid, "ok", errors_mm=res.errors_mm, details=details,
                             seconds=time.perf_counter() - t0,
                             vertex_errors_mm={r: x.vertex_error_mm.astype(np.float32) for r, x in res.regions.items()})
    except InputError as exc:
        return SubjectRecord(stem, sid, "failed", message=exc.with_subject(stem).line(),
                             seconds=time.perf_counter() - t0)
    except Exception as exc:  # a numerical failure must not stop the batch
        return SubjectRecord(stem, sid, "failed", seconds=time.perf_counter() - t0,
                             message=f"subject {stem}: {path}: evaluation failed ({exc.__class__.__name__}: "
                                     f"{' '.join(str(exc).split())})")


def run(args: argparse.Namespace) -> int:
    args_dict = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    try:
        _init_worker(args_dict)
        preds = discover_predictions(Path(args.prediction))
    except InputError as exc:
        print(f"realy-eval: error: {exc.line()}", file=sys.stderr)
        return 2
    save = Path(args.save)
    save.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    bar = tqdm(total=len(preds), desc="evaluating", unit="subject", disable=args.quiet, file=sys.stderr)
    records: list[SubjectRecord] = []
    if args.workers <= 1:
        for stem, path in preds:
            rec = evaluate_one(stem, str(path))
            records.append(rec)
            _progress(bar, rec)
    else:
        with ProcessPoolExecutor(max_workers=args.workers, initializer=_init_worker,
                                 initargs=(args_dict, True)) as pool:
            futures = [pool.submit(evaluate_one, stem, str(path)) for stem, path in preds]
            for fut in futures:
                rec = fut.result()
                records.append(rec)
                _progress(bar, rec)
    bar.close()
    meta = {"topology": args.template_topology, "prediction": str(args.prediction),
            "ground_truth": {"keypoints": str(args.REALY_HIFI3D_keypoints), "regions": str(args.REALY_scan_region),
                             "scale": str(args.scale_path)}}
    summary = write_reports(save, records, args.protocol, meta, plots=not args.no_plots)
    sys.stdout.write(format_summary(summary, args.protocol))
    failed = [r for r in records if r.status != "ok"]
    for r in failed:
        print(f"realy-eval: failed: {r.message}", file=sys.stderr)
    print(f"results written to {save}", file=sys.stderr)
    return 1 if failed else 0


def _progress(bar, rec: SubjectRecord) -> None:
    bar.update(1)
    if rec.status != "ok":
        bar.write(f"failed: {rec.message}", file=sys.stderr)


def main(argv: list[str] | None = None, renderer=None) -> int:
    """``realy-eval``. ``renderer``: how ``realy-eval basis`` renders its figure (see
    :func:`realy_eval.basis.plot_variations`); the ``realy-eval`` command passes the render stage's."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "basis":  # realy-eval basis ...: the PCA basis export
        from .basis_cli import main as basis_main

        return basis_main(argv[1:], renderer)
    args = build_parser().parse_args(argv)
    if args.workers < 1:
        build_parser().error("--workers must be at least 1")
    with logging_as("realy-eval", quiet=args.quiet, verbose=args.verbose):
        return run(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
