"""2D facial landmark detection: one interface, two offline backends with bundled weights.

=============  =========================================================  ======  =====================
backend        package (weights inside it, no network)                    points  order
=============  =========================================================  ======  =====================
``mediapipe``  ``mediapipe==0.10.21``: legacy FaceMesh, refine_landmarks   478     MediaPipe's mesh
``dlib``       ``dlib-bin`` + ``face-recognition-models`` (68-point        68      iBUG 300-W
               predictor; or Debian's ``libdlib-data``)
=============  =========================================================  ======  =====================

Both return pixel coordinates in the convention of :mod:`realy_build.core.camera` (OpenCV: pixel
centres on integers, x right, y down) and a detection score used to compare candidate
orientations: MediaPipe's face-detector confidence (0-1), dlib's HOG detector margin (about -1 to
3; a face is usually > 0). MediaPipe's normalised coordinates (0 = the image's left edge) are
shifted by half a pixel to that convention. MediaPipe points are not iBUG points: the alignment
stage relates them to a template by calibration (:mod:`realy_build.align`).

The detectors run on 8-bit RGB images; the landmarks of one face (the highest-scoring) are
returned, or None when no face is found.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DETECTORS = ("mediapipe", "dlib")

# MediaPipe's face-oval ring (mp.solutions.face_mesh.FACEMESH_FACE_OVAL): points on the silhouette of
# the face, whose position on the surface moves with the view (like iBUG's jaw line).
MEDIAPIPE_FACE_OVAL = (10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400, 377,
                       152, 148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109)
IBUG_JAW = tuple(range(17))
# The eyebrows (mp.solutions.face_mesh.FACEMESH_RIGHT_EYEBROW + FACEMESH_LEFT_EYEBROW; iBUG 17-26): on a
# shaded render there are no eyebrows to see, and the detectors place them from the face's overall shape.
MEDIAPIPE_BROWS = (46, 52, 53, 55, 63, 65, 66, 70, 105, 107, 276, 282, 283, 285, 293, 295, 296, 300, 334, 336)
IBUG_BROWS = tuple(range(17, 27))


@contextlib.contextmanager
def _quiet_native_stderr():
    """Silence what native code writes to file descriptor 2 (MediaPipe's start-up warnings, which
    absl prints from C++ before any logging can be configured); Python's own stderr is flushed first."""
    import os
    import sys

    try:
        sys.stderr.flush()
        fd = os.dup(2)
    except (OSError, ValueError):  # no real descriptor 2 (embedded interpreters)
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(fd, 2)
        os.close(fd)


class DetectorUnavailable(RuntimeError):
    """The backend's package is not installed; the message says what to install."""


@dataclass
class Detection:
    points: np.ndarray  # (n, 2) float64 pixels, OpenCV convention
    score: float
    detector: str
    box: tuple[float, float, float, float]  # x0, y0, x1, y1 of the detected face (pixels)

    @property
    def n(self) -> int:
        return int(self.points.shape[0])


class Detector:
    name = ""
    n_points = 0
    contour: tuple[int, ...] = ()  # silhouette points: view-dependent on the surface
    brows: tuple[int, ...] = ()  # eyebrow points: guessed from the shape on an untextured render
    candidate_min_score = 0.0  # the automatic start ignores candidate views scoring below this
    face_min_score = 0.0  # a frontal render of the aligned scan must score at least this
    # the automatic start stops at the first candidate view scoring this much (a clear, upright face:
    # the iterations refine the pose from any such start); infinite: every candidate is tried
    candidate_accept_score = float("inf")

    def detect(self, rgb: np.ndarray) -> Detection | None:  # pragma: no cover - interface
        raise NotImplementedError

    def version(self) -> str:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        pass


