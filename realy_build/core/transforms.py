"""Similarity and rigid transforms between corresponding point sets.

Convention everywhere: ``y = scale * R @ x + t`` (row vectors in code: ``y = scale * x @ R.T + t``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Similarity:
    scale: float
    R: np.ndarray  # (3, 3)
    t: np.ndarray  # (3,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points) @ self.R.T + self.t

    def inverse(self) -> Similarity:
        Rt = self.R.T
        return Similarity(1.0 / self.scale, Rt, -(Rt @ self.t) / self.scale)

    def compose(self, first: Similarity) -> Similarity:
        """``self ∘ first`` (apply ``first``, then ``self``)."""
        return Similarity(self.scale * first.scale, self.R @ first.R, self.scale * (self.R @ first.t) + self.t)

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.scale * self.R
        m[:3, 3] = self.t
        return m

    def to_json(self) -> dict:
        return {"scale": float(self.scale), "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> Similarity:
        return cls(float(d["scale"]), np.asarray(d["R"], dtype=float), np.asarray(d["t"], dtype=float))

    @classmethod
    def identity(cls) -> Similarity:
        return cls(1.0, np.eye(3), np.zeros(3))


def umeyama(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None,
            with_scale: bool = True, allow_reflection: bool = False) -> Similarity:
    """Least-squares similarity (or rigid) transform mapping ``source`` onto ``target``.

    Umeyama (1991), "Least-squares estimation of transformation parameters between two point
    patterns", eqs. 40-42, with optional per-point weights. Reflection-safe unless
    ``allow_reflection``: the determinant of R is forced to +1.
    """
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"point sets must both be (n, 3), got {src.shape} and {dst.shape}")
    w = np.ones(src.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    wsum = w.sum()
    if wsum <= 0:
        raise ValueError("weights must have a positive sum")
    w = w / wsum
    mu_s = w @ src
    mu_d = w @ dst
    xs = src - mu_s
    xd = dst - mu_d
    cov = (xd * w[:, None]).T @ xs  # target x source covariance
    U, S, Vt = np.linalg.svd(cov)
    d = np.ones(3)
    if not allow_reflection and np.linalg.det(U) * np.linalg.det(Vt) < 0:
        d[2] = -1.0
    R = U @ np.diag(d) @ Vt
    if with_scale:
        var_s = float(w @ np.einsum("ij,ij->i", xs, xs))
        scale = float((S * d).sum() / var_s) if var_s > 0 else 1.0
    else:
        scale = 1.0
    t = mu_d - scale * R @ mu_s
    return Similarity(scale, R, t)


def realy_similarity(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None,
                     with_scale: bool = True) -> Similarity:
    """The similarity solve of the public REALY code (``utils/util.py: fit_icp_RT``).

    It differs from :func:`umeyama` in two ways, reproduced here for ``--protocol realy``:
    R = U V^T with no reflection check, and the scale is a ratio of L1 norms,
    ``sum|target - mean| / sum|R (source - mean)|``, instead of the least-squares scale.
    Weights act like repeating points (the REALY code stacks repeated keypoints).
    """
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    w = np.ones(src.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    wn = w / w.sum()
    mu_s = wn @ src
    mu_d = wn @ dst
    xs = src - mu_s
    xd = dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    U, _, Vt = np.linalg.svd(cov)
    R = U @ Vt
    if with_scale:
        scale = float((w[:, None] * np.abs(xd)).sum() / (w[:, None] * np.abs(xs @ R.T)).sum())
    else:
        scale = 1.0
    t = wn @ (dst - scale * src @ R.T)
    return Similarity(scale, R, t)


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray | None = None) -> float:
    """Angle in degrees of the rotation ``Ra`` or, given ``Rb``, of the relative rotation ``Ra Rb^T``
    (the angle between two camera or pose orientations)."""
    R = np.asarray(Ra) if Rb is None else np.asarray(Ra) @ np.asarray(Rb).T
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation uniformly distributed over SO(3) (from a random unit quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    a, b, c, d = q
    return np.array([
        [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
        [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
        [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d],
    ])


def random_pose(rng: np.random.Generator, scale_range: tuple[float, float] = (0.5, 2.0),
                translation: float = 500.0, scale_law: str = "log-uniform",
                translation_law: str = "cube") -> Similarity:
    """A random similarity, drawn in this order: the scale in ``scale_range`` (``"log-uniform"`` or
    ``"uniform"``), a rotation uniform over SO(3), then the translation: uniform in the cube
    [-translation, translation]^3 (``"cube"``), or of uniformly random direction and a length uniform
    in [0, translation] (``"radial"``, the synthetic benchmarks' law)."""
    lo, hi = scale_range
    if scale_law == "log-uniform":
        s = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    elif scale_law == "uniform":
        s = float(rng.uniform(lo, hi))
    else:
        raise ValueError(f"scale_law must be 'log-uniform' or 'uniform', not {scale_law!r}")
    R = random_rotation(rng)
    if translation_law == "cube":
        t = rng.uniform(-translation, translation, 3)
    elif translation_law == "radial":
        d = rng.standard_normal(3)
        t = d / np.linalg.norm(d) * rng.uniform(0.0, translation)
    else:
        raise ValueError(f"translation_law must be 'cube' or 'radial', not {translation_law!r}")
    return Similarity(s, R, t)
