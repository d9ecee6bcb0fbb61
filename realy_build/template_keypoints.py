"""REALY's 85 keypoints (and a face mask) for any face topology: ``realy-eval keypoints``.

REALY evaluates a method's meshes through 85 barycentric keypoints on the method's template
(``<name>.txt`` beside ``<name>.obj``). This pipeline makes that file for a new topology from the
suite's own stages, with HIFI3D (whose keypoints REALY defines) as the reference:

1. **Align** the template to HIFI3D's frame from any pose and scale: the alignment stage
   (:func:`realy_build.align.align_scan`) on the template itself, shaded (a template has no
   texture); ``init_landmarks`` skips the automatic start.
2. **Detect again, like the calibration**: the aligned template is rendered from the five views
   the detector's calibration used on HIFI3D (:func:`realy_build.align.detect_around`: same
   resolution, light and framing), and the averaged liftings are the landmarks. Both sides of the
   correspondence are then detected the same way; the alignment's own 512-pixel frontal
   detections pull the brows by several millimetres more (BENCHMARKS.md, "Keypoints for any
   topology").
3. **Wrap** HIFI3D onto the template (the wrap stage, :func:`realy_build.wrap.wrap`) with those
   landmarks, silhouette and eyebrow points left out (a shaded render has no eyebrows: the
   detector guesses them from the face's shape, and with them the wrap put REALY's brow keypoints
   3-4 mm low on BFM09), a smooth thin-plate pre-warp (smoothing 1.0) and a light landmark weight
   (1.0), so that the surface, not each detected point, decides the fit.
4. **Carry** HIFI3D's 85 keypoints across: each wrapped keypoint's closest point on the
   template's largest connected piece (eyeballs, teeth and other loose pieces are never used) is
   written as ``[triangle, b1, b2]`` under the fan split (polygon ``(0, 1, ..., k)`` becomes
   ``(0, 1, 2), (0, 2, 3), ...``, as trimesh and :func:`realy_build.core.obj.read_obj` split it),
   with ``point = b1 * v0 + b2 * v1 + (1 - b1 - b2) * v2`` (REALY's convention).
5. **Face mask** (REALY's ``--template_mask``): 1 for a template vertex whose closest point on the
   wrapped HIFI3D lies on HIFI3D's face (its four regions and a margin, as the wrap stage fits)
   within ``mask_distance_mm``; one comma-separated line of 0/1.

Every keypoint is checked: its distance to the wrapped HIFI3D point (far means the template's
surface is not where HIFI3D's is: a hole, a different shape), whether it lies on the edge of a
hole or the border (within 0.5 mm; HIFI3D has surface all around each of its keypoints), whether
its triangle is non-manifold: such keypoints are named in a
warning and marked in the report. Keypoints on the frontal silhouette (the surface turned more
than 75 degrees from the view: the jaw) are listed too: iBUG places them by the 2D outline.

Millimetres: the alignment measures the template in HIFI3D's frame, whose millimetres come from
the 90 mm outer eye-corner rule (:mod:`realy_build.core.face`); a template's own units never
matter.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import provenance
from .core.errors import InputError
from .core.face import face_frame
from .core.geometry import (
    SurfaceQuery,
    boundary_edges,
    connected_components,
    largest_piece,
    nonmanifold_edges,
    nonmanifold_faces,
)
from .core.keypoints import KEYPOINT_NAMES, BarycentricKeypoints, format_barycentric
from .core.mesh import Mesh

log = logging.getLogger(__name__)

#: Keypoints the evaluation uses (REALY's gICP 7 and every region's rICP set): the acceptance set.
GICP = (36, 39, 42, 45, 33, 48, 54)
RICP = {
    "nose": (*range(27, 36), 70, 71),
    "mouth": (*range(48, 61), 64),
    "forehead": (*range(17, 27), *range(36, 48)),
    "cheek": (*range(48, 61), 64, 76, 77, 36, 39, 40, 41, 42, 45, 46, 47, 7, 8, 9),
}
EVALUATED = tuple(sorted(set(GICP).union(*RICP.values())))
JAW = tuple(range(17))

#: The wrap's settings for a template (see the module's docstring).
WRAP_PREWARP_SMOOTHING = 1.0
WRAP_LANDMARK_WEIGHT = 1.0
SILHOUETTE_DEG = 75.0  # a keypoint whose surface turns further than this from the frontal view


@dataclass(frozen=True)
class KeypointOptions:
    detector: str = "mediapipe"
    resolution: int = 512  # the alignment's frontal images
    mask_distance_mm: float = 5.0  # a vertex is in the face mask within this distance of HIFI3D's face
    unreliable_mm: float = 2.0  # a keypoint farther than this from the wrapped HIFI3D point is unreliable
    # a keypoint this close to an open edge is unreliable: HIFI3D has surface all around each of its
    # keypoints (its only open edge is 120 mm away or more), so there the template lacks surface
    edge_mm: float = 0.5

    def check(self) -> KeypointOptions:
        from .core.guard import check_number

        check_number(self.resolution, "resolution", minimum=64, integer=True)
        for name in ("mask_distance_mm", "unreliable_mm", "edge_mm"):
            check_number(getattr(self, name), name, minimum=0.0, min_open=True)
        return self


@dataclass
class TemplateKeypoints:
    keypoints: BarycentricKeypoints  # on the template's (fan-split) triangles
    points: np.ndarray  # (85, 3) in the template's own frame
    face_mask: np.ndarray  # (n_vertices,) 0/1
    unreliable: list[int]
    report: dict
    aligned: Mesh = field(repr=False)  # the template in HIFI3D's frame
    wrapped: Mesh = field(repr=False)  # HIFI3D wrapped onto it
    facial_faces: np.ndarray = field(repr=False)  # HIFI3D's face (the mask's source), over its faces


# ------------------------------------------------------------------------------- mesh checks


def mesh_problems(mesh: Mesh, path, subject: str) -> tuple[np.ndarray, list[str]]:
    """(the faces of the largest connected piece, warnings): an empty mesh, non-finite vertices or a
    mesh without a usable piece are one-line :class:`InputError`; several pieces and non-manifold
    edges are warnings."""
    if mesh.n_vertices == 0 or mesh.n_faces == 0:
        raise InputError("the template mesh is empty (no triangles)", path, subject)
    if not np.isfinite(mesh.vertices).all():
        raise InputError("the template has non-finite vertex coordinates", path, subject)
    faces = mesh.faces
    good = good_faces(mesh)
    if not good.any():
        raise InputError("every triangle of the template is degenerate (zero area)", path, subject)
    piece = largest_piece(faces, mesh.n_vertices, good)
    warnings = []
    n_pieces = connected_components(faces[good], mesh.n_vertices)[1][faces[good, 0]]
    n_pieces = np.unique(n_pieces).size
    if n_pieces > 1:
        warnings.append(f"the template has {n_pieces} connected pieces: keypoints go on one, the largest "
                        f"({int(piece.sum())} of {mesh.n_faces} triangles) unless the face is found on another; the "
                        "others (eyeballs, teeth, ...) are not used")
    if piece.sum() < 100:
        raise InputError(f"the template's largest piece has only {int(piece.sum())} triangles (a face template "
                         "has thousands)", path, subject)
    n_nonmanifold = len(nonmanifold_edges(faces[piece]))
    if n_nonmanifold:
        warnings.append(f"the template is non-manifold ({n_nonmanifold} edges shared by more than two "
                        "triangles): keypoints on those triangles are marked unreliable")
    return piece, warnings


def good_faces(mesh: Mesh) -> np.ndarray:
    """The triangles of non-zero area."""
    tri = mesh.vertices[mesh.faces]
    return np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) > 0


def face_piece(mesh: Mesh, good: np.ndarray, landed_faces: np.ndarray) -> np.ndarray:
    """The connected piece (of the ``good`` faces) that most of ``landed_faces`` belong to."""
    sel = np.flatnonzero(good)
    _, labels = connected_components(mesh.faces[sel], mesh.n_vertices)
    face_label = labels[mesh.faces[:, 0]]
    best = np.bincount(face_label[landed_faces]).argmax()
    out = np.zeros(mesh.n_faces, dtype=bool)
    out[sel[face_label[sel] == best]] = True
    return out


def _open_edge_vertices(faces: np.ndarray) -> np.ndarray:
    """The vertices on open edges (holes and the border)."""
    return np.unique(boundary_edges(faces))


# ---------------------------------------------------------------------------------- pipeline


def transfer_keypoints(mesh: Mesh, mesh_path, realy_data, options: KeypointOptions | None = None,
                       init_landmarks: np.ndarray | None = None, subject: str | None = None,
                       log_fn=None, warn=None, cache_dir=None, init_landmarks_path=None) -> TemplateKeypoints:
    """REALY's keypoints and face mask on ``mesh`` (see the module's docstring). Raises a one-line
    :class:`InputError` / :class:`~realy_build.align.AlignmentError` when it cannot.
    ``init_landmarks_path`` names the file ``init_landmarks`` came from, in messages."""
    from .align import AlignmentError, AlignSettings, align_scan, check_init_landmarks, detect_around, template_targets
    from .core.nicp import NicpStage
    from .data import load_template_inputs
    from .landmarks import get_detector
    from .template_masks import face_part_mask
    from .wrap import WRAP_STAGES, WrapOptions, wrap

    options = (options or KeypointOptions()).check()
    subject = subject or (Path(mesh_path).stem if mesh_path else "template")
    say = log_fn or (lambda msg: log.info("%s: %s", subject, msg))
    warnings: list[str] = []

    def warned(msg: str) -> None:
        warnings.append(msg)
        (warn or (lambda m: log.warning("%s: %s", subject, m)))(msg)

    times: dict[str, float] = {}
    t0 = time.perf_counter()
    piece, problems = mesh_problems(mesh, mesh_path, subject)
    for msg in problems:
        warned(msg)
    piece_faces = np.flatnonzero(piece)
    sub = Mesh(mesh.vertices, mesh.faces[piece])
    hifi = load_template_inputs("hifi3d", None, realy_data, None)
    facial = face_part_mask(hifi.mesh, hifi.masks, hifi.mm_per_unit)
    if init_landmarks is not None:
        init_landmarks = check_init_landmarks(init_landmarks, hifi.template, init_landmarks_path, subject)
    times["read"] = time.perf_counter() - t0

    t = time.perf_counter()
    say("aligning the template to HIFI3D's frame (render, detect, lift, solve)")
    settings = AlignSettings(detector=options.detector, shaded=True, resolution=options.resolution)
    detector = get_detector(options.detector)
    hint = ("" if init_landmarks is not None else
            "; if the face is a small part of a larger scene or body, crop the mesh to the head or give "
            "--init-landmarks")
    try:
        try:
            aligned_res = align_scan(sub, mesh_path, hifi.template, settings, init_landmarks=init_landmarks,
                                     detector=detector, subject=subject, log=say, cache_dir=cache_dir)
        except AlignmentError as exc:
            good = good_faces(mesh)
            if (piece == good).all():  # one piece: nowhere else to look
                raise AlignmentError(exc.problem + hint, exc.path, exc.subject) from None
            # the largest piece is not the face (a floor, a body beside the head): all pieces, then the
            # face's piece is the one the detector's landmarks land on
            warned("no face on the largest piece: aligning the whole mesh")
            whole = Mesh(mesh.vertices, mesh.faces[good])
            try:
                aligned_res = align_scan(whole, mesh_path, hifi.template, settings, init_landmarks=init_landmarks,
                                         detector=detector, subject=subject, log=say, cache_dir=cache_dir)
            except AlignmentError as exc2:
                raise AlignmentError(exc2.problem + hint, exc2.path, exc2.subject) from None
            # the lifted landmarks' triangles are triangles of `whole`
            piece = face_piece(mesh, good, np.flatnonzero(good)[aligned_res.lifted.faces])
            piece_faces = np.flatnonzero(piece)
            sub = Mesh(mesh.vertices, mesh.faces[piece])
        T = aligned_res.transform
        aligned = Mesh(T.apply(mesh.vertices), mesh.faces)
        aligned_sub = Mesh(aligned.vertices, sub.faces)
        times["align"] = time.perf_counter() - t

        t = time.perf_counter()
        say(f"detecting {options.detector} landmarks on five views of the aligned template")
        targets = template_targets(hifi.template, detector, settings, None, cache_dir, say)
        points, views = detect_around(aligned_sub, hifi.template.keypoints, detector, settings, subject)
    finally:
        detector.close()
    if points is None:
        raise AlignmentError(f"{options.detector} finds no face on the aligned template's renders", mesh_path, subject)
    times["detect"] = time.perf_counter() - t

    t = time.perf_counter()
    say("wrapping HIFI3D onto the template")
    use = targets.use.copy()
    use[list(detector.brows)] = False  # (see the module's docstring, step 3)
    stages = tuple(NicpStage(**{**asdict(s), "landmark_weight": WRAP_LANDMARK_WEIGHT}) for s in WRAP_STAGES)
    # (without the shape-prior fit: the figures of BENCHMARKS.md "Keypoints for any topology" were measured so)
    wopts = WrapOptions(mm_per_unit=aligned_res.mm_per_unit, prewarp_smoothing=WRAP_PREWARP_SMOOTHING, stages=stages,
                        shape_prior=False)
    wres = wrap(aligned_sub, hifi.mesh, None, targets.points[use], points[use], facial, wopts, subject=subject,
                landmarks_path=mesh_path, warn=lambda m: log.debug("%s: wrap: %s", subject, m))
    wrapped = wres.retopo
    times["wrap"] = time.perf_counter() - t

    t = time.perf_counter()
    mm = aligned_res.mm_per_unit
    carried = hifi.keypoint_def.evaluate(wrapped.vertices, wrapped.faces)
    query = SurfaceQuery(aligned_sub.vertices, aligned_sub.faces)
    cp = query.closest(carried)
    w = np.clip(query.barycentric(cp), 0.0, 1.0)
    w /= w.sum(axis=1, keepdims=True)
    kdef = BarycentricKeypoints(piece_faces[cp.faces].astype(np.int64), w)
    points_own = kdef.evaluate(mesh.vertices, mesh.faces)
    dist_mm = cp.distances * mm

    # checks per keypoint
    frame = face_frame(hifi.keypoints)
    tri = aligned_sub.vertices[aligned_sub.faces[cp.faces]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    facing = n @ frame.axes[2]
    if np.median(facing[list(EVALUATED)]) < 0:  # triangles wound inwards: judge by their reverse
        facing = -facing
    silhouette = facing < np.cos(np.radians(SILHOUETTE_DEG))
    edge_verts = _open_edge_vertices(sub.faces)
    if edge_verts.size:
        from scipy.spatial import cKDTree

        edge_mm = cKDTree(aligned.vertices[edge_verts]).query(cp.points)[0] * mm
    else:
        edge_mm = np.full(len(carried), np.inf)
    nonmanifold = nonmanifold_faces(aligned_sub.faces)[cp.faces]
    reasons = []
    for k in range(len(carried)):
        r = []
        if dist_mm[k] > options.unreliable_mm:
            r.append(f"{dist_mm[k]:.1f} mm from the wrapped HIFI3D point")
        if edge_mm[k] < options.edge_mm:
            r.append("on the edge of a hole or the border")
        if nonmanifold[k]:
            r.append("on a non-manifold triangle")
        reasons.append(r)
    unreliable = [k for k, r in enumerate(reasons) if r]
    if unreliable:
        shown = ", ".join(f"{k} ({'; '.join(reasons[k])})" for k in unreliable[:12])
        more = f" and {len(unreliable) - 12} more" if len(unreliable) > 12 else ""
        warned(f"{len(unreliable)} keypoint(s) may be unreliable, check them: {shown}{more}")
    on_sil = [k for k in np.flatnonzero(silhouette) if k in EVALUATED]
    if on_sil:
        say(f"evaluated keypoint(s) on the frontal silhouette (iBUG places them by the 2D outline; expect a few mm "
            f"of slack along it): {', '.join(map(str, on_sil))}")

    # face mask
    wq = SurfaceQuery(wrapped.vertices, wrapped.faces)
    in_piece = np.zeros(mesh.n_vertices, dtype=bool)
    in_piece[sub.faces.ravel()] = True
    vcp = wq.closest(aligned.vertices)
    face_mask = (in_piece & facial[vcp.faces] & (vcp.distances * mm <= options.mask_distance_mm)).astype(np.int64)
    if not face_mask.any():
        raise InputError("no template vertex lies on HIFI3D's face after wrapping: the face mask would be empty",
                         mesh_path, subject)
    times["carry"] = time.perf_counter() - t
    times["total"] = time.perf_counter() - t0

    eval_d = dist_mm[list(EVALUATED)]
    report = {
        "subject": subject, "template": str(Path(mesh_path).resolve()) if mesh_path else None,
        "reference": "HIFI3D (REALY's keypoints), from " + str(Path(realy_data).resolve()),
        "convention": "each row [triangle, b1, b2]: point = b1*v0 + b2*v1 + (1-b1-b2)*v2 of the triangle's corners "
                      "(v0, v1, v2) under the fan split of the OBJ's faces (REALY's format)",
        "units": "mm in HIFI3D's frame (90 mm between the outer eye corners)",
        "n_vertices": mesh.n_vertices, "n_triangles": mesh.n_faces,
        "largest_piece_triangles": int(piece.sum()),
        "alignment": {"scale": T.scale, "R": T.R.tolist(), "t": T.t.tolist(), "mm_per_aligned_unit": mm,
                      "template_mm_per_unit": mm * T.scale,
                      "converged": aligned_res.converged, "iterations": len(aligned_res.iterations),
                      "median_landmark_residual_mm": aligned_res.iterations[-1].median_residual_mm,
                      "start": aligned_res.start},
        "detection": {"detector": options.detector, "views": views, "landmarks_used": int(use.sum()),
                      "correspondence": targets.source},
        "wrap": {"wrap_error_mm": wres.report.get("wrap_error_mm"),
                 "landmark_error_mm": wres.report.get("landmark_error_mm"),
                 "prewarp_smoothing": WRAP_PREWARP_SMOOTHING, "landmark_weight": WRAP_LANDMARK_WEIGHT},
        "face_mask": {"vertices": int(face_mask.sum()), "of": mesh.n_vertices,
                      "distance_mm": options.mask_distance_mm},
        "summary": {"evaluated_keypoints": len(EVALUATED),
                    "distance_to_wrapped_mm_median": float(np.median(eval_d)),
                    "distance_to_wrapped_mm_max": float(eval_d.max()), "unreliable": unreliable,
                    "on_silhouette": [int(k) for k in np.flatnonzero(silhouette)]},
        "keypoints": [{"index": k, "name": KEYPOINT_NAMES[k] if k < len(KEYPOINT_NAMES) else str(k),
                       "triangle": int(kdef.triangles[k]), "weights": [float(x) for x in kdef.weights[k]],
                       "point": [float(x) for x in points_own[k]],
                       "distance_to_wrapped_mm": float(dist_mm[k]), "on_silhouette": bool(silhouette[k]),
                       "facing_deg": float(np.degrees(np.arccos(np.clip(facing[k], -1, 1)))),
                       "open_edge_distance_mm": float(edge_mm[k]) if np.isfinite(edge_mm[k]) else None,
                       "evaluated": k in EVALUATED, "jaw": k in JAW, "unreliable": reasons[k]}
                      for k in range(len(carried))],
        "warnings": warnings,
        "seconds": {k: round(v, 3) for k, v in times.items()},
        "made_by": provenance(),
    }
    return TemplateKeypoints(kdef, points_own, face_mask, unreliable, report, aligned, wrapped, facial)


# ------------------------------------------------------------------------------------ outputs


def format_face_mask(mask: np.ndarray) -> str:
    """REALY's ``--template_mask``: one line, a 0 or 1 per vertex, comma-separated."""
    return ",".join("1" if v else "0" for v in np.asarray(mask).ravel()) + "\n"