def _rgb(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {img.dtype} {img.shape}")
    return np.ascontiguousarray(img[..., :3])


class MediaPipeDetector(Detector):
    """MediaPipe's legacy FaceMesh (478 points with the iris refinement), static-image mode."""

    name = "mediapipe"
    n_points = 478
    contour = MEDIAPIPE_FACE_OVAL
    brows = MEDIAPIPE_BROWS
    # the face detector's confidence. Faceless shapes score up to 0.66 in candidate views (a shaded egg
    # or torus); james' best candidate view scores 0.77-0.96 (shaded to textured), his frontal renders
    # 0.87-0.91 shaded and 0.95 textured.
    candidate_min_score = 0.5
    face_min_score = 0.8
    # above every faceless shape's and every side view's score seen (0.66-0.68); a frontal view of a
    # shaded synthetic scan scores 0.93 (BENCHMARKS.md, "realy-build run")
    candidate_accept_score = 0.9

    def __init__(self, min_confidence: float = 0.3):
        try:
            import mediapipe as mp
            solutions = mp.solutions
        except (ImportError, AttributeError) as exc:
            raise DetectorUnavailable(
                "the mediapipe detector needs mediapipe 0.10.21 (the last release with the legacy FaceMesh and its "
                "bundled model): pip install --no-deps mediapipe==0.10.21 absl-py attrs flatbuffers "
                f"'protobuf>=4.25.3,<5' (or --detector dlib) ({exc})") from None
        self._mp = mp
        with _quiet_native_stderr():
            self._mesh = solutions.face_mesh.FaceMesh(static_image_mode=True, refine_landmarks=True, max_num_faces=1,
                                                      min_detection_confidence=min_confidence)
            # the short-range detector (faces within ~2 m, as in a frontal render that the face fills) and
            # the full-range one; the score is the larger of the two
            self._det = [solutions.face_detection.FaceDetection(model_selection=m,
                                                                min_detection_confidence=min_confidence)
                         for m in (0, 1)]

    def version(self) -> str:
        return f"mediapipe {getattr(self._mp, '__version__', '?')} FaceMesh refine_landmarks"

    def detect(self, rgb: np.ndarray) -> Detection | None:
        img = _rgb(rgb)
        H, W = img.shape[:2]
        score = 0.0
        with _quiet_native_stderr():  # the graphs warn on stderr about their own configuration
            for det in self._det:
                res = det.process(img)
                if res.detections:
                    score = max(score, max(float(d.score[0]) for d in res.detections))
            res = self._mesh.process(img)
        if not res.multi_face_landmarks:
            return None
        lm = res.multi_face_landmarks[0].landmark
        pts = np.array([(p.x * W - 0.5, p.y * H - 0.5) for p in lm], dtype=np.float64)
        box = (float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max()))
        return Detection(pts, score, self.name, box)

    def close(self) -> None:
        self._mesh.close()
        for det in self._det:
            det.close()


def _dlib_model() -> Path:
    try:
        import face_recognition_models

        path = Path(face_recognition_models.pose_predictor_model_location())
        if path.is_file():
            return path
    except ImportError:
        pass
    for cand in (Path("/usr/share/dlib/shape_predictor_68_face_landmarks.dat"),):
        if cand.is_file():
            return cand
    raise DetectorUnavailable("the dlib detector needs the 68-point model: pip install face-recognition-models==0.3.0 "
                              "(or Debian's libdlib-data)")


class DlibDetector(Detector):
    """dlib's HOG face detector + the 68-point shape predictor (iBUG 300-W order)."""

    name = "dlib"
    n_points = 68
    contour = IBUG_JAW
    brows = IBUG_BROWS

    def __init__(self, upsample: int = 1):
        try:
            import dlib
        except ImportError as exc:
            raise DetectorUnavailable("the dlib detector needs dlib: pip install dlib-bin==20.0.1.post1 "
                                      f"face-recognition-models==0.3.0 (or --detector mediapipe) ({exc})") from None
        self._dlib = dlib
        self._model = _dlib_model()
        self._face = dlib.get_frontal_face_detector()
        self._shape = dlib.shape_predictor(str(self._model))
        self.upsample = upsample

    def version(self) -> str:
        return f"dlib {self._dlib.__version__} HOG + {self._model.name}"

    def detect(self, rgb: np.ndarray) -> Detection | None:
        img = _rgb(rgb)
        rects, scores, _ = self._face.run(img, self.upsample, -0.5)
        if not len(rects):
            return None
        k = int(np.argmax(scores))
        r = rects[k]
        shape = self._shape(img, r)
        pts = np.array([(p.x, p.y) for p in shape.parts()], dtype=np.float64)
        return Detection(pts, float(scores[k]), self.name,
                         (float(r.left()), float(r.top()), float(r.right()), float(r.bottom())))


def get_detector(name: str) -> Detector:
    """A detector by name; :class:`DetectorUnavailable` says what to install when it is missing."""
    if name == "mediapipe":
        return MediaPipeDetector()
    if name == "dlib":
        return DlibDetector()
    raise ValueError(f"unknown detector {name!r} (choose from {', '.join(DETECTORS)})")


def draw(rgb: np.ndarray, det: Detection, used: np.ndarray | None = None) -> np.ndarray:
    """A copy of the image with the landmarks drawn (green: used in the solve, red: rejected)."""
    import cv2

    out = np.ascontiguousarray(_rgb(rgb).copy())
    r = max(1, int(round(out.shape[0] / 400)))
    for i, (x, y) in enumerate(det.points):
        ok = used is None or bool(used[i])
        cv2.circle(out, (int(round(x)), int(round(y))), r, (40, 220, 40) if ok else (230, 40, 40), -1,
                   lineType=cv2.LINE_AA)
    return out
