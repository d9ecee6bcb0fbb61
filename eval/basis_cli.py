"""``realy-eval basis``: export a PCA 3DMM basis from a folder of same-topology meshes."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from realy_build.core.console import logging_as
from realy_build.core.errors import InputError

DESCRIPTION = """\
Export a PCA shape basis (a 3DMM, the HIFI3D++ procedure) from meshes that share one topology,
for instance the retopologized S_L meshes of realy-build wrap (eval/basis.py).

Steps: check that every mesh has the first one's vertex count and faces; generalized Procrustes
alignment (similarity by default, --procrustes rigid, or --no-procrustes); PCA keeping the
components up to --variance of the cumulative explained variance (default 0.999) or exactly
--components; the standard 3DMM measures (compactness, generalisation, specificity).

Written beside --out NAME.npz:
  NAME.npz    mean (n x 3), mu_shape (1 x 3n), components (k x 3n, orthonormal rows, x y z
              interleaved per vertex), eigenvalues (variances, descending), std, explained
              variance ratio, the whole spectrum, triangles (0-based), uv / face_uv and keypoints
              (vertex indices; also their triangles and barycentric weights) from --template
  NAME.mat    HIFI3D-style: mu_shape 1 x 3n, basis_shape k x 3n, EVs k (variances), tri (1-based),
              keypoints (1-based vertex indices), uv, tri_uv
  NAME_meshes/  mean.obj and pc<i>_plus3sd.obj / pc<i>_minus3sd.obj for the first --show components
  NAME_variations.png  those shapes (rendered with Cycles when bpy is importable, else projected)
  NAME_report.json, NAME_measures.png   eigenvalues, explained variance, the measures in mm

A model shape is mean + sum_i c_i components[i] with c_i ~ N(0, eigenvalues[i]).
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="realy-eval basis", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--meshes", type=Path, required=True, metavar="DIR", help="folder of OBJ/PLY meshes, one topology")
    p.add_argument("--out", type=Path, required=True, metavar="NAME.npz", help="output basis (.mat written beside)")
    p.add_argument("--variance", type=float, default=0.999, metavar="X",
                   help="keep components up to this cumulative explained variance (default: %(default)s)")
    p.add_argument("--components", type=int, default=None, metavar="K", help="keep exactly K components instead")
    p.add_argument("--no-procrustes", action="store_true", help="use the meshes as they are (no alignment)")
    p.add_argument("--procrustes", choices=("similarity", "rigid"), default="similarity",
                   help="generalized Procrustes alignment kind (default: %(default)s)")
    p.add_argument("--template", type=Path, default=None, metavar="MESH",
                   help="a mesh of the same topology whose UVs go into the basis")
    p.add_argument("--template-keypoints", type=Path, default=None, metavar="FILE",
                   help="keypoints on the topology (REALY barycentric or vertex indices) for the basis")
    p.add_argument("--mm-per-unit", type=float, default=1.0, metavar="X",
                   help="millimetres per mesh unit for the measures (default: %(default)s)")
    p.add_argument("--folds", type=int, default=5, help="generalisation folds; >= meshes for leave-one-out "
                                                       "(default: %(default)s)")
    p.add_argument("--samples", type=int, default=100, help="specificity samples (default: %(default)s)")
    p.add_argument("--no-measures", action="store_true", help="skip compactness/generalisation/specificity")
    p.add_argument("--show", type=int, default=3, metavar="K", help="components shown as +-3 sd meshes (default 3)")
    p.add_argument("--plot", choices=("auto", "render", "projection"), default="auto",
                   help="the variations PNG: Cycles renders (auto: when bpy is importable) or a shaded projection")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar (warnings and errors only)")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more detail (debug messages)")
    return p


def main(argv: list[str] | None = None, renderer=None) -> int:
    """``realy-eval basis``; ``renderer(mesh, camera) -> image`` draws the variations figure (the CLI
    layer passes the render stage's; without one the figure is a shaded projection)."""
    args = build_parser().parse_args(argv)
    with logging_as("realy-eval basis", quiet=args.quiet, verbose=args.verbose):
        return _run(args, renderer)


def _run(args, renderer) -> int:
    from . import basis as B

    if not 0 < args.variance <= 1:
        print("realy-eval basis: error: --variance must be in (0, 1]", file=sys.stderr)
        return 2
    if args.components is not None and args.components < 1:
        print("realy-eval basis: error: --components must be at least 1", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        files = B.list_meshes(args.meshes)
        if len(files) < 2:
            raise InputError("a basis needs at least two meshes", args.meshes)
        X, first, names = B.load_stack(files, progress=not args.quiet)
        uv = face_uv = kp = kp_tri = kp_bary = kp_pos = None
        if args.template is not None:
            from realy_build.core.mesh import read_mesh

            tpl = read_mesh(args.template)
            if tpl.n_vertices != first.n_vertices or not np.array_equal(tpl.faces, first.faces):
                raise InputError(f"the template's topology differs from the meshes' ({files[0].name})", args.template)
            uv, face_uv = tpl.uv, tpl.face_uv
            if args.template_keypoints is not None:
                from realy_build.core.keypoints import read_keypoint_definition

                kdef = read_keypoint_definition(args.template_keypoints, tpl.faces)
                kdef.check_topology(tpl.n_faces, args.template_keypoints)
                kp_tri, kp_bary = kdef.triangles, kdef.weights
                kp = tpl.faces[kdef.triangles, np.argmax(kdef.weights, axis=1)]
                kp_pos = kdef.evaluate(tpl.vertices, tpl.faces)
        t_read = time.perf_counter() - t0
        basis, coeffs = B.build_basis(X, first.faces, None if args.components else args.variance, args.components,
                                      None if args.no_procrustes else args.procrustes, names)
        basis.uv, basis.face_uv = uv, face_uv
        basis.keypoints, basis.keypoint_triangles, basis.keypoint_bary = kp, kp_tri, kp_bary
        basis.info["read_s"] = round(t_read, 2)
        meas = None
        if not args.no_measures:
            t1 = time.perf_counter()
            meas = B.measures(basis, X, coeffs, args.mm_per_unit, args.folds, args.samples, args.seed)
            basis.info["measures_s"] = round(time.perf_counter() - t1, 2)
        report = B.write_all(basis, args.out, meas, args.show, kp_pos, args.plot, renderer)
    except InputError as exc:
        print(f"realy-eval basis: error: {exc.line()}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"realy-eval basis: error: {args.meshes}: {exc}", file=sys.stderr)
        return 2
    out = args.out if args.out.suffix == ".npz" else args.out.with_suffix(".npz")
    print(f"basis: {basis.n_meshes} meshes x {basis.mean.shape[0]} vertices -> {basis.k} components "
          f"({100 * report['explained_variance']:.2f} % of the variance; Procrustes {basis.procrustes}) in "
          f"{time.perf_counter() - t0:.1f} s -> {out} (+ .mat, _meshes/, _variations.png, _report.json"
          + (", _measures.png)" if meas else ")"))
    if meas:
        g, s = meas["generalisation"], meas["specificity"]
        print("  components      " + " ".join(f"{k:>7d}" for k in g["ks"]))
        print("  generalisation  " + " ".join(f"{v:7.3f}" for v in g["mean_mm"]) + f"  mm ({g['scheme']})")
        print("  specificity     " + " ".join(f"{v:7.3f}" for v in s["mean_mm"]) + f"  mm ({s['samples']} samples)")
    return 0
