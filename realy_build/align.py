"""Scan alignment: rescale and pose a raw scan S_H into the template's frame.

The REALY paper (Sec. 4 and supplementary "Aligning Scans"): raw scans come in any scale and
pose. After a first alignment (the scan's own sparse keypoints, or an automatic start), repeat
until the transform stops changing:

1. render a frontal image of the scan under the current transform. The camera is fixed in the
   template's frame (the *template camera*, looking at the template's face along its viewing
   axis); under the transform T (aligned = s R x + t) it sits in the scan's frame at
   ``R_c = R_cam R`` and ``t_c = (R_cam t + t_cam) / s``, so the scan itself is never moved;
2. detect 2D landmarks on the image (:mod:`realy_build.landmarks`);
3. lift them to 3D: a ray through each landmark's pixel, cast against the scan (barycentric hit);
   rays that miss (jaw points on the background) take the surface point nearest to the ray at the
   depth of the face;
4. solve the similarity from the lifted points to the template's corresponding 3D points
   (Umeyama, reflection-safe), rejecting outliers (residual above median + k * 1.4826 MAD).

Correspondences: for dlib, the template's 68 iBUG keypoints; for MediaPipe, 478 points calibrated
once per template by rendering the template itself with the template camera, detecting and
lifting onto it (cached as data; ``calibration=`` gives a mapping instead). Silhouette points
(iBUG jaw, MediaPipe's face oval) are lifted and reported but left out of the solve: where they
fall on the surface changes with the view.

Automatic start (no keypoints given): cameras along the six directions of the scan's principal
axes, each with four image-up directions (24 views: any orientation, upside down and back-facing
included, is within ~55 degrees of one of them); the view with the highest detection score gives
the first solve. If none finds a face, 48 more views along the diagonals between the axes.

Units: ``mm_per_unit`` is millimetres per unit of the aligned space, ``scan_mm_per_unit / s``
(``scan_mm_per_unit``, default 1: the raw scan in millimetres). The convergence tolerances and the
residuals are in the scan's millimetres.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import provenance
from .core.camera import Camera, centred_intrinsics, distance_to_fit, look_at, pixel_rays
from .core.errors import InputError, SubjectError
from .core.face import face_frame
from .core.fileio import staged_outputs, write_text_atomic
from .core.geometry import SurfaceQuery, barycentric_weights
from .core.keypoints import BarycentricKeypoints
from .core.mesh import Mesh, read_mesh
from .core.obj import copy_material, write_obj
from .core.transforms import Similarity, rotation_angle_deg, umeyama
from .landmarks import Detection, Detector, DetectorUnavailable, draw, get_detector

logger = logging.getLogger(__name__)

CALIBRATION_VERSION = 2
CANDIDATE_FILL = 0.46  # the whole scan (its bounding sphere) spans this much of a candidate view
MIN_RESOLUTION = 64  # the smallest frontal image in which the detectors find a face


class AlignmentError(SubjectError, RuntimeError):
    """The alignment did not succeed for this subject (no face, no convergence, implausible fit)."""


@dataclass
class AlignSettings:
    detector: str = "mediapipe"
    resolution: int = 512  # pixels of the (square) frontal image
    candidate_resolution: int = 320  # pixels of the automatic start's candidate views
    candidate_samples: int = 8  # Cycles samples of a candidate view
    candidate_denoise: bool = False  # (8 samples, no denoising: 0.2 s a view instead of 0.45 s)
    # stop at the first candidate view with a clear face (the detector's candidate_accept_score)
    # instead of rendering all 24 (the iterations refine the pose from any clear start)
    candidate_early_stop: bool = True
    # a candidate view whose landmarks fit the template this well (median, mm) is a plausible start;
    # the best-scoring plausible one is taken (a face-only scan seen from behind is not plausible)
    start_residual_mm: float = 6.0
    fill: float = 0.55  # fraction of the image the template's keypoints span in the frontal view
    focal: float = 2.44  # focal length in image widths (REALY: 2500 px at 1024)
    max_iterations: int = 10
    tol_rotation_deg: float = 0.2
    tol_translation_mm: float = 0.3  # displacement of the face centre between iterations
    tol_scale: float = 0.003  # relative
    min_iterations: int = 3
    average: int = 4  # the solve uses the lifted landmarks of the last N frontal renders, averaged
    outlier_k: float = 3.0
    outlier_floor_mm: float = 2.0  # residuals below this are never outliers
    max_median_residual_mm: float = 10.0  # a converged fit above this is reported as a failure
    min_inlier_fraction: float = 0.5
    shaded: bool = False  # render without the texture
    scan_mm_per_unit: float = 1.0
    render_config: str = "preview"  # its sampler settings are the frontal renders' (4 samples, OIDN FAST)
    samples: int | None = None  # None: the render config's
    render_overrides: tuple[str, ...] = ()
    calibration_resolution: int = 768

    def check(self) -> AlignSettings:
        """The settings when every number is usable (type, finite, in range); else a one-line
        :class:`~realy_build.core.errors.UsageError` naming the setting."""
        from .core.guard import check_number

        for name in ("resolution", "candidate_resolution", "calibration_resolution"):
            check_number(getattr(self, name), name, minimum=MIN_RESOLUTION, integer=True)
        for name in ("max_iterations", "candidate_samples", "average"):
            check_number(getattr(self, name), name, minimum=1, integer=True)
        check_number(self.min_iterations, "min_iterations", minimum=1, integer=True)
        for name in ("fill", "min_inlier_fraction"):
            check_number(getattr(self, name), name, minimum=0.0, maximum=1.0, min_open=True)
        for name in ("focal", "tol_rotation_deg", "tol_translation_mm", "tol_scale", "outlier_k",
                     "max_median_residual_mm", "scan_mm_per_unit", "start_residual_mm"):
            check_number(getattr(self, name), name, minimum=0.0, min_open=True)
        check_number(self.outlier_floor_mm, "outlier_floor_mm", minimum=0.0)
        if self.samples is not None:
            check_number(self.samples, "samples", minimum=1, integer=True)
        return self


# ------------------------------------------------------------------------------- cameras (numpy)

def _K(settings: AlignSettings, size: int) -> np.ndarray:
    return centred_intrinsics(settings.focal * size, size)


@dataclass
class TemplateCamera:
    """The frontal camera in the template's frame and the face centre it looks at."""

    camera: Camera
    centre: np.ndarray
    frame: np.ndarray  # rows x (subject's right -> left eye), y (up), z (towards the viewer)