def plot_keypoints(result: TemplateKeypoints, png_path, title: str) -> None:
    """Frontal and both side views of the aligned template, the face mask shaded, the 85 keypoints
    numbered (unreliable ones red, those on the frontal silhouette green)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .core.figure import draw_faces, face_normals, lambert

    aligned = result.aligned
    kp = result.keypoints.evaluate(aligned.vertices, aligned.faces)
    frame = face_frame(kp)
    vc = frame.to_canonical(aligned.vertices)
    kc = frame.to_canonical(kp)
    faces = aligned.faces
    mask_f = result.face_mask[faces].all(axis=1)
    base = np.where(mask_f[:, None], np.array([0.95, 0.72, 0.55]), np.array([0.75, 0.75, 0.78]))
    # (name, screen x, screen y, towards the viewer) in the face frame (x: subject's right to left)
    views = [("frontal", lambda p: p), ("from the subject's left", lambda p: np.c_[-p[:, 2], p[:, 1], p[:, 0]]),
             ("from the subject's right", lambda p: np.c_[p[:, 2], p[:, 1], -p[:, 0]])]
    shown = [np.ones(len(kc), bool), kc[:, 0] > -0.1, kc[:, 0] < 0.1]
    keep = np.abs(vc[faces].mean(1)).max(axis=1) < 2.5  # the face, not the rest of a large scene
    fig, axes = plt.subplots(1, 3, figsize=(18, 7.5))
    bad = set(result.unreliable)
    sil = {k["index"] for k in result.report["keypoints"] if k["on_silhouette"]}
    for ax, (name, view), show in zip(axes, views, shown):
        pts, kpts = view(vc), view(kc)
        shade = lambert(face_normals(pts, faces[keep]), np.array([0.3, 0.4, 1.0]), 0.35, 0.65)[:, None]
        draw_faces(ax, pts, faces[keep], np.clip(base[keep] * shade, 0, 1), 0, 1, 2, antialiased=False)
        for k in np.flatnonzero(show):
            col = "red" if k in bad else ("darkgreen" if k in sil else "navy")
            ax.scatter(kpts[k, 0], kpts[k, 1], s=10, c=col, zorder=5, edgecolors="white", linewidths=0.3)
            ax.annotate(str(k), (kpts[k, 0], kpts[k, 1]), fontsize=5.5, color=col, zorder=6,
                        xytext=(2, 2), textcoords="offset points")
        ax.set_xlim(-1.3, 1.3)
        ax.set_ylim(-1.6, 1.0)
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xticks([]), ax.set_yticks([])
    s = result.report["summary"]
    fig.suptitle(f"{title}: REALY keypoints (red: unreliable, {len(bad)}; green: on the frontal silhouette); "
                 f"face mask shaded ({result.report['face_mask']['vertices']} of {aligned.n_vertices} vertices);\n"
                 f"wrap error {result.report['wrap']['wrap_error_mm']:.3f} mm; the evaluated keypoints lie "
                 f"{s['distance_to_wrapped_mm_median']:.2f} mm (median) off the wrapped HIFI3D", fontsize=10)
    fig.tight_layout()
    fig.savefig(png_path, dpi=120, format="png")
    plt.close(fig)


def write_outputs(result: TemplateKeypoints, out: Path, face_mask: Path | None = None, plot: Path | None = None,
                  report: Path | None = None, title: str = "template") -> list[Path]:
    """Write the keypoint file and the asked-for extras, all or none: each is written to a temporary
    file beside its destination and they are renamed into place only when every one is complete."""
    from .core.fileio import atomic_path

    written = []
    with contextlib.ExitStack() as stack:
        tmp = stack.enter_context(atomic_path(out))
        tmp.write_text(format_barycentric(result.keypoints), encoding="utf-8")
        written.append(out)
        if face_mask is not None:
            tmp = stack.enter_context(atomic_path(face_mask))
            tmp.write_text(format_face_mask(result.face_mask), encoding="utf-8")
            written.append(face_mask)
        if report is not None:
            tmp = stack.enter_context(atomic_path(report))
            tmp.write_text(json.dumps(result.report, indent=1), encoding="utf-8")
            written.append(report)
        if plot is not None:
            tmp = stack.enter_context(atomic_path(plot))
            plot_keypoints(result, tmp, title)
            written.append(plot)
    return written


__all__ = ["EVALUATED", "GICP", "JAW", "RICP", "KeypointOptions", "TemplateKeypoints", "format_face_mask",
           "mesh_problems", "plot_keypoints", "transfer_keypoints", "write_outputs"]


# ---------------------------------------------------------------------------------------- CLI

PROG = "realy-eval keypoints"
EPILOG = """\
Steps: align the template to HIFI3D's frame (render shaded, detect, lift, solve; any pose and
scale), detect again on five views like the detector's calibration on HIFI3D, wrap HIFI3D onto
the template, carry HIFI3D's 85 keypoints across. About 30 s per template on 2 cores.

