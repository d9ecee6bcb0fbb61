"""``realy-eval basis``: export a PCA 3DMM basis from a folder of same-topology meshes."""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

from realy_build.core import guard
from realy_build.core.console import Parser, logging_as, run_command
from realy_build.core.errors import InputError, UsageError
from realy_build.core.fileio import check_replaceable
from realy_build.core.scales import MAX_MM_PER_UNIT

PROG = "realy-eval basis"
#: specificity samples: each is a whole mesh in memory at once (samples x 3n floats)
MAX_SAMPLES = 10_000
#: components drawn as +-3 sd meshes in the figure (3 panels a row)
MAX_SHOW = 20
#: the file names written beside --out NAME.npz (NAME_meshes/ is a folder)
OUTPUT_SUFFIXES = (".npz", ".mat", "_variations.png", "_report.json", "_measures.png")

log = logging.getLogger(__name__)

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

Checks before any work (exit code 2, nothing written): every number (--variance in (0, 1],
--components >= 1, --mm-per-unit > 0, --folds >= 2, --samples 1..10000, --show 0..20, --seed >= 0);
--meshes a folder; --out a writable file name whose outputs hold no input (NAME_meshes/ is replaced
as a whole, so it must not be or hold --meshes or --template, and an existing one must be an earlier
output of this command: it carries a .realy-output marker). Only the files directly in --meshes are
read (hidden ones skipped), so an --out inside --meshes is never read back as a mesh. --components
above what the meshes can give (n_meshes - 1, or the data's rank) gives those, with a warning line.
Keypoint vertex indices must lie on the template (0-based, used by a triangle). Everything is
written into a hidden .NAME.partial-PID folder and moved into place at the end: a stopped run
(SIGTERM: exit code 143) leaves nothing, and the next run removes what a killed one left.
"""


def build_parser() -> argparse.ArgumentParser:
    number, whole = guard.number_type, lambda **kw: guard.number_type(integer=True, **kw)
    p = Parser(prog=PROG, description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--meshes", type=Path, required=True, metavar="DIR", help="folder of OBJ/PLY meshes, one topology")
    p.add_argument("--out", type=Path, required=True, metavar="NAME.npz", help="output basis (.mat written beside)")
    p.add_argument("--variance", type=number(minimum=0, min_open=True, maximum=1), default=0.999, metavar="X",
                   help="keep components up to this cumulative explained variance, in (0, 1] (default: %(default)s)")
    p.add_argument("--components", type=whole(minimum=1), default=None, metavar="K",
                   help="keep exactly K components instead")
    p.add_argument("--no-procrustes", action="store_true", help="use the meshes as they are (no alignment)")
    p.add_argument("--procrustes", choices=("similarity", "rigid"), default="similarity",
                   help="generalized Procrustes alignment kind (default: %(default)s)")
    p.add_argument("--template", type=Path, default=None, metavar="MESH",
                   help="a mesh of the same topology whose UVs go into the basis")
    p.add_argument("--template-keypoints", type=Path, default=None, metavar="FILE",
                   help="keypoints on --template (REALY barycentric, or 0-based vertex indices) for the basis")
    p.add_argument("--mm-per-unit", type=number(minimum=0, min_open=True, maximum=MAX_MM_PER_UNIT), default=1.0,
                   metavar="X", help="millimetres per mesh unit for the measures (default: %(default)s)")
    p.add_argument("--folds", type=whole(minimum=2), default=5,
                   help="generalisation folds; >= meshes for leave-one-out (default: %(default)s)")
    p.add_argument("--samples", type=whole(minimum=1, maximum=MAX_SAMPLES), default=100,
                   help=f"specificity samples, 1 to {MAX_SAMPLES} (default: %(default)s)")
    p.add_argument("--no-measures", action="store_true", help="skip compactness/generalisation/specificity")
    p.add_argument("--show", type=whole(minimum=0, maximum=MAX_SHOW), default=3, metavar="K",
                   help=f"components shown as +-3 sd meshes, 0 to {MAX_SHOW} (default 3)")
    p.add_argument("--plot", choices=("auto", "render", "projection"), default="auto",
                   help="the variations PNG: Cycles renders (auto: when bpy is importable) or a shaded projection")
    p.add_argument("--seed", type=whole(minimum=0, maximum=2**63 - 1), default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar (warnings and errors only)")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more detail (debug messages)")
    return p


def main(argv: list[str] | None = None, renderer=None) -> int:
    """``realy-eval basis``; ``renderer(mesh, camera) -> image`` draws the variations figure (the CLI
    layer passes the render stage's; without one the figure is a shaded projection). Runs behind
    :func:`realy_build.core.console.run_command`: no traceback reaches the user, input that cannot
    be used is exit code 2."""
    argv = list(sys.argv[1:] if argv is None else argv)


    def body() -> int:
        args = build_parser().parse_args(argv)
        with logging_as(PROG, quiet=args.quiet, verbose=args.verbose):
            return _run(args, renderer)

    return run_command(PROG, body, input_error_code=2)


def check_arguments(args, renderer) -> Path:
    """Every check that needs no mesh, before any work; returns the .npz path."""
    from realy_build.core.errors import printable

    from .basis.files import OWNER, output_path

    guard.check_input_dir(args.meshes, "mesh folder (--meshes)")
    if args.template is not None:
        guard.check_input_file(args.template, "--template mesh", usage=True)
    if args.template_keypoints is not None:
        if args.template is None:
            raise UsageError("--template-keypoints needs --template (the mesh the keypoints are placed on)")
        guard.check_input_file(args.template_keypoints, "--template-keypoints file", usage=True)
    if args.plot == "render" and renderer is None:
        raise UsageError("--plot render needs a renderer (the bpy wheel, through the realy-eval command)")
    out = output_path(args.out)
    name = out.name[: -len(".npz")]
    guard.check_id(name, "--out name", path=printable(str(args.out)), reserve=max(len(s) for s in OUTPUT_SUFFIXES))
    inputs = [args.meshes, args.template, args.template_keypoints]
    inputs = [i for i in inputs if i is not None]
    for k, suffix in enumerate(OUTPUT_SUFFIXES):
        guard.check_output_file(out.parent / f"{name}{suffix}", "--out", inputs, probe=k == 0)
    meshes_out = out.parent / f"{name}_meshes"
    flag = f"--out (its {meshes_out.name}/)"
    guard.check_output_dir(meshes_out, flag, inputs, probe=False)
    check_replaceable(meshes_out, OWNER, flag)
    return out


def template_keypoints(path: Path, template):
    """The keypoints of ``--template-keypoints`` on the template: REALY barycentric JSON (triangles
    of the template), or 0-based vertex indices (white space, commas, ``#`` comments) that must be
    vertices of the template's triangles. One-line errors name the file and the keypoint."""
    from realy_build.core.keypoints import BarycentricKeypoints, read_keypoint_definition

    data = guard.read_input_bytes(path, "template keypoint file")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"not a keypoint file: byte {exc.start} is not UTF-8 text", path) from None
    if text.lstrip().startswith("["):
        kdef = read_keypoint_definition(path, template.faces)
        kdef.check_topology(template.n_faces, path)
        return kdef
    indices = []
    for lineno, line in enumerate(text.splitlines(), 1):
        for token in line.split("#", 1)[0].replace(",", " ").split():
            if re.fullmatch(r"[+-]?[0-9]+", token) is None:
                raise InputError(f"line {lineno}: {token[:30]!r} is not a vertex index (one whole number per "
                                 "keypoint, 0-based)", path)
            indices.append(int(token))
    if not indices:
        raise InputError("no keypoints in the file (expected 0-based vertex indices or REALY's barycentric JSON)",
                         path)
    n = template.n_vertices
    used = np.zeros(n, dtype=bool)
    used[template.faces.ravel()] = True
    for k, index in enumerate(indices):
        if not 0 <= index < n:
            raise InputError(f"keypoint {k + 1} is vertex {index}, but the template has {n} vertices (0-based "
                             f"indices 0 to {n - 1})", path)
        if not used[index]:
            raise InputError(f"keypoint {k + 1} is vertex {index}, which no triangle of the template uses", path)
    return BarycentricKeypoints.from_vertex_indices(np.array(indices, dtype=np.int64), template.faces)


def _folds(requested: int, n_meshes: int) -> int:
    """The generalisation folds: each fold's basis needs at least two meshes besides the held-out ones."""
    folds = min(requested, n_meshes)
    if n_meshes - math.ceil(n_meshes / folds) < 2:
        log.warning("--folds %d leaves fewer than 2 of the %d meshes to build each held-out basis from: the "
                    "generalisation is leave-one-out", requested, n_meshes)
        folds = n_meshes
    return folds


def _run(args, renderer) -> int:
    from realy_build.core.console import check_stop

    from . import basis as B

    out = check_arguments(args, renderer)
    t0 = time.perf_counter()
    files = B.list_meshes(args.meshes)
    if len(files) < 2:
        raise InputError(f"a basis needs at least two meshes, the folder has {len(files)}", args.meshes)
    X, first, names = B.load_stack(files, progress=not args.quiet)
    uv = face_uv = kp = kp_tri = kp_bary = kp_pos = None
    if args.template is not None:
        from realy_build.core.mesh import read_mesh

        tpl = read_mesh(args.template)
        if tpl.n_vertices != first.n_vertices or not np.array_equal(tpl.faces, first.faces):
            raise InputError(f"the template's topology differs from the meshes' ({files[0].name})", args.template)
        uv, face_uv = tpl.uv, tpl.face_uv
        if args.template_keypoints is not None:
            kdef = template_keypoints(args.template_keypoints, tpl)
            kp_tri, kp_bary = kdef.triangles, kdef.weights
            kp = tpl.faces[kdef.triangles, np.argmax(kdef.weights, axis=1)]
            kp_pos = kdef.evaluate(tpl.vertices, tpl.faces)
    t_read = time.perf_counter() - t0
    try:
        basis, coeffs = B.build_basis(X, first.faces, None if args.components else args.variance, args.components,
                                      None if args.no_procrustes else args.procrustes, names)
    except InputError as exc:
        raise InputError(exc.problem, exc.path or args.meshes) from None
    if args.components is not None and basis.k < args.components:
        log.warning("--components %d: %d meshes give at most %d components (n_meshes - 1 = %d, the data's rank "
                    "%d): the basis has %d", args.components, basis.n_meshes, basis.k, basis.n_meshes - 1,
                    basis.all_eigenvalues.size, basis.k)
    if args.show > basis.k:
        log.info("--show %d: the basis has %d components, all shown", args.show, basis.k)
    basis.uv, basis.face_uv = uv, face_uv
    basis.keypoints, basis.keypoint_triangles, basis.keypoint_bary = kp, kp_tri, kp_bary
    basis.info["read_s"] = round(t_read, 2)
    meas = None
    if not args.no_measures:
        if basis.n_meshes < 3:
            log.warning("the measures need at least 3 meshes (the generalisation builds a basis without the "
                        "held-out one): skipped, as with --no-measures")
        else:
            t1 = time.perf_counter()
            meas = B.measures(basis, X, coeffs, args.mm_per_unit, _folds(args.folds, basis.n_meshes),
                              args.samples, args.seed)
            basis.info["measures_s"] = round(time.perf_counter() - t1, 2)
    check_stop()
    created = not os.path.lexists(out.parent)
    try:
        report = B.write_all(basis, out, meas, args.show, kp_pos, args.plot, renderer)
    except BaseException:
        if created:  # nothing was kept: do not leave the empty folder made for it either
            with contextlib.suppress(OSError):
                out.parent.rmdir()
        raise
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