def template_camera(keypoints: np.ndarray, settings: AlignSettings, size: int | None = None) -> TemplateCamera:
    size = size or settings.resolution
    fr = face_frame(keypoints)
    kp = np.asarray(keypoints, dtype=np.float64)[:68]
    local = (kp - fr.origin) @ fr.axes.T
    centre = fr.origin + fr.axes.T @ ((local.min(0) + local.max(0)) / 2 * np.array([1, 1, 0]))
    span = float(max(np.ptp(local[:, 0]), np.ptp(local[:, 1])))
    K = _K(settings, size)
    dist = distance_to_fit(span, K, size, settings.fill, depth=float(np.ptp(local[:, 2])))
    cam = look_at(K, size, size, centre + fr.axes[2] * dist, centre, fr.axes[1])
    return TemplateCamera(cam, centre, fr.axes)


def camera_in_scan(tc: Camera, T: Similarity) -> Camera:
    """The template camera expressed in the scan's frame, for the transform T (scan -> template)."""
    R = tc.R @ T.R
    t = (tc.R @ T.t + tc.t) / T.scale
    return Camera(tc.K, R, t, tc.width, tc.height)


@dataclass
class Lifted:
    points: np.ndarray  # (n, 3) on the surface
    faces: np.ndarray  # (n,) triangle of each point
    bary: np.ndarray  # (n, 3)
    hit: np.ndarray  # (n,) bool: the ray hit the surface (else nearest-surface fallback)


def lift(cam: Camera, uv: np.ndarray, query: SurfaceQuery) -> Lifted:
    """Landmark pixels -> points on the mesh: ray-cast hits; misses take the surface point nearest
    to the ray at the median depth of the hits (the face's depth)."""
    o, d = pixel_rays(cam, uv)
    fid, t, pts = query.intersect_rays(o, d)
    hit = fid >= 0
    pts = pts.copy()
    if (~hit).any():
        if hit.any():
            t_face = float(np.median(t[hit]))
        else:
            t_face = float(np.linalg.norm(cam.centre - query.vertices.mean(0)))
        # along each missing ray, the closest surface point over a range of depths around the face's
        ts = t_face * np.linspace(0.85, 1.15, 31)
        miss = np.flatnonzero(~hit)
        samples = (o[miss, None, :] + ts[None, :, None] * d[miss, None, :]).reshape(-1, 3)
        cp = query.closest(samples)
        dist = cp.distances.reshape(len(miss), len(ts))
        best = dist.argmin(axis=1)
        flat = np.arange(len(miss)) * len(ts) + best
        pts[miss] = cp.points[flat]
        fid = fid.copy()
        fid[miss] = cp.faces[flat]
    bary = barycentric_weights(pts, query.vertices[query.faces[fid]])
    return Lifted(pts, fid, bary, hit)


# ------------------------------------------------------------------------------- robust solve

@dataclass
class RobustFit:
    transform: Similarity
    inliers: np.ndarray  # (n,) bool
    residuals: np.ndarray  # (n,) in target units


