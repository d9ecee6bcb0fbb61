"""The face's own frame and size from its iBUG-68 keypoints: the canonical face frame and the
millimetres per unit of a mesh.

numpy only: this module is imported inside Blender's own Python.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError

#: iBUG-68 outer eye corners (exocanthia).
OUTER_EYE_KEYPOINTS = (36, 45)
#: Adult exocanthion-exocanthion distance (Farkas), the suite's rule for a mesh's millimetres per unit.
OUTER_EYE_DISTANCE_MM = 90.0
NOSE_TIP = 30
RIGHT_EYE = tuple(range(36, 42))  # image left in a frontal view (subject's right)
LEFT_EYE = tuple(range(42, 48))


@dataclass(frozen=True)
class FaceFrame:
    """Canonical face frame: ``canonical = (p - origin) @ axes.T / scale``."""

    origin: np.ndarray  # (3,)
    axes: np.ndarray  # (3, 3) rows x (subject's right to left), y (up), z (towards the viewer)
    scale: float  # outer eye-corner distance 36-45, in mesh units

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - self.origin) @ self.axes.T / self.scale

    def directions(self, vectors: np.ndarray) -> np.ndarray:
        return np.asarray(vectors, dtype=np.float64) @ self.axes.T


def _as_ibug(keypoints: np.ndarray) -> np.ndarray:
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim != 2 or kp.shape[1] != 3 or kp.shape[0] < 68:
        raise InputError(f"need at least 68 keypoints in iBUG order as (k, 3) points, got shape {kp.shape}")
    return kp


def face_frame(keypoints: np.ndarray, anchors: str = "eyes") -> FaceFrame:
    """The canonical frame of iBUG-68 keypoints (eye line along x, nose towards +z).

    ``anchors="eyes"`` (the suite's frame): origin between the eye centres, x from the subject's
    right eye centre to the left one, y from the mouth's centre up to the eyes; keypoints whose
    nose points away are refused as mirrored.

    ``anchors="corners"``: the frame the synthetic shape model is defined in, origin at the mean
    of the 68 points, x from outer eye corner 36 to 45, y from the chin (8) up to the brows
    (19, 24); a mirrored layout flips z so that it points to the nose. It is kept as it is because
    every synthetic benchmark (and the official-parity pins measured on them) depends on it.
    """
    kp = _as_ibug(keypoints)
    a, b = OUTER_EYE_KEYPOINTS
    scale = float(np.linalg.norm(kp[b] - kp[a]))
    if not scale > 0:
        raise InputError("outer eye corners 36 and 45 coincide")
    if anchors == "corners":
        x = kp[b] - kp[a]
        x /= np.linalg.norm(x)
        up = 0.5 * (kp[19] + kp[24]) - kp[8]
        origin = kp[:68].mean(axis=0)
    elif anchors == "eyes":
        eye_r, eye_l = kp[list(RIGHT_EYE)].mean(0), kp[list(LEFT_EYE)].mean(0)
        x = eye_l - eye_r
        x /= np.linalg.norm(x)
        origin = 0.5 * (eye_r + eye_l)
        up = origin - kp[48:68].mean(0)
    else:
        raise ValueError(f"anchors must be 'eyes' or 'corners', not {anchors!r}")
    y = up - x * (up @ x)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    if (kp[NOSE_TIP] - origin) @ z < 0:
        if anchors == "eyes":  # nose tip must point at the viewer: keypoints are mirrored
            raise InputError("keypoints are not in iBUG order (the nose points away from the eye-to-eye x up frame)")
        z = -z
    return FaceFrame(origin, np.stack([x, y, z]), scale)


def mm_per_unit_from_keypoints(keypoints: np.ndarray) -> float:
    """A mesh's millimetres per unit from its outer eye corners (iBUG 36, 45), taken as
    :data:`OUTER_EYE_DISTANCE_MM` apart."""
    a, b = OUTER_EYE_KEYPOINTS
    keypoints = np.asarray(keypoints, dtype=np.float64)
    if keypoints.ndim != 2 or keypoints.shape[0] <= max(a, b):
        raise InputError(f"need iBUG keypoints {a} and {b} to estimate the mesh's units "
                         f"(have {keypoints.shape[0] if keypoints.ndim == 2 else 0}); give the millimetres per unit")
    d = float(np.linalg.norm(keypoints[a] - keypoints[b]))
    if not d > 0:
        raise InputError("outer eye corners (keypoints 36, 45) coincide; check the keypoints")
    return OUTER_EYE_DISTANCE_MM / d
