"""Thin-plate pre-warp by scipy's RBFInterpolator: the full wrap with the old hand-written warp vs the new one.

``realy_build.wrap.thin_plate_warp`` used to solve the thin-plate system itself (kernel |r| minus
``smoothing`` on the diagonal, affine part, ``numpy.linalg.lstsq``); it is now
``scipy.interpolate.RBFInterpolator(kernel="linear", degree=1, smoothing=s)``. This script keeps a
private copy of the old function (``_old_thin_plate_warp`` below, the code as it was) and runs
the full wrap (``realy_build.wrap.wrap``, default ``WrapOptions``) on the same input twice: once
with the old function monkeypatched into ``realy_build.wrap``, once with the module's own
(RBFInterpolator). It prints the largest vertex distance between the two S_L (``retopo``) in mm
(target <= 1e-9 mm), the same for the pre-warped template alone (the warp's own output, which
the rest of the wrap starts from), and the timings: the whole wrap and the thin-plate call inside
it (each warp also timed alone, ``--warp-repeat`` calls, median).

A third run, the control, is the old warp with its output moved by one ulp per coordinate
(``numpy.nextafter`` towards +inf): how far S_L moves when the pre-warp changes at rounding level
only. The wrap is deterministic (``--repeat N`` > 1 runs every variant N times, alternating, and
prints the run-to-run difference) but not continuous in its input: NICP's correspondence tests
(distance, normal angle, scan-boundary triangle) are thresholds, so a rounding-level change of
the pre-warp flips a few correspondences and S_L moves by up to ~0.1 mm at a few hundred
vertices. The 1e-9 mm target therefore holds for the warp (pre-warped template), and S_L's
difference is judged against the control's.

The input is the one of ``benchmarks/wrap_speed.py`` (its ``build_bench`` and ``load_inputs``):
a synthetic subject (``realy-build synth --template hifi3d -n 1 --seed 5 --density 4 --noise-mm
0.05``, >= 150k scan vertices) with the subject's keypoints + 1 mm Gaussian noise per coordinate as
the scan landmarks, under ``--work`` (reused by later runs with the same options).

Usage::

    .venv/bin/python benchmarks/wrap_rbf_check.py [--out results.json] [--work DIR] [--realy-data DIR]
        [--repeat N] [--warp-repeat N]

Exit code 0 when the pre-warped templates differ by <= ``--tolerance-mm`` (1e-9 mm) and S_L's
difference is within that tolerance or no larger than ``--control-factor`` (2) times the
control's; 1 otherwise; 2 when the REALY data folder is missing.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import realy_build.wrap as wrap_module  # noqa: E402
from benchmarks._machine import machine_info, write_results  # noqa: E402
from benchmarks.wrap_speed import SUBJECT, add_input_arguments, build_bench, code_state, load_avg, load_inputs  # noqa: E402
from realy_build.wrap import WrapOptions, wrap  # noqa: E402


def _old_thin_plate_warp(src: np.ndarray, dst: np.ndarray, points: list[np.ndarray], smoothing: float = 0.0
                         ) -> list[np.ndarray]:
    """The hand-written thin-plate warp as it was in realy_build/wrap.py (kernel |r| minus the
    smoothing on the diagonal, affine part, least-squares solve of the bordered system)."""
    from scipy.spatial.distance import cdist

    m = src.shape[0]
    K = cdist(src, src) - smoothing * np.eye(m)
    P = np.c_[np.ones(m), src]
    A = np.zeros((m + 4, m + 4))
    A[:m, :m], A[:m, m:], A[m:, :m] = K, P, P.T
    coef = np.linalg.lstsq(A, np.r_[dst, np.zeros((4, 3))], rcond=None)[0]
    out = []
    for pts in points:
        out.append(cdist(pts, src) @ coef[:m] + np.c_[np.ones(len(pts)), pts] @ coef[m:])
    return out


def run_wrap(d: dict, warp_fn, name: str) -> dict:
    """One full wrap with ``warp_fn`` as realy_build.wrap.thin_plate_warp; records its calls."""
    calls: list[dict] = []

    def recording(src, dst, points, smoothing=0.0):
        t0 = time.perf_counter()
        out = warp_fn(src, dst, points, smoothing)
        calls.append({"seconds": time.perf_counter() - t0, "args": (np.array(src), np.array(dst),
                                                                     [np.array(p) for p in points], smoothing),
                      "out": [np.array(o) for o in out]})
        return out

    inp = d["inputs"]
    saved = wrap_module.thin_plate_warp
    wrap_module.thin_plate_warp = recording
    try:
        l0 = load_avg()
        t0 = time.perf_counter()
        result = wrap(d["scan"], inp.mesh, inp.keypoint_def, inp.keypoints, d["landmarks"], d["facial_faces"],
                      WrapOptions(mm_per_unit=d["mm_per_unit"]), subject=SUBJECT)
        dt = time.perf_counter() - t0
    finally:
        wrap_module.thin_plate_warp = saved
    if len(calls) != 1:
        raise SystemExit(f"wrap_rbf_check: expected one thin_plate_warp call in wrap, saw {len(calls)}")
    print(f"{name}: wrap {dt:.2f} s (thin-plate call {calls[0]['seconds'] * 1e3:.2f} ms, wrap error "
          f"{result.report['wrap_error_mm']:.5f} mm, load {l0:.2f} -> {load_avg():.2f})", flush=True)
    return {"seconds": dt, "warp_call_seconds": calls[0]["seconds"], "call": calls[0],
            "vertices": result.retopo.vertices.copy(), "wrap_error_mm": result.report["wrap_error_mm"]}


def _one_ulp(fn):
    """``fn`` with every output coordinate moved by one ulp (the control)."""
    def moved(src, dst, points, smoothing=0.0):
        return [np.nextafter(o, np.inf) for o in fn(src, dst, points, smoothing)]
    return moved


def time_warp(warp_fn, args: tuple, repeat: int) -> float:
    """Median wall clock of ``repeat`` calls of ``warp_fn`` on the arguments wrap passed."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        warp_fn(*args)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def max_distance_mm(a: np.ndarray, b: np.ndarray, mm_per_unit: float) -> float:
    return float(np.linalg.norm(a - b, axis=1).max() * mm_per_unit)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    ap.add_argument("--work", type=Path, default=Path("/tmp/realy_wrap_rbf_check"),
                    help="work folder for the synthetic input (default: %(default)s)")
    add_input_arguments(ap)
    ap.add_argument("--repeat", type=int, default=1, help="full wraps per variant, alternating (default: %(default)s)")
    ap.add_argument("--warp-repeat", type=int, default=20,
                    help="calls per variant when timing the warp alone (default: %(default)s)")
    ap.add_argument("--tolerance-mm", type=float, default=1e-9, help="target for the difference (default: %(default)s)")
    ap.add_argument("--control-factor", type=float, default=2.0,
                    help="S_L's old-vs-new difference may be this many times the control's (default: %(default)s)")
    args = ap.parse_args(argv)
    if not (args.realy_data / "HIFI3D.obj").is_file() or not (args.realy_data / "HIFI3D.txt").is_file():
        print(f"wrap_rbf_check: REALY data folder with HIFI3D.obj and HIFI3D.txt not found at {args.realy_data}; "
              "pass --realy-data DIR", file=sys.stderr)
        return 2

    machine = machine_info(("numpy", "scipy"))
    code = code_state()
    print(f"machine: {machine['cpu_count']} cpus, {machine['cpu_model']}, load {machine['load_avg_at_start']}",
          flush=True)
    bench, density, n_scan = build_bench(args.work, args.realy_data, args.density, args.seed, args.noise_mm,
                                         args.min_scan_vertices, False)
    d = load_inputs(bench, args.realy_data, args.landmark_noise_mm, args.seed)
    mpu = d["mm_per_unit"]
    print(f"template {d['inputs'].mesh.n_vertices} vertices; scan {d['scan'].n_vertices} vertices; "
          f"{len(d['landmarks'])} landmarks; {mpu:.4f} mm per unit", flush=True)

    new_fn = wrap_module.thin_plate_warp
    runs: dict[str, list[dict]] = {"old": [], "new": [], "control": []}
    for _ in range(args.repeat):
        runs["old"].append(run_wrap(d, _old_thin_plate_warp, "old (hand-written lstsq)"))
        runs["new"].append(run_wrap(d, new_fn, "new (RBFInterpolator)"))
        runs["control"].append(run_wrap(d, _one_ulp(_old_thin_plate_warp), "control (old + 1 ulp)"))
    old, new, control = runs["old"][0], runs["new"][0], runs["control"][0]
    # the normalised-unit size of the wrap's copy: prewarp outputs are in those units
    tpl = d["inputs"].mesh
    size = float(np.linalg.norm(tpl.vertices.max(axis=0) - tpl.vertices.min(axis=0)))
    retopo_mm = max_distance_mm(old["vertices"], new["vertices"], mpu)
    dist = np.linalg.norm(old["vertices"] - new["vertices"], axis=1) * mpu
    control_mm = max_distance_mm(old["vertices"], control["vertices"], mpu)
    dist_c = np.linalg.norm(old["vertices"] - control["vertices"], axis=1) * mpu
    prewarp_mm = max_distance_mm(old["call"]["out"][0], new["call"]["out"][0], mpu * size)
    prewarp_kp_mm = max_distance_mm(old["call"]["out"][1], new["call"]["out"][1], mpu * size)
    control_prewarp_mm = max_distance_mm(old["call"]["out"][0], control["call"]["out"][0], mpu * size)
    same_input = all(np.array_equal(old["call"]["args"][i], new["call"]["args"][i]) for i in (0, 1))
    noise_mm = (max(max_distance_mm(r["vertices"], runs[k][0]["vertices"], mpu) for k in runs for r in runs[k][1:])
                if args.repeat > 1 else None)
    ok = prewarp_mm <= args.tolerance_mm and (retopo_mm <= args.tolerance_mm
                                              or retopo_mm <= args.control_factor * control_mm)
    call_args = new["call"]["args"]
    t_old = time_warp(_old_thin_plate_warp, call_args, args.warp_repeat)
    t_new = time_warp(new_fn, call_args, args.warp_repeat)
    summary = {
        "max_vertex_difference_retopo_mm": retopo_mm,
        "retopo_difference_mm": {"median": float(np.median(dist)), "p99": float(np.quantile(dist, 0.99)),
                                 "vertices_over_1e-9": int((dist > 1e-9).sum()),
                                 "vertices_over_1e-3": int((dist > 1e-3).sum()), "vertices": int(dist.size)},
        "max_vertex_difference_prewarp_mm": prewarp_mm,
        "max_difference_prewarp_keypoints_mm": prewarp_kp_mm,
        "control_one_ulp": {"max_vertex_difference_retopo_mm": control_mm,
                            "retopo_difference_median_mm": float(np.median(dist_c)),
                            "vertices_over_1e-3": int((dist_c > 1e-3).sum()),
                            "max_vertex_difference_prewarp_mm": control_prewarp_mm},
        "tolerance_mm": args.tolerance_mm, "retopo_within_tolerance": bool(retopo_mm <= args.tolerance_mm),
        "prewarp_within_tolerance": bool(prewarp_mm <= args.tolerance_mm), "control_factor": args.control_factor,
        "equivalent": bool(ok),
        "warp_inputs_identical": bool(same_input),
        "run_to_run_max_difference_mm": noise_mm,
        "wrap_seconds": {k: [r["seconds"] for r in v] for k, v in runs.items()},
        "warp_call_in_wrap_seconds": {k: [r["warp_call_seconds"] for r in v] for k, v in runs.items()},
        "warp_alone_median_seconds": {"old": t_old, "new": t_new, "calls": args.warp_repeat,
                                      "points": [len(p) for p in call_args[2]], "landmarks": len(call_args[0]),
                                      "smoothing": call_args[3]},
        "wrap_error_mm": {k: v[0]["wrap_error_mm"] for k, v in runs.items()},
        "input": {"bench": str(bench), "density": density, "seed": args.seed, "scan_vertices": n_scan,
                  "template_vertices": tpl.n_vertices, "landmark_noise_mm_per_coordinate": args.landmark_noise_mm,
                  "mm_per_unit": mpu},
        "machine": machine, "code": code, "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    machine["load_avg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    print()
    print(f"max vertex difference of retopo (S_L), old vs new: {retopo_mm:.3e} mm "
          f"({'<=' if summary['retopo_within_tolerance'] else '>'} {args.tolerance_mm:g} mm target; median "
          f"{np.median(dist):.2e} mm, {int((dist > 1e-3).sum())} of {dist.size} vertices over 1e-3 mm)")
    print(f"max vertex difference of the pre-warped template, old vs new: {prewarp_mm:.3e} mm "
          f"({'<=' if summary['prewarp_within_tolerance'] else '>'} {args.tolerance_mm:g} mm target)")
    print(f"control (old warp's output + 1 ulp): pre-warp {control_prewarp_mm:.3e} mm, retopo max {control_mm:.3e} mm "
          f"(median {np.median(dist_c):.2e} mm, {int((dist_c > 1e-3).sum())} vertices over 1e-3 mm)")
    print(f"wrap error (mm): old {old['wrap_error_mm']:.5f}, new {new['wrap_error_mm']:.5f}, "
          f"control {control['wrap_error_mm']:.5f}")
    if noise_mm is not None:
        print(f"run-to-run difference (same variant): {noise_mm:.3e} mm")
    print(f"full wrap: old {np.mean(summary['wrap_seconds']['old']):.2f} s, "
          f"new {np.mean(summary['wrap_seconds']['new']):.2f} s (mean of {args.repeat}); thin-plate call in the "
          f"wrap: old {np.mean(summary['warp_call_in_wrap_seconds']['old']) * 1e3:.2f} ms, "
          f"new {np.mean(summary['warp_call_in_wrap_seconds']['new']) * 1e3:.2f} ms")
    n_points = sum(summary["warp_alone_median_seconds"]["points"])
    print(f"thin-plate warp alone ({len(call_args[0])} landmarks -> {n_points} points, median of {args.warp_repeat}): "
          f"old {t_old * 1e3:.2f} ms, new {t_new * 1e3:.2f} ms")
    print(f"load average at start {machine['load_avg_at_start']}, at end {machine['load_avg_at_end']}")
    write_results(args.out, summary)
    if args.out:
        print(f"wrote {args.out}")
    print(f"equivalent: {ok}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