def robust_similarity(src: np.ndarray, dst: np.ndarray, use: np.ndarray, k: float = 3.0, floor: float = 0.0,
                      min_points: int = 6, rounds: int = 8) -> RobustFit:
    """Umeyama similarity of ``src[use]`` onto ``dst[use]``, re-solved without the points whose
    residual exceeds max(floor, median + k * 1.4826 * MAD) until the inlier set is stable."""
    use = np.asarray(use, dtype=bool)
    if use.sum() < min_points:
        raise ValueError(f"need at least {min_points} correspondences, got {int(use.sum())}")
    inl = use.copy()
    T = umeyama(src[inl], dst[inl], with_scale=True)
    for _ in range(rounds):
        r = np.linalg.norm(T.apply(src) - dst, axis=1)
        med = float(np.median(r[inl]))
        mad = 1.4826 * float(np.median(np.abs(r[inl] - med)))
        new = use & (r <= max(floor, med + k * mad))
        if new.sum() < min_points:
            break
        if np.array_equal(new, inl):
            break
        inl = new
        T = umeyama(src[inl], dst[inl], with_scale=True)
    r = np.linalg.norm(T.apply(src) - dst, axis=1)
    return RobustFit(T, inl, r)


def transform_change(a: Similarity, b: Similarity, centre: np.ndarray) -> tuple[float, float, float]:
    """Rotation (degrees), displacement of ``centre`` (template units) and relative scale between
    two scan -> template transforms."""
    rot = rotation_angle_deg(b.R @ a.R.T)
    rel = b.compose(a.inverse())  # template -> template
    disp = float(np.linalg.norm(rel.apply(centre[None])[0] - centre))
    return rot, disp, abs(b.scale / a.scale - 1.0)


# ------------------------------------------------------------------------------ correspondences

@dataclass
class Targets:
    """The template's 3D points that the detector's landmarks correspond to."""

    points: np.ndarray  # (n_detector_points, 3) template frame
    use: np.ndarray  # (n,) bool: used in the solve
    source: str


def template_targets(template, detector: Detector, settings: AlignSettings, calibration: str | Path | None = None,
                     cache_dir: str | Path | None = None, log=logger.info) -> Targets:
    contour = np.zeros(detector.n_points, dtype=bool)
    contour[list(detector.contour)] = True
    if detector.name == "dlib":
        return Targets(np.asarray(template.keypoints[:68], dtype=np.float64), ~contour, "template iBUG-68 keypoints")
    if calibration is not None:
        kdef = read_calibration(calibration, template.mesh, detector.n_points)
        src = f"mapping {calibration}"
    else:
        kdef, src = calibrate(template, detector, settings, cache_dir, log)
    return Targets(kdef.evaluate(template.mesh.vertices, template.mesh.faces), ~contour, src)


