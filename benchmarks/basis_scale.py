"""PCA basis export at HIFI3D++ scale: 2,000 meshes x 20,481 vertices, time and peak memory.

    .venv/bin/python benchmarks/basis_scale.py [--meshes 2000] [--vertices 20481] [--no-baseline]
                                               [--measures] [--out results.json]

Data: random shapes on one closed mesh of 20,481 vertices (a Fibonacci sphere, faces from its
convex hull): a base shape plus 800 random fields (sines of rising random frequencies) with
weights ~ 1/(1+j), so that 99.9 % of the variance takes some 500 components (HIFI3D++: 526), plus
0.01-unit noise, each mesh in a random similarity pose (the Procrustes step has work to do).

Each method runs in its own child process that makes the same data (seeded), resets the
kernel's peak-RSS counter (``/proc/self/clear_refs``), runs, and reports wall time and the peak
resident memory of the run (VmHWM), the data included (983 MB of float64 coordinates):

* ``ours``: realy_eval.basis.build_basis (Procrustes + PCA to 99.9 % variance) and writing the .npz and
  .mat (the variation meshes and plots are left out: they do not depend on the mesh count);
* ``full SVD`` (baseline, same run): numpy.linalg.svd(A, full_matrices=False) of the centred data
  after the same Procrustes step, components kept to the same variance, nothing written.

Reading the meshes from OBJ files is timed separately on 40 files (it scales linearly), in one
process and with realy_eval.basis.load_stack's worker processes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._machine import machine_info, write_results  # noqa: E402

TARGET_S, TARGET_GB = 60.0, 4.0


def sphere_mesh(n: int):
    from scipy.spatial import ConvexHull

    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    v = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    hull = ConvexHull(v)
    f = hull.simplices.astype(np.int64)
    # outward orientation
    c = v[f].mean(1)
    flip = np.einsum("ij,ij->i", np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), c) < 0
    f[flip] = f[flip][:, [0, 2, 1]]
    return v * np.array([75.0, 95.0, 85.0]), f


def make_data(m: int, n: int, seed: int = 0, modes: int = 800) -> tuple[np.ndarray, np.ndarray]:
    """m shapes: base + sum_j z_j w_j F_j (F_j random fields of rising frequency, w_j ~ 1/(1+j), so
    that 99.9 % of the variance needs some 500 components, as HIFI3D++'s 526) + noise, each posed."""
    from realy_build.core.transforms import random_rotation

    base, faces = sphere_mesh(n)
    rng = np.random.default_rng(seed)
    p = base / 90.0
    F = np.empty((modes, 3 * n))
    for j in range(modes):
        freq = rng.normal(size=(3, 3)) * (1 + j / 40)
        ph = rng.uniform(0, 2 * np.pi, 3)
        F[j] = np.stack([np.sin(p @ freq[i] + ph[i]) for i in range(3)], axis=1).reshape(-1)
    Z = rng.normal(size=(m, modes)) * (8.0 / (1.0 + np.arange(modes)))
    X = (Z @ F).reshape(m, n, 3)
    del F
    X += base
    X += rng.normal(size=X.shape) * 0.01
    for i in range(m):  # a random pose per mesh
        s = rng.uniform(0.9, 1.1)
        X[i] = s * X[i] @ random_rotation(rng).T + rng.normal(size=3) * 20
    return X, faces


def vm_hwm_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def reset_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def child(method: str, m: int, n: int, seed: int, workdir: str) -> dict:
    from realy_eval import basis as B

    X, faces = make_data(m, n, seed)
    data_mb = X.nbytes / 2 ** 20
    ok_reset = reset_peak()
    t0 = time.perf_counter()
    if method == "ours":
        basis, _ = B.build_basis(X, faces, variance=0.999, procrustes="similarity")
        t_build = time.perf_counter() - t0
        out = Path(workdir) / "basis.npz"
        B.save_npz(basis, out)
        B.save_mat(basis, out.with_suffix(".mat"))
        res = {"components": basis.k, "explained": float(basis.explained_variance_ratio.sum()),
               "build_s": round(t_build, 2), "procrustes_s": basis.info["procrustes_s"], "pca_s": basis.info["pca_s"],
               "write_s": round(time.perf_counter() - t0 - t_build, 2),
               "npz_mb": round(out.stat().st_size / 2 ** 20, 1),
               "mat_mb": round(out.with_suffix(".mat").stat().st_size / 2 ** 20, 1),
               "eigenvalues_head": basis.eigenvalues[:5].tolist()}
    elif method == "svd":
        B.generalized_procrustes(X, "similarity")
        t_gpa = time.perf_counter() - t0
        A = X.reshape(m, -1)
        A -= A.mean(axis=0)
        t1 = time.perf_counter()
        _, S, Vt = np.linalg.svd(A, full_matrices=False)
        lam = S ** 2 / (m - 1)
        cum = np.cumsum(lam) / lam.sum()
        k = int(np.searchsorted(cum, 0.999 - 1e-12) + 1)
        res = {"components": k, "explained": float(cum[k - 1]), "procrustes_s": round(t_gpa, 2),
               "svd_s": round(time.perf_counter() - t1, 2), "eigenvalues_head": lam[:5].tolist()}
    else:
        raise ValueError(method)
    res.update(method=method, seconds=round(time.perf_counter() - t0, 2), peak_rss_mb=round(vm_hwm_mb(), 1),
               data_mb=round(data_mb, 1), peak_reset=ok_reset)
    return res


def run_child(method: str, args) -> dict:
    with tempfile.TemporaryDirectory(prefix="realy_basis_scale_") as work:
        cmd = [sys.executable, __file__, "--child", method, "--meshes", str(args.meshes), "--vertices",
               str(args.vertices), "--seed", str(args.seed), "--workdir", work]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            return {"method": method, "failed": True, "returncode": p.returncode, "stderr": p.stderr[-2000:],
                    "wall_s": round(time.perf_counter() - t0, 1)}
        return json.loads(p.stdout.strip().splitlines()[-1])


def time_reading(n_files: int, n: int) -> dict:
    from realy_build.core.mesh import Mesh
    from realy_build.core.obj import write_obj
    from realy_eval import basis as B

    X, faces = make_data(n_files, n, 1, modes=20)
    with tempfile.TemporaryDirectory(prefix="realy_basis_read_") as work:
        for i in range(n_files):
            write_obj(Path(work) / f"m{i:04d}.obj", Mesh(X[i], faces))
        files = B.list_meshes(work)
        out = {"files": n_files}
        for label, workers in (("one_process", 1), ("parallel", None)):
            t0 = time.perf_counter()
            B.load_stack(files, workers=workers)
            s = time.perf_counter() - t0
            out[label] = {"seconds": round(s, 2), "seconds_per_mesh": round(s / n_files, 4)}
        out["workers"] = min(os.cpu_count() or 1, 8)
        out["seconds_per_mesh"] = out["parallel"]["seconds_per_mesh"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=int, default=2000)
    ap.add_argument("--vertices", type=int, default=20481)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-baseline", action="store_true", help="skip the full-SVD baseline")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--workdir", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.meshes, args.vertices, args.seed, args.workdir)))
        return 0
    print(f"basis_scale: {args.meshes} meshes x {args.vertices} vertices", flush=True)
    ours = run_child("ours", args)
    print("ours:", json.dumps(ours), flush=True)
    base = None if args.no_baseline else run_child("svd", args)
    if base:
        print("full SVD:", json.dumps(base), flush=True)
    reading = time_reading(40, args.vertices)
    print("reading OBJ:", json.dumps(reading), flush=True)
    summary = {"benchmark": "basis_scale", "meshes": args.meshes, "vertices": args.vertices,
               "machine": machine_info(("numpy", "scipy")),
               "ours": ours, "baseline_full_svd": base, "obj_reading": reading,
               "target": {"seconds": TARGET_S, "peak_gb": TARGET_GB}}
    if not ours.get("failed"):
        summary["target_met"] = bool(ours["seconds"] <= TARGET_S and ours["peak_rss_mb"] / 1024 <= TARGET_GB)
        line = (f"\nours: {ours['seconds']:.1f} s (Procrustes {ours['procrustes_s']} s, PCA {ours['pca_s']} s, writing "
                f"{ours['write_s']} s), peak {ours['peak_rss_mb'] / 1024:.2f} GB, {ours['components']} components "
                f"for {100 * ours['explained']:.2f} %; target <= {TARGET_S:g} s and <= {TARGET_GB:g} GB "
                f"{'met' if summary['target_met'] else 'NOT met'}")
        if base and not base.get("failed"):
            line += (f"\nfull SVD: {base['seconds']:.1f} s (SVD {base['svd_s']} s), "
                     f"peak {base['peak_rss_mb'] / 1024:.2f} GB,"
                     f" {base['components']} components; eigenvalues agree to "
                     f"{max(abs(a / b - 1) for a, b in zip(ours['eigenvalues_head'], base['eigenvalues_head'])):.1e}")
        line += (f"\nreading OBJ: {reading['one_process']['seconds_per_mesh'] * 1000:.0f} ms per mesh in one process, "
                 f"{reading['seconds_per_mesh'] * 1000:.0f} ms with {reading['workers']} workers -> "
                 f"~{reading['seconds_per_mesh'] * args.meshes:.0f} s for {args.meshes}")
        print(line)
    write_results(args.out, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
