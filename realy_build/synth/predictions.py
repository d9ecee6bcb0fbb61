"""Sample predictions for a synthetic benchmark (perturbed truth, mean face, exact) and the
region-swap predictions of the region replacement experiment."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.geometry import ring_distance
from ..core.mesh import Mesh
from ..core.obj import write_obj
from ..core.transforms import Similarity, random_pose
from .options import SubjectTruth
from .shape import _gaussian_field


def make_region_swap_prediction(retopo_a: Mesh, retopo_b: Mesh, masks, region: str, blend_rings: int = 2,
                                align: bool = False) -> Mesh:
    """``S_L`` of subject A with ``region`` taken from subject B (same topology), blended at the border.

    With ``align``, B's region is first moved by the rigid transform that best fits
    it onto A's region (Umeyama over the region's vertices), so the swap changes the region's
    shape, not its place on the face. Region vertices are then B's; the ``blend_rings`` rings of
    vertices around the region move from B to A with a smoothstep weight (no step, and no crack
    since the topology is shared); all other vertices are A's. This is the region-replacement
    experiment of the REALY paper (Tables 3-4).
    """
    if retopo_a.n_vertices != retopo_b.n_vertices or not np.array_equal(retopo_a.faces, retopo_b.faces):
        raise InputError("region swap needs two meshes in the same topology")
    if region not in masks.regions:
        raise InputError(f"unknown region {region!r} (have {', '.join(masks.regions)})")
    inside = np.asarray(masks.regions[region])
    vb = retopo_b.vertices
    if align:
        from ..core.transforms import umeyama

        vb = umeyama(vb[inside], retopo_a.vertices[inside], with_scale=False).apply(vb)
    dist = ring_distance(retopo_a.faces, retopo_a.n_vertices, inside, blend_rings)
    u = dist / (blend_rings + 1.0)  # 0 in the region, 1 beyond the blend rings
    w_b = 1.0 - u * u * (3.0 - 2.0 * u)  # smoothstep from 1 (B) to 0 (A)
    w_b[dist > blend_rings] = 0.0
    w_b[dist == 0] = 1.0
    v = retopo_a.vertices + w_b[:, None] * (vb - retopo_a.vertices)
    v[dist == 0] = vb[dist == 0]
    v[dist > blend_rings] = retopo_a.vertices[dist > blend_rings]
    return retopo_a.copy(v)


@dataclass(frozen=True)
class SamplePrediction:
    subject_id: str
    path: Path
    kind: str
    error_mm: float
    transform: Similarity  # prediction = s R (aligned-frame shape) + t


PREDICTION_KINDS = ("perturbed", "mean", "exact")


def make_sample_predictions(truths: Sequence[SubjectTruth], template_mesh: Mesh, out_dir: str | Path, *,
                            kind: str = "perturbed", error_mm: float = 1.5, error_sigma_mm: float = 20.0,
                            n_error_rbfs: int = 8, seed: int = 0, transform: bool = True,
                            scale_range: tuple[float, float] = (0.5, 2.0), translation_mm: float = 500.0
                            ) -> list[SamplePrediction]:
    """Write ``<id>.obj`` predictions (template topology) for each subject, each in a random frame.

    ``kind``: ``"perturbed"`` = ``S_L`` plus a smooth random error (``n_error_rbfs`` Gaussian RBFs
    of width ``error_sigma_mm`` centred on random keypoints, 3D offsets of standard deviation
    ``error_mm``), ``"mean"`` = the template
    itself, ``"exact"`` = ``S_L``. With ``transform`` each is moved by a random similarity (as real
    reconstructions come in arbitrary frames); the evaluation must undo it.
    """
    if kind not in PREDICTION_KINDS:
        raise InputError(f"unknown prediction kind {kind!r} (choose {', '.join(PREDICTION_KINDS)})")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for t in truths:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1_000_003, int(t.subject_id)]))
        if kind == "mean":
            v = template_mesh.vertices.copy()
        else:
            v = t.retopo.vertices.copy()
        if kind == "perturbed" and n_error_rbfs > 0:
            mm = 1.0 / t.mm_per_unit
            pick = rng.choice(t.keypoints.shape[0], size=n_error_rbfs, replace=False)  # error on the face
            offs = rng.standard_normal((n_error_rbfs, 3)) * error_mm * mm
            v = v + _gaussian_field(v, t.keypoints[pick], np.full(n_error_rbfs, error_sigma_mm * mm), offs)
        sim = (random_pose(rng, scale_range, translation_mm / t.mm_per_unit, scale_law="uniform",
                           translation_law="radial") if transform
               else Similarity.identity())
        path = out_dir / f"{t.subject_id}.obj"
        write_obj(path, template_mesh.copy(sim.apply(v)))
        written.append(SamplePrediction(t.subject_id, path, kind, float(error_mm if kind == "perturbed" else 0.0), sim))
    return written


#: SynthOptions fields that shape the subjects (rather than how their scans are sampled)