def _template_hash(mesh: Mesh, keypoints: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in (mesh.vertices.astype(np.float64), mesh.faces.astype(np.int64), np.asarray(keypoints, np.float64)):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def read_calibration(path: str | Path, mesh: Mesh, n_points: int) -> BarycentricKeypoints:
    """A detector-to-template mapping: JSON ``{"faces": [...], "bary": [[...]...]}`` or one vertex
    index per line."""
    from .core.guard import read_input_bytes

    path = Path(path)
    text = read_input_bytes(path, "calibration mapping").decode("utf-8", errors="replace").strip()
    try:
        if text.startswith("{"):
            d = json.loads(text)
            kdef = BarycentricKeypoints(np.asarray(d["faces"], dtype=np.int64), np.asarray(d["bary"], dtype=np.float64))
        else:
            idx = np.loadtxt(path, dtype=np.int64, ndmin=1)
            if idx.size and (idx.min() < 0 or idx.max() >= mesh.n_vertices):
                raise InputError(f"vertex index out of range (the template has {mesh.n_vertices} vertices)", path)
            kdef = BarycentricKeypoints.from_vertex_indices(idx, mesh.faces)
    except (ValueError, KeyError, TypeError, IndexError, OverflowError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"cannot read the calibration mapping ({type(exc).__name__}: {exc})", path) from None
    if kdef.triangles.ndim != 1 or kdef.weights.shape != (kdef.triangles.size, 2):
        raise InputError("the mapping needs one triangle and two barycentric weights per point, got "
                         f"{kdef.triangles.shape} triangles and {kdef.weights.shape} weights", path)
    if not np.isfinite(kdef.weights).all():
        raise InputError("the mapping has non-finite barycentric weights", path)
    if len(kdef) != n_points:
        raise InputError(f"the mapping has {len(kdef)} points, the detector gives {n_points}", path)
    if kdef.triangles.min() < 0 or kdef.triangles.max() >= mesh.n_faces:
        raise InputError(f"the mapping's triangles are out of range (template has {mesh.n_faces})", path)
    return kdef


def calibrate(template, detector: Detector, settings: AlignSettings, cache_dir=None, log=logger.info
              ) -> tuple[BarycentricKeypoints, str]:
    """The detector's points on the template: render the template (shaded) with the template
    camera and four views 8 degrees around it, detect, lift onto the template, average the five
    liftings and put the mean back on the surface. Cached per template and detector version."""
    from .data import cache_root, keypoints_on_surface

    key = _template_hash(template.mesh, template.keypoints)
    cache = cache_root(cache_dir) / "calibration" / f"{detector.name}-{key}-v{CALIBRATION_VERSION}.json"
    if cache.is_file():
        try:
            d = json.loads(cache.read_text())
            if d.get("detector_version") == detector.version():
                return (BarycentricKeypoints(np.asarray(d["faces"], np.int64), np.asarray(d["bary"], np.float64)),
                        f"calibration {cache}")
        except (ValueError, KeyError):
            pass
    log(f"calibrating {detector.name} on template {template.name} (once; cached in {cache.parent})")
    mean, views = detect_around(template.mesh, template.keypoints, detector, settings, f"template {template.name}")
    if mean is None:
        raise AlignmentError(f"{detector.name} finds no face on the template's own render: calibration impossible "
                             "(give a mapping with --calibration)", template.mesh.path, f"template {template.name}")
    kdef = keypoints_on_surface(template.mesh, mean)
    write_text_atomic(cache, json.dumps({"detector": detector.name, "detector_version": detector.version(),
                                         "template": template.name, "template_hash": key, "views": views,
                                         "faces": kdef.triangles.tolist(),
                                         "bary": np.round(kdef.weights, 8).tolist()}))
    return kdef, f"calibration {cache} ({views} views)"


#: The calibration's views: the template camera and four views 8 degrees around it (yaw, pitch).
CALIBRATION_VIEWS = ((0, 0), (8, 0), (-8, 0), (0, 8), (0, -8))


def detect_around(mesh: Mesh, keypoints: np.ndarray, detector: Detector, settings: AlignSettings,
                  subject: str) -> tuple[np.ndarray | None, int]:
    """The detector's points on ``mesh`` (already in the template's frame; ``keypoints`` frame the
    camera): shaded renders at ``settings.calibration_resolution`` from :data:`CALIBRATION_VIEWS`,
    each detection lifted onto the mesh, the liftings averaged. (None, 0) when no view has a face.

    The calibration does this on the template; doing it on another mesh in the same frame gives
    points that correspond to the calibration's by construction (same views, light and size)."""
    from .rendering.scene import PreviewScene

    size = settings.calibration_resolution
    tc = template_camera(keypoints, settings, size)
    query = SurfaceQuery(mesh.vertices, mesh.faces)
    lifts = []
    with PreviewScene(mesh, None, _render_cfg(settings, size), shaded=True, subject=subject) as scene:
        for yaw, pitch in CALIBRATION_VIEWS:
            cam = _orbit(tc, yaw, pitch)
            det = detector.detect(scene.render(cam))
            if det is None or det.n != detector.n_points:
                continue
            lifts.append(lift(cam, det.points, query).points)
    return (np.mean(lifts, axis=0), len(lifts)) if lifts else (None, 0)


def _orbit(tc: TemplateCamera, yaw_deg: float, pitch_deg: float) -> Camera:
    from .core.camera import orbit, rotation_about

    rot = rotation_about(tc.frame[1], np.radians(yaw_deg)) @ rotation_about(tc.frame[0], np.radians(pitch_deg))
    return orbit(tc.camera, tc.centre, rot)


def _render_cfg(settings: AlignSettings, size: int) -> dict:
    from .render_config import load_config

    samples = [] if settings.samples is None else [f"cycles.samples={settings.samples}"]
    return load_config(settings.render_config, [f"image.width={size}", f"image.height={size}", *samples,
                                                *settings.render_overrides])


# ------------------------------------------------------------------------------ automatic start

def candidate_cameras(vertices: np.ndarray, settings: AlignSettings, diagonal: bool = False) -> list[Camera]:
    """Views around the scan along its principal axes (or the diagonals between them), each with
    four image-up directions; the whole scan fits in every image."""
    v = np.asarray(vertices, dtype=np.float64)
    sub = v if len(v) <= 50000 else v[np.linspace(0, len(v) - 1, 50000).astype(int)]
    centre = sub.mean(0)
    _, axes = np.linalg.eigh(np.cov((sub - centre).T))
    axes = axes.T[::-1]  # rows, largest variance first
    radius = float(np.linalg.norm(sub - centre, axis=1).max())
    size = settings.candidate_resolution
    K = _K(settings, size)
    dist = distance_to_fit(radius, K, size, CANDIDATE_FILL, depth=radius)
    dirs = []
    if not diagonal:
        for i in range(3):
            for s in (1, -1):
                ups = [a * t for j, a in enumerate(axes) if j != i for t in (1, -1)]
                dirs.append((s * axes[i], ups))
    else:
        for i in range(3):
            for j in range(i + 1, 3):
                for si in (1, -1):
                    for sj in (1, -1):
                        d = (si * axes[i] + sj * axes[j]) / np.sqrt(2)
                        k = 3 - i - j
                        side = np.cross(d, axes[k])
                        dirs.append((d, [axes[k], -axes[k], side, -side]))
    cams = []
    for d, ups in dirs:
        for up in ups:
            cams.append(look_at(K, size, size, centre + d * dist, centre, up))
    return cams


# ------------------------------------------------------------------------------------- the loop

@dataclass
class Iteration:
    iteration: int
    score: float
    landmarks: int
    hits: int
    inliers: int
    median_residual_mm: float
    rms_residual_mm: float
    rotation_change_deg: float | None
    translation_change_mm: float | None
    scale_change: float | None
    seconds: float


@dataclass
class AlignResult:
    transform: Similarity  # scan -> aligned (template frame)
    mm_per_unit: float
    converged: bool
    iterations: list[Iteration]
    start: dict
    detection: Detection
    lifted: Lifted
    inliers: np.ndarray
    image: np.ndarray  # last frontal render (RGB)
    camera: Camera  # its camera, in the scan's frame
    targets: Targets
    renders: int
    seconds: float
    detector_version: str


def _template_mm_per_unit(template) -> tuple[float, str]:
    if template.mm_per_unit:
        return float(template.mm_per_unit), "template"
    from .core.face import OUTER_EYE_DISTANCE_MM, mm_per_unit_from_keypoints

    return (mm_per_unit_from_keypoints(template.keypoints),
            f"estimated: outer eye corners (iBUG 36-45) taken as {OUTER_EYE_DISTANCE_MM:g} mm apart")


def align_scan(scan: Mesh, scan_path: str | Path | None, template, settings: AlignSettings | None = None,
               init_landmarks: np.ndarray | None = None, calibration: str | Path | None = None,
               detector: Detector | None = None, subject: str | None = None, log=None,
               cache_dir: str | Path | None = None, session: AlignSession | None = None) -> AlignResult:
    """Align ``scan`` to ``template``; raises :class:`AlignmentError` when it cannot.

    ``session``: an :class:`AlignSession` whose detector and Blender scene are used (and kept)
    instead of new ones; same results."""
    from .rendering.scene import PreviewScene

    settings = (settings or AlignSettings()).check()
    subject = subject or (Path(scan_path).stem if scan_path else "scan")
    log = log or (lambda msg: None)
    t_start = time.perf_counter()
    _check_scan(scan, scan_path, subject, settings)
    if session is not None:
        detector = detector or session.detector
        if detector.name != settings.detector:
            raise ValueError(f"the session's detector is {detector.name}, the settings ask for {settings.detector}")
    own = detector is None
    detector = detector or get_detector(settings.detector)
    try:
        targets = template_targets(template, detector, settings, calibration, cache_dir, log)
        tcam = template_camera(template.keypoints, settings)
        query = SurfaceQuery(scan.vertices, scan.faces)
        if session is not None:  # (after the calibration, which resets Blender when it renders)
            scene = session.scene_for(scan, scan_path, settings, subject)
        else:
            scene = PreviewScene(scan, scan_path, _render_cfg(settings, settings.resolution), shaded=settings.shaded,
                                 subject=subject)
        try:
            return _loop(scan, scan_path, template, settings, init_landmarks, detector, targets, tcam, query, scene,
                         subject, log, t_start)
        finally:
            if session is None:
                scene.close()
    finally:
        if own:
            detector.close()


class AlignSession:
    """One detector and one Blender preview scene shared by a batch of alignments.

    ``align_scan(..., session=s)`` / ``run(..., session=s)`` (or :meth:`align`, :meth:`run`) swap
    each scan into the same scene (:meth:`PreviewScene.replace_mesh`) instead of resetting Blender
    and building a new one, and use the detector made once (MediaPipe's graphs are built per
    detector). The transforms are the same as with a fresh scene and detector per scan
    (tests/test_align.py). A new scene is built when there is none yet, when the render config
    differs (another resolution, sampler), or when something else reset Blender in between (a
    calibration, another PreviewScene). Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, settings: AlignSettings | None = None, detector: Detector | None = None):
        self.settings = settings or AlignSettings()
        self._own_detector = detector is None
        self.detector = detector or get_detector(self.settings.detector)
        self._scene = None
        self._cfg: dict | None = None
        self.scenes_built = 0  # Blender scenes set up so far
        self.meshes_swapped = 0  # alignments that reused the scene

    def scene_for(self, scan: Mesh, scan_path, settings: AlignSettings, subject: str):
        """The shared preview scene holding ``scan``, rendered with ``settings``' config."""
        from .rendering.scene import PreviewScene

        cfg = _render_cfg(settings, settings.resolution)
        if self._scene is not None and cfg == self._cfg and self._scene.is_current():
            self._scene.replace_mesh(scan, scan_path, shaded=settings.shaded, subject=subject)
            self.meshes_swapped += 1
        else:
            if self._scene is not None:
                self._scene.close()
                self._scene = None
            self._scene = PreviewScene(scan, scan_path, cfg, shaded=settings.shaded, subject=subject)
            self._cfg = cfg
            self.scenes_built += 1
        return self._scene

    def align(self, scan: Mesh, scan_path: str | Path | None, template, init_landmarks: np.ndarray | None = None,
              calibration: str | Path | None = None, subject: str | None = None, log=None,
              cache_dir: str | Path | None = None, settings: AlignSettings | None = None) -> AlignResult:
        """:func:`align_scan` in this session (``settings`` default: the session's)."""
        return align_scan(scan, scan_path, template, settings or self.settings, init_landmarks, calibration,
                          subject=subject, log=log, cache_dir=cache_dir, session=self)

    def run(self, scan_path: str | Path, template, out_dir: str | Path, init_landmarks_path=None, calibration=None,
            subject: str | None = None, log=None, settings: AlignSettings | None = None) -> dict:
        """:func:`run` in this session."""
        return run(scan_path, template, out_dir, settings or self.settings, init_landmarks_path, calibration,
                   subject, log, session=self)

    def close(self) -> None:
        if self._scene is not None:
            self._scene.close()
            self._scene = None
        if self._own_detector:
            self.detector.close()
            self._own_detector = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _check_scan(scan: Mesh, path, subject: str, settings: AlignSettings) -> None:
    if scan.n_vertices == 0 or scan.n_faces == 0:
        raise InputError("the scan mesh is empty", path, subject)
    if not np.isfinite(scan.vertices).all():
        raise InputError("the scan has non-finite vertex coordinates", path, subject)
    if settings.shaded:
        return
    has_texture = bool(scan.mtllib) and scan.face_uv is not None
    if scan.mtllib and scan.face_uv is None:
        raise InputError("the scan's material has no UV coordinates to map its texture (or use --shaded)", path,
                         subject)
    if not has_texture and scan.vertex_colors is None:
        raise InputError("the scan has no texture (MTL + image + UVs) or vertex colours: the landmark detectors need "
                         "its colours (or use --shaded to detect on a shaded render)", path, subject)


def check_init_landmarks(landmarks, template, path, subject: str) -> np.ndarray:
    """The scan's own landmarks as (k, 3) with k = 68 or the template's keypoint count, finite."""
    lm = np.asarray(landmarks, dtype=np.float64)
    n_t = template.keypoints.shape[0]
    if lm.ndim != 2 or lm.shape[1] != 3 or lm.shape[0] not in (68, n_t):
        raise InputError(f"wrong landmark count: {lm.shape[0] if lm.ndim == 2 else lm.shape} given, the "
                         f"template has {n_t} keypoints (68 or {n_t} x 3 expected)", path, subject)
    if not np.isfinite(lm).all():
        raise InputError("non-finite landmark coordinates", path, subject)
    return lm


def _start(scan, scan_path, template, settings, init_landmarks, detector, targets, query, scene, subject):
    """The first transform: from given landmarks, else the best candidate view."""
    if init_landmarks is not None:
        lm = check_init_landmarks(init_landmarks, template, None, subject)
        n = lm.shape[0]
        T = umeyama(lm, template.keypoints[:n], with_scale=True)
        return T, {"kind": "landmarks", "points": n}
    tried = 0
    best = None  # ((plausible, score), detection, camera, fit, residual mm)
    t_mm = _template_mm_per_unit(template)[0]
    for diagonal in (False, True):
        for cam in candidate_cameras(scan.vertices, settings, diagonal):
            tried += 1
            det = detector.detect(scene.render(cam, samples=settings.candidate_samples,
                                               denoise=settings.candidate_denoise))
            if det is None or det.n != detector.n_points or det.score < detector.candidate_min_score:
                continue
            # a face-only scan seen from behind is a hollow mask, and detectors find a face there too: its
            # landmarks fit the template's 3D points 13-15 mm apart (median), a front view's 1-3 mm
            lifted = lift(cam, det.points, query)
            fit = robust_similarity(lifted.points, targets.points, targets.use, settings.outlier_k, 0.0)
            res_mm = float(np.median(fit.residuals[targets.use])) * t_mm
            key = (res_mm <= settings.start_residual_mm, det.score)
            if best is None or key > best[0]:
                best = (key, det, cam, fit, res_mm)
            if settings.candidate_early_stop and key[0] and det.score >= detector.candidate_accept_score:
                break
        if best is not None and best[0][0]:
            break
    if best is None:
        raise AlignmentError(f"no face found by {detector.name} from any of {tried} candidate orientations",
                             scan_path, subject)
    (_, score), det, cam, fit, res_mm = best
    return fit.transform, {"kind": "automatic", "candidates": tried, "best_score": round(score, 4),
                           "start_residual_mm": round(res_mm, 3)}


def _loop(scan, scan_path, template, settings, init_landmarks, detector, targets, tcam, query, scene, subject, log,
          t_start) -> AlignResult:
    T, start = _start(scan, scan_path, template, settings, init_landmarks, detector, targets, query, scene, subject)
    log(f"start ({start['kind']}): scale {T.scale:.6g} ({scene.renders} renders, {scene.render_seconds:.1f} s)")
    centre = tcam.centre
    iters: list[Iteration] = []
    converged = False
    last = None
    history: list[np.ndarray] = []
    for it in range(1, settings.max_iterations + 1):
        t0 = time.perf_counter()
        cam = camera_in_scan(tcam.camera, T)
        image = scene.render(cam)
        det = detector.detect(image)
        if det is None or det.n != detector.n_points or det.score < detector.face_min_score:
            why = "no face" if det is None else f"a face with score {det.score:.2f} only (< {detector.face_min_score})"
            raise AlignmentError(f"{detector.name} finds {why} in the frontal render of iteration {it}", scan_path,
                                 subject)
        lifted = lift(cam, det.points, query)
        # the lifted points are on the scan (its frame): those of the last renders, from nearly the same
        # view, are averaged, which takes the detector's image-to-image jitter out of the fixed point
        history.append(lifted.points)
        src = np.mean(history[-max(1, settings.average):], axis=0)
        mm = settings.scan_mm_per_unit / T.scale  # mm per template unit under the current transform
        fit = robust_similarity(src, targets.points, targets.use, settings.outlier_k,
                                settings.outlier_floor_mm / mm)
        Tn = fit.transform
        rot, disp, dscale = transform_change(T, Tn, centre)
        mm_n = settings.scan_mm_per_unit / Tn.scale
        res = fit.residuals[fit.inliers] * mm_n
        iters.append(Iteration(it, round(det.score, 4), det.n, int(lifted.hit.sum()), int(fit.inliers.sum()),
                               round(float(np.median(res)), 4), round(float(np.sqrt(np.mean(res ** 2))), 4),
                               round(rot, 5), round(disp * mm_n, 5), round(dscale, 7),
                               round(time.perf_counter() - t0, 2)))
        log(f"iteration {it}: {fit.inliers.sum()}/{targets.use.sum()} inliers, median residual "
            f"{iters[-1].median_residual_mm:.2f} mm, change {rot:.3f} deg / {disp * mm_n:.3f} mm / {dscale:.2e}")
        last = (det, lifted, fit, image, cam)
        T = Tn
        if (it >= settings.min_iterations and rot <= settings.tol_rotation_deg
                and disp * mm_n <= settings.tol_translation_mm and dscale <= settings.tol_scale):
            converged = True
            break
    det, lifted, fit, image, cam = last
    result = AlignResult(T, settings.scan_mm_per_unit / T.scale, converged, iters, start, det, lifted, fit.inliers,
                         image, cam, targets, scene.renders, round(time.perf_counter() - t_start, 2),
                         detector.version())
    if not converged:
        raise AlignmentError(f"did not converge in {settings.max_iterations} iterations (last change "
                             f"{iters[-1].rotation_change_deg:.3f} deg, {iters[-1].translation_change_mm:.3f} mm, "
                             f"{iters[-1].scale_change:.2e})", scan_path, subject)
    last_it = iters[-1]
    if last_it.median_residual_mm > settings.max_median_residual_mm:
        raise AlignmentError(f"implausible fit: median landmark residual {last_it.median_residual_mm:.1f} mm "
                             f"(> {settings.max_median_residual_mm} mm)", scan_path, subject)
    if last_it.inliers < settings.min_inlier_fraction * targets.use.sum():
        raise AlignmentError(f"implausible fit: only {last_it.inliers} of {int(targets.use.sum())} landmarks agree",
                             scan_path, subject)
    return result


# ------------------------------------------------------------------------------------- outputs

def write_posed_copy(src_path: str | Path, T: Similarity, dst_path: str | Path) -> Path:
    """A copy of an OBJ (with its material and texture) moved by T: a "raw scan" in a known pose."""
    src_path, dst_path = Path(src_path), Path(dst_path)
    dst_path.parent.mkdir(parents=True, exist_ok=True)
    mesh = read_mesh(src_path)
    posed = mesh.copy(T.apply(mesh.vertices))
    posed.mtllib = copy_material(src_path, mesh, dst_path.parent, mesh.mtllib) if mesh.mtllib else None
    write_obj(dst_path, posed)
    return dst_path


def write_outputs(result: AlignResult, scan: Mesh, scan_path: Path, template, out_dir: Path, settings: AlignSettings,
                  subject: str) -> dict:
    """``aligned.obj`` (+ material), ``alignment.json``, ``frontal.png`` (landmarks drawn), written
    into a staging folder and moved into ``out_dir`` only when all are complete."""
    from .core import png

    with staged_outputs(out_dir, "align") as stage:
        T = result.transform
        aligned = scan.copy(T.apply(scan.vertices))
        # a shaded alignment never reads the material: one that is missing is left out, not an error
        keep_mtl = scan_path.suffix.lower() == ".obj" and bool(scan.mtllib) and not (
            settings.shaded and not (scan_path.parent / scan.mtllib).is_file())
        aligned.mtllib = copy_material(scan_path, scan, stage, "aligned.mtl") if keep_mtl else None
        write_obj(stage / "aligned.obj", aligned)
        used = result.targets.use & result.inliers
        png.write_png(stage / "frontal.png", draw(result.image, result.detection, used))
        t_mm, t_mm_src = _template_mm_per_unit(template)
        doc = {
            "subject": subject, "scan": str(scan_path.resolve()), "template": template.name,
            "convention": "aligned = scale * R @ x + t for every scan vertex x (column vectors)",
            "scale": T.scale, "R": T.R.tolist(), "t": T.t.tolist(),
            "mm_per_unit": result.mm_per_unit,
            "metrical_scale_note": "millimetres per unit of the aligned space = scan_mm_per_unit / scale",
            "scan_mm_per_unit": settings.scan_mm_per_unit,
            "template_mm_per_unit": t_mm, "template_mm_per_unit_source": t_mm_src,
            "template_rescaled": template.rescaled,  # REALY space = the template file x this (data.in_realy_space)
            "converged": result.converged, "start": result.start,
            "detector": settings.detector, "detector_version": result.detector_version,
            "correspondence": result.targets.source, "shaded": settings.shaded,
            "settings": asdict(settings),
            "iterations": [asdict(i) for i in result.iterations],
            "renders": result.renders, "seconds": result.seconds,
            "camera": {**result.camera.to_json(), "frame": "scan (input) frame"},
            "landmarks_2d": np.round(result.detection.points, 3).tolist(),
            "landmarks_3d_scan": np.round(result.lifted.points, 6).tolist(),
            "landmarks_3d_aligned": np.round(T.apply(result.lifted.points), 6).tolist(),
            "landmark_hit": result.lifted.hit.astype(int).tolist(),
            "landmark_used": used.astype(int).tolist(),
            "landmark_faces": result.lifted.faces.tolist(),
            "landmark_bary": np.round(result.lifted.bary, 6).tolist(),
            "made_by": provenance(),
        }
        (stage / "alignment.json").write_text(json.dumps(doc, indent=1))
    return doc


def run(scan_path: str | Path, template, out_dir: str | Path, settings: AlignSettings, init_landmarks_path=None,
        calibration=None, subject: str | None = None, log=None, detector: Detector | None = None,
        session: AlignSession | None = None) -> dict:
    """Read, align and write one subject (the CLI's unit of work); ``session``: see :class:`AlignSession`."""
    from .core.guard import check_input_file
    from .core.keypoints import read_points

    scan_path = Path(scan_path)
    subject = subject or scan_path.stem
    settings.check()
    check_input_file(scan_path, "scan", subject)
    scan = read_mesh(scan_path, subject)
    init = None
    if init_landmarks_path is not None:
        p = check_input_file(init_landmarks_path, "initial landmarks (--init-landmarks)", subject)
        if p.suffix.lower() == ".ljson":
            from .core.keypoints import read_ljson

            init = read_ljson(p, subject)
        else:
            init = read_points(p, subject)
        init = check_init_landmarks(init, template, p, subject)
    result = align_scan(scan, scan_path, template, settings, init, calibration, detector, subject, log,
                        session=session)
    return write_outputs(result, scan, scan_path, template, Path(out_dir), settings, subject)


def main_log(subject: str):
    """The progress lines of one subject, through the ``realy_build.align`` logger (the CLI shows them)."""
    return lambda msg: logger.info("%s: %s", subject, msg)


__all__ = ["AlignSettings", "AlignResult", "AlignSession", "AlignmentError", "DetectorUnavailable", "align_scan",
           "run", "lift",
           "robust_similarity", "template_camera", "camera_in_scan", "candidate_cameras", "calibrate"]