Written (all or nothing; nothing is written when a step fails):
  --out        85 rows [triangle, b1, b2] in REALY's format (point = b1*v0 + b2*v1 + (1-b1-b2)*v2
               of the triangle's corners, polygons fan-split as trimesh does): put it beside the
               OBJ as <name>.txt and evaluate with --template_topology <name>
  --face-mask  REALY's --template_mask: a 0/1 per vertex, one comma-separated line
  --plot       frontal and side views, the 85 points numbered (red: unreliable, green: on the
               frontal silhouette), mask shaded
  --report     JSON: per keypoint its triangle, weights, distance to the wrapped HIFI3D point,
               silhouette and open-edge checks; the alignment, the wrap error, timings

Keypoints farther than 2 mm from the wrapped HIFI3D point (the template has no surface where
HIFI3D has: a hole, another shape), on the edge of a hole or the border, or on non-manifold triangles
are named in a warning; jaw points on the frontal silhouette are listed too. Check them in the
figure, or refine them in Blender (the REALY add-on's Keypoints panel opens the file; its
"Auto-place" button runs this command).

Exit codes: 0 done, 1 no face found or another failure of the steps, 2 unusable input or argument.

Example:
  realy-eval keypoints --template MY.obj --template_dir REALY/data --out MY.txt \\
      --face-mask MY_mask.txt --plot MY_keypoints.png --report MY_keypoints.json
