"""The seeded shape variation that turns the template into a subject's S_L: a global linear map,
smooth radial fields and regional bumps, all in millimetres."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..core.errors import InputError
from ..core.face import face_frame
from ..core.geometry import vertex_normals
from ..core.mesh import Mesh
from .options import Bump, SynthOptions


def _snap_forward(template: Mesh, candidates: np.ndarray, point: np.ndarray, axes: np.ndarray,
                  radius: float) -> int:
    """The front-most candidate vertex near the forward ray through ``point`` (the skin, not the inside)."""
    rel = (template.vertices[candidates] - point) @ axes.T
    lateral = np.hypot(rel[:, 0], rel[:, 1])
    near = lateral <= radius
    if not near.any():
        return int(candidates[np.argmin(lateral)])
    pick = np.flatnonzero(near)
    return int(candidates[pick[np.argmax(rel[pick, 2])]])


@dataclass(frozen=True)
class _BumpSite:
    name: str
    centre: np.ndarray  # (3,) on the template surface
    direction: np.ndarray  # (3,) unit
    sigma_mm: float
    amplitude_sd_mm: float
    pair_index: int  # index of the amplitude this site shares
    asymmetry: float


@dataclass(frozen=True)
class ShapeModel:
    """The template-dependent part of the shape variation, computed once per template."""

    centre: np.ndarray
    axes: np.ndarray
    sites: tuple[_BumpSite, ...]
    n_parameters: int
    face_vertices: np.ndarray  # template vertices of the scanned face part (global RBF centres)


def build_shape_model(template: Mesh, keypoints: np.ndarray, face_tri: np.ndarray, mm_per_unit: float,
                      bumps: Sequence[Bump]) -> ShapeModel:
    frame = face_frame(keypoints, anchors="corners")
    centre, axes = frame.origin, frame.axes
    face_vertices = np.unique(template.faces[face_tri])
    normals = vertex_normals(template.vertices, template.faces)
    tree = cKDTree(template.vertices[face_vertices])
    sites = []
    for p_idx, bump in enumerate(bumps):
        for g in bump.centres:
            if max(g) >= keypoints.shape[0]:
                raise InputError(f"shape parameter {bump.name!r} uses keypoint {max(g)} but the template has "
                                 f"{keypoints.shape[0]} keypoints")
            c = keypoints[list(g)].mean(axis=0) + (np.asarray(bump.offset_mm) / mm_per_unit) @ axes
            vid = _snap_forward(template, face_vertices, c, axes, radius=3.0 / mm_per_unit)
            pos = template.vertices[vid]
            if bump.direction == "normal":
                near = face_vertices[tree.query_ball_point(pos, 0.5 * bump.sigma_mm / mm_per_unit)]
                d = normals[near].sum(axis=0)
            elif bump.direction == "lateral":
                side = np.sign((pos - centre) @ axes[0]) or 1.0
                d = side * axes[0]
            else:
                raise InputError(f"shape parameter {bump.name!r}: unknown direction {bump.direction!r}")
            sites.append(_BumpSite(bump.name, pos, d / np.linalg.norm(d), bump.sigma_mm, bump.amplitude_sd_mm,
                                   p_idx, bump.asymmetry))
    return ShapeModel(centre, axes, tuple(sites), len(bumps), face_vertices)


def _gaussian_field(points: np.ndarray, centres: np.ndarray, sigma: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Sum of Gaussian RBFs: ``sum_i vectors_i exp(-|x - c_i|^2 / (2 sigma_i^2))`` at every point."""
    if centres.shape[0] == 0:
        return np.zeros_like(points)
    d2 = ((points[:, None, :] - centres[None, :, :]) ** 2).sum(axis=2)
    return np.exp(-d2 / (2.0 * sigma[None, :] ** 2)) @ vectors


def sample_retopo(template: Mesh, model: ShapeModel, mm_per_unit: float, options: SynthOptions,
                  rng: np.random.Generator) -> tuple[np.ndarray, dict[str, list[float]]]:
    """``S_L`` vertices: template + global smooth deformation + region bumps (all C-infinity)."""
    lim = options.amplitude_limit_sd
    x = template.vertices
    mm = 1.0 / mm_per_unit  # units per millimetre for this subject
    params: dict[str, list[float]] = {}

    # region-level bumps (shared amplitude per parameter, relative asymmetry per side)
    base = np.clip(rng.standard_normal(model.n_parameters), -lim, lim)
    centres, sigmas, vectors = [], [], []
    for site in model.sites:
        asym = np.clip(rng.standard_normal(), -lim, lim) * site.asymmetry
        amp_mm = base[site.pair_index] * site.amplitude_sd_mm * (1.0 + asym)
        params.setdefault(site.name, []).append(float(amp_mm))
        centres.append(site.centre)
        sigmas.append(site.sigma_mm * mm)
        vectors.append(site.direction * amp_mm * mm)

    # global low-frequency deformation: a few wide RBFs with random 3D offsets on the face
    k = options.global_rbf_count
    pick = rng.choice(model.face_vertices.size, size=k, replace=False) if k else np.zeros(0, dtype=np.int64)
    offs = np.clip(rng.standard_normal((k, 3)), -lim, lim) * options.global_rbf_amplitude_sd_mm
    params["global_rbf_offsets"] = offs.ravel().tolist()
    centres.extend(x[model.face_vertices[pick]])
    sigmas.extend([options.global_rbf_sigma_mm * mm] * k)
    vectors.extend(offs * mm)

    disp = _gaussian_field(x, np.asarray(centres).reshape(-1, 3), np.asarray(sigmas),
                           np.asarray(vectors).reshape(-1, 3))

    # global anisotropic scale along the face axes, about the face centre
    scale = 1.0 + np.clip(rng.standard_normal(3) * options.scale_sd, -options.scale_limit, options.scale_limit)
    params["scale"] = scale.tolist()
    A = model.axes.T @ np.diag(scale) @ model.axes
    return model.centre + (x + disp - model.centre) @ A.T, params