"""


def build_parser():
    import argparse

    from .core import guard
    from .core.console import Parser

    p = Parser(prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG,
               description="REALY's 85 barycentric keypoints (and a face mask) for any face template, from "
                           "HIFI3D's through the suite's alignment and wrap stages.")
    p.add_argument("--template", type=guard.path_type, required=True, metavar="MY.obj",
                   help="the template mesh (OBJ or PLY; any pose, scale and units; untextured is fine)")
    p.add_argument("--template_dir", "--template-dir", dest="template_dir", type=guard.path_type, required=True,
                   metavar="DIR", help="REALY's data folder (HIFI3D.obj and HIFI3D.txt)")
    p.add_argument("--out", type=guard.path_type, required=True, metavar="MY.txt", help="the keypoint file to write")
    p.add_argument("--face-mask", "--face_mask", dest="face_mask", type=guard.path_type, metavar="FILE",
                   help="also write the face mask (REALY's --template_mask format)")
    p.add_argument("--init-landmarks", type=guard.path_type, metavar="FILE",
                   help="the template's own 3D landmarks ('x y z' rows, .npy, .obj or .ljson; 68 iBUG or 85 REALY "
                        "points) to start the alignment from instead of the automatic start")
    p.add_argument("--detector", choices=("mediapipe", "dlib"), default="mediapipe",
                   help="2D landmark detector (default: %(default)s)")
    p.add_argument("--plot", type=guard.path_type, metavar="PNG", help="also write the figure")
    p.add_argument("--report", type=guard.path_type, metavar="JSON", help="also write the JSON report")
    p.add_argument("--mask-distance-mm", type=guard.number_type(minimum=0.0, min_open=True),
                   default=KeypointOptions.mask_distance_mm,
                   help="a vertex is in the face mask within this distance of HIFI3D's face (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="warnings and errors only")
    p.add_argument("-v", "--verbose", action="count", default=0, help="debug messages")
    return p


def run(args) -> int:
    from .align import AlignmentError
    from .core import guard
    from .core.console import working_on
    from .core.keypoints import read_ljson, read_points
    from .core.mesh import read_mesh

    template = guard.check_input_file(args.template, "template mesh (--template)", usage=False)
    data_dir = guard.check_input_dir(args.template_dir, "REALY's data folder (--template_dir)", usage=False)
    inputs = [template, data_dir / "HIFI3D.obj", data_dir / "HIFI3D.txt", args.init_landmarks]
    outs = [("--out", args.out), ("--face-mask", args.face_mask), ("--plot", args.plot), ("--report", args.report)]
    outs = [(flag, Path(path)) for flag, path in outs if path is not None]
    seen: dict[Path, str] = {}
    for flag, path in outs:
        guard.check_output_file(path, flag, inputs)
        res = path.resolve()
        if res in seen:
            from .core.errors import UsageError

            raise UsageError(f"{flag} and {seen[res]} name the same file", path)
        seen[res] = flag
    subject = template.stem
    with working_on(subject, template):
        mesh = read_mesh(template, subject)
        init = None
        if args.init_landmarks is not None:
            p = guard.check_input_file(args.init_landmarks, "initial landmarks (--init-landmarks)", subject)
            init = read_ljson(p, subject) if p.suffix.lower() == ".ljson" else read_points(p, subject)
        try:
            result = transfer_keypoints(mesh, template, data_dir, KeypointOptions(
                detector=args.detector, mask_distance_mm=args.mask_distance_mm), init_landmarks=init,
                subject=subject, init_landmarks_path=args.init_landmarks)
        except AlignmentError as exc:  # no face, no convergence: the step failed, not the input's format
            log.error("%s; nothing written", exc.line())
            return 1
        written = write_outputs(result, Path(args.out), args.face_mask and Path(args.face_mask),
                                args.plot and Path(args.plot), args.report and Path(args.report), title=subject)
    s = result.report["summary"]
    log.info("%s: 85 keypoints (evaluated ones %.2f mm median from the wrapped HIFI3D points, %d unreliable), face "
             "mask %d of %d vertices, %.1f s -> %s", subject, s["distance_to_wrapped_mm_median"],
             len(result.unreliable), result.report["face_mask"]["vertices"], mesh.n_vertices,
             result.report["seconds"]["total"], ", ".join(str(p) for p in written))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``realy-eval keypoints``: 0 done, 1 a step failed (no face, ...), 2 unusable input or argument."""
    import sys

    from .core.console import logging_as, run_command

    argv = list(sys.argv[1:] if argv is None else argv)

    def body() -> int:
        args = build_parser().parse_args(argv)
        with logging_as(PROG, quiet=args.quiet, verbose=args.verbose):
            return run(args)

    return run_command(PROG, body)
