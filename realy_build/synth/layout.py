"""Writing a synthetic benchmark in the REALY layout (keypoints, region crops, metrical scales)
with its ``ground_truth/`` folder, and reading that truth back."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from .. import provenance
from ..core.console import signals_held
from ..core.errors import InputError, UsageError
from ..core.face import OUTER_EYE_DISTANCE_MM, OUTER_EYE_KEYPOINTS, mm_per_unit_from_keypoints
from ..core.fileio import OUTPUT_MARKER, atomic_path, pid_alive, replaceable_problem, staged_outputs, write_text_atomic
from ..core.geometry import vertex_normals
from ..core.guard import check_number
from ..core.keypoints import BarycentricKeypoints, read_points
from ..core.layout import GROUND_TRUTH_DIR, KEYPOINT_DIR, METRICAL_SCALE_FILE, REGION_DIR, REGIONS
from ..core.mesh import Mesh
from ..core.obj import read_obj, write_obj, write_points_obj
from ..core.region_cut import transfer
from ..core.transforms import Similarity, random_pose
from ..template_masks import face_part, region_vertex_sets
from .options import (
    MAX_SUBJECTS,
    MIN_METRICAL_SCALE_LINES,
    NPZ_DATE,
    SYNTH_FORMAT,
    SYNTH_JSON,
    RegionTruth,
    SubjectTruth,
    SynthOptions,
)
from .shape import ShapeModel, build_shape_model, sample_retopo
from .subdivide import Subdivision, build_subdivision


def _in_set(faces: np.ndarray, vertices: np.ndarray, n_vertices: int) -> np.ndarray:
    """Faces whose three vertices are all in ``vertices``."""
    mask = np.zeros(n_vertices, dtype=bool)
    mask[np.asarray(vertices, dtype=np.int64)] = True
    return mask[faces].all(axis=1)


def save_npz_deterministic(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez`` without timestamps (atomic): identical arrays give identical bytes."""
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
        for key in arrays:
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=NPZ_DATE)
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())


def _write_json(path: Path, data: Any) -> None:
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


# ---------------------------------------------------------------------------------- benchmark


@dataclass(frozen=True)
class _Prepared:
    face_tri: np.ndarray
    subdivision: Subdivision
    model: ShapeModel
    mm_per_unit: float
    region_vertices: dict[str, np.ndarray]
    region_faces: dict[str, np.ndarray]  # bool over template faces
    keypoints: np.ndarray
    masks: Any  # the template's region masks (core.region_cut cuts every subject's regions with them)


def _prepare(template: Mesh, keypoint_def: BarycentricKeypoints, masks, options: SynthOptions) -> _Prepared:
    keypoint_def.check_topology(template.n_faces)
    keypoints = keypoint_def.evaluate(template.vertices, template.faces)
    mpu = options.mm_per_unit or mm_per_unit_from_keypoints(keypoints)
    regions = region_vertex_sets(masks)
    for name, idx in regions.items():
        if idx.size and (idx.min() < 0 or idx.max() >= template.n_vertices):
            raise InputError(f"template mask {name!r} refers to vertex {int(idx.max())} but the template has "
                             f"{template.n_vertices} vertices (masks made for another template?)")
    face_tri = face_part(template, masks, options.face_margin_mm / mpu)
    if face_tri.size == 0:
        raise InputError("the template's face part is empty: check the template masks")
    region_faces = {r: _in_set(template.faces, v, template.n_vertices) for r, v in regions.items()}
    sub = build_subdivision(template.faces, face_tri, int(options.density))
    model = build_shape_model(template, keypoints, face_tri, mpu, options.bumps)
    return _Prepared(face_tri, sub, model, mpu, regions, region_faces, keypoints, masks)


def _subject_rng(seed: int, index: int) -> np.random.Generator:
    """One independent stream per subject: subject i is the same whatever the number of subjects."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def _express_in_faces(template_faces: np.ndarray, tri: np.ndarray, bary: np.ndarray, crop_faces: np.ndarray,
                      crop_source: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Re-express crop vertices in the source triangle of a crop face that uses them.

    A scan vertex on a template edge or corner is stored in one adjacent template triangle, which may
    lie outside the region; here every crop vertex gets a triangle of the crop (so of the region),
    with the same point (its weights move to the corners the two triangles share).
    """
    n = tri.shape[0]
    pick = np.zeros(n, dtype=np.int64)
    pick[crop_faces.ravel()] = np.repeat(crop_source, 3)
    old_corners = template_faces[tri]  # (n, 3)
    new_corners = template_faces[pick]
    same = old_corners[:, :, None] == new_corners[:, None, :]  # (n, old, new)
    w = np.einsum("nc,nck->nk", bary, same.astype(np.float64))
    lost = np.abs(bary.sum(axis=1) - w.sum(axis=1))
    if lost.size and lost.max() > 1e-12:  # pragma: no cover - a crop face always contains its vertices
        raise AssertionError("a crop vertex does not lie on its crop face's source triangle")
    return pick, w


def _make_subject(index: int, template: Mesh, keypoint_def: BarycentricKeypoints, prep: _Prepared,
                  options: SynthOptions, seed: int, write_root: Path, out_root: Path) -> SubjectTruth:
    sid = str(index)
    rng = _subject_rng(seed, index)
    size_factor = float(rng.uniform(*options.size_factor_range))
    ms = prep.mm_per_unit * size_factor  # mm per scan unit for this subject

    # S_L, rounded to what its OBJ stores so the scan lies on the written surface too
    retopo_v, params = sample_retopo(template, prep.model, ms, options, rng)
    retopo_v = np.round(retopo_v, options.precision)
    retopo = template.copy(retopo_v)
    keypoints = keypoint_def.evaluate(retopo_v, template.faces)

    # S_H: subdivided face part, new vertices jittered inside S_L's triangles
    sub = prep.subdivision
    bary = sub.barycentric(rng, options.jitter)
    src = sub.src_face
    scan_v = np.einsum("vc,vcd->vd", bary, retopo_v[template.faces[src]])
    scan_f = sub.sub_faces
    face_src = sub.sub_source

    # holes: disks around random scan points inside the regions
    if options.holes > 0:
        in_regions = np.zeros(template.n_faces, dtype=bool)
        for mask in prep.region_faces.values():
            in_regions |= mask
        cand = np.flatnonzero(in_regions[src])
        if cand.size:
            centres = scan_v[rng.choice(cand, size=int(options.holes), replace=True)]
            radii = rng.uniform(*options.hole_radius_mm, size=int(options.holes)) / ms
            gone = np.zeros(scan_v.shape[0], dtype=bool)
            tree = cKDTree(scan_v)
            for c, r in zip(centres, radii):
                gone[tree.query_ball_point(c, r)] = True
            keep = ~gone[scan_f].any(axis=1)
            scan_f, face_src = scan_f[keep], face_src[keep]
            used = np.unique(scan_f)
            remap = np.full(scan_v.shape[0], -1, dtype=np.int64)
            remap[used] = np.arange(used.size)
            scan_v, bary, src, scan_f = scan_v[used], bary[used], src[used], remap[scan_f]

    # noise along the scan normal (the stored (tri, bary) stay the noise-free foot point)
    if options.noise_mm > 0:
        normals = vertex_normals(scan_v, scan_f)
        scan_v = scan_v + normals * (rng.standard_normal(scan_v.shape[0]) * options.noise_mm / ms)[:, None]
    scan_v = np.round(scan_v, options.precision)
    scan = Mesh(scan_v, scan_f)

    raw = random_pose(rng, options.raw_scale_range, options.raw_translation_mm / ms, scale_law="uniform",
                      translation_law="radial")

    # regions: the one region cut (core.region_cut, the paper's five steps), on the exact S_L and its
    # keypoints, as the masks stage cuts a built benchmark with the S_L the wrap estimated
    try:
        cut = transfer(scan, retopo, prep.masks, keypoints, sid)
    except InputError as exc:
        raise InputError(f"{exc.problem} (holes too large, or the region mask lies outside the scanned face part)",
                         subject=sid) from None
    regions: dict[str, RegionTruth] = {}
    region_meshes: dict[str, Mesh] = {}
    for name in REGIONS:
        face_mask = cut.region_faces[name]
        sub_mesh, used = scan.submesh(face_mask)
        region_meshes[name] = sub_mesh
        tri, w = _express_in_faces(template.faces, src[used], bary[used], sub_mesh.faces, face_src[face_mask])
        regions[name] = RegionTruth(used, tri, w, prep.region_vertices[name], sub_mesh.n_faces)

    # ---- write (into the benchmark's staging folder: nothing is seen before the whole benchmark is done)
    gt, reg_dir = write_root / GROUND_TRUTH_DIR / sid, write_root / REGION_DIR / sid
    gt.mkdir(parents=True)
    reg_dir.mkdir(parents=True)
    write_obj(gt / "retopo.obj", retopo, precision=options.precision)
    write_obj(gt / "scan.obj", scan, precision=options.precision)
    write_obj(gt / "scan_raw.obj", Mesh(raw.apply(scan_v), scan_f), precision=options.raw_precision)
    _write_json(gt / "transform.json", {
        "convention": "raw = s * R @ aligned + t (column vectors); aligned = R.T @ (raw - t) / s",
        "aligned": "scan.obj", "raw": "scan_raw.obj", "units": "scan units (mm = units * mm_per_unit)",
        "mm_per_unit": ms, "s": float(raw.scale), **raw.to_json(),
    })
    arrays: dict[str, np.ndarray] = {"scan_tri": src.astype(np.int64), "scan_bary": bary}
    for name, reg in regions.items():
        arrays[f"{name}_scan_vertices"] = reg.scan_vertices.astype(np.int64)
        arrays[f"{name}_tri"] = reg.tri.astype(np.int64)
        arrays[f"{name}_bary"] = reg.bary
        arrays[f"{name}_template_vertices"] = reg.template_vertices.astype(np.int64)
    save_npz_deterministic(gt / "regions.npz", arrays)
    for name, mesh in region_meshes.items():
        write_obj(reg_dir / f"{name}.obj", mesh, precision=options.precision)
    write_points_obj(write_root / KEYPOINT_DIR / f"{sid}.obj", keypoints)
    gt_final = out_root / GROUND_TRUTH_DIR / sid

    return SubjectTruth(sid, ms, size_factor, retopo, keypoints, raw, regions, scan_v.shape[0], scan_f.shape[0],
                        gt_final, params)


#: The command that owns a benchmark folder (its :data:`~realy_build.core.fileio.OUTPUT_MARKER`).
SYNTH_OWNER = "realy-build synth"
#: What :func:`generate_benchmark` writes at the top of a benchmark folder (the CLI adds
#: ``template_masks/``, ``template_masks.png`` and, when asked, a predictions folder).
BENCHMARK_ENTRIES = (KEYPOINT_DIR, REGION_DIR, GROUND_TRUTH_DIR, METRICAL_SCALE_FILE, SYNTH_JSON, OUTPUT_MARKER)
_STAGE_TAG = "synth"
_OWN_STAGE = re.compile(rf"^\.{_STAGE_TAG}\.partial-(\d+)$")


def _is_synth_json(path: Path) -> bool:
    try:
        if not path.is_file() or path.stat().st_size > 1 << 26:  # never open a FIFO or a huge file
            return False
        return json.loads(path.read_text(encoding="utf-8")).get("format") == SYNTH_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def benchmark_root_problem(out_root: str | Path) -> str | None:
    """Why ``out_root`` may not receive a synthetic benchmark, or None when it may: it does not
    exist, is empty, holds only what a killed synth run left (its staging folder), or is an
    earlier synthetic benchmark (marked by :data:`SYNTH_OWNER`, or, written before the marker
    existed, with its ``synth.json``). Anything else (a real REALY benchmark, a home folder) is
    left alone: a benchmark there would replace its ``REALY_scan_region/`` and ``metrical_scale.txt``."""
    root = Path(out_root)
    problem = replaceable_problem(root, SYNTH_OWNER)
    if problem is None or not root.is_dir() or root.is_symlink():
        return problem
    if not os.path.lexists(root / OUTPUT_MARKER) and _is_synth_json(root / SYNTH_JSON):
        return None  # a benchmark of an earlier version of this command
    try:
        names = os.listdir(root)
    except OSError as exc:
        return f"cannot be read ({exc.strerror or exc})"
    leftovers = [n for n in names if (m := _OWN_STAGE.match(n)) is None or pid_alive(int(m[1]))]
    return problem if leftovers else None


def check_benchmark_root(out_root: str | Path, flag: str = "--out") -> None:
    """A :class:`UsageError` when :func:`benchmark_root_problem` finds one."""
    problem = benchmark_root_problem(out_root)
    if problem is not None:
        raise UsageError(f"{flag} {problem}", out_root)


def check_benchmark_arguments(n_subjects, seed, options: SynthOptions) -> None:
    """One-line :class:`UsageError` for a subject count, seed or option that cannot be used."""
    check_number(n_subjects, "the number of subjects", minimum=1, maximum=MAX_SUBJECTS, integer=True)
    check_number(seed, "the seed", minimum=0, integer=True)
    options.check()


def _missing_folders(path: Path) -> list[Path]:
    """``path`` and those of its parents that do not exist yet, deepest first."""
    missing = []
    for p in [path, *path.parents]:
        if os.path.lexists(p):
            break
        missing.append(p)
    return missing


#: ``extra_outputs(stage, truths)``: writes more files into the benchmark's staging folder (the
#: folder that becomes ``out_root``) and returns keys to add to ``synth.json``, or None.
ExtraOutputs = Callable[[Path, "list[SubjectTruth]"], "dict[str, Any] | None"]


def generate_benchmark(template_mesh: Mesh, template_keypoint_def: BarycentricKeypoints, masks, out_root: str | Path,
                       n_subjects: int, seed: int, options: SynthOptions | None = None, *,
                       template_name: str = "template", progress: bool = False,
                       extra_outputs: ExtraOutputs | None = None) -> list[SubjectTruth]:
    """Write a synthetic REALY benchmark of ``n_subjects`` (ids "1".."N") under ``out_root``.

    Layout (aligned frame): ``REALY_HIFI3D_keypoints/<id>.obj``, ``REALY_scan_region/<id>/<region>.obj``,
    ``metrical_scale.txt``; ground truth in ``ground_truth/<id>/`` (``retopo.obj``, ``scan.obj``,
    ``scan_raw.obj``, ``transform.json``, ``regions.npz``); ``synth.json`` marks a complete benchmark.
    The same seed gives byte-identical files.

    Everything is checked first (the arguments, the template and its masks, and that ``out_root``
    is new, empty or an earlier synthetic benchmark: :func:`benchmark_root_problem`), then written
    into a staging folder inside ``out_root`` and moved into place only when the whole benchmark is
    done (those entries of an earlier benchmark are replaced; other files in ``out_root`` are left
    alone). A failure or a stop signal leaves ``out_root`` as it was, and a folder this call
    created is removed again.
    """
    from tqdm import tqdm

    options = options or SynthOptions()
    check_benchmark_arguments(n_subjects, seed, options)
    out_root = Path(os.path.realpath(out_root))
    check_benchmark_root(out_root)
    prep = _prepare(template_mesh, template_keypoint_def, masks, options)
    created = _missing_folders(out_root)
    held = contextlib.ExitStack()
    try:
        with held, staged_outputs(out_root, _STAGE_TAG) as stage:
            for folder in (KEYPOINT_DIR, REGION_DIR, GROUND_TRUTH_DIR):
                (stage / folder).mkdir()
            truths = []
            for i in tqdm(range(1, n_subjects + 1), desc="synth subjects", unit="subject", disable=not progress):
                truths.append(_make_subject(i, template_mesh, template_keypoint_def, prep, options, seed, stage,
                                            out_root))
            scales = [t.mm_per_unit for t in truths]
            padded = scales + [scales[-1]] * max(0, MIN_METRICAL_SCALE_LINES - len(scales))
            write_text_atomic(stage / METRICAL_SCALE_FILE, "".join(f"{s:.18e}\n" for s in padded))
            extra = extra_outputs(stage, truths) if extra_outputs is not None else None
            _write_json(stage / SYNTH_JSON, {**_synth_json(template_mesh, template_keypoint_def, prep, options,
                                                           template_name, seed, n_subjects, truths, padded),
                                             **(extra or {})})
            write_text_atomic(stage / OUTPUT_MARKER, SYNTH_OWNER + "\n")
            held.enter_context(signals_held())  # the moves into place (leaving this block) are not cut short
            (out_root / SYNTH_JSON).unlink(missing_ok=True)  # incomplete until the new one is in place
    except BaseException:
        for folder in created:  # the folders this call made, when they stayed empty
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise
    return truths


def _synth_json(template_mesh: Mesh, template_keypoint_def: BarycentricKeypoints, prep: _Prepared,
                options: SynthOptions, template_name: str, seed: int, n_subjects: int, truths: list[SubjectTruth],
                padded: list[float]) -> dict[str, Any]:
    n_face_vertices = int(prep.subdivision.corner_vertices.size)
    return {
        "format": SYNTH_FORMAT,
        "template": template_name,
        "seed": int(seed),
        "n_subjects": int(n_subjects),
        "template_vertices": template_mesh.n_vertices,
        "template_face_vertices": n_face_vertices,
        "template_face_triangles": int(prep.face_tri.size),
        "mm_per_unit": prep.mm_per_unit,
        "mm_per_unit_source": ("SynthOptions.mm_per_unit (the template's known units)" if options.mm_per_unit else
                               f"outer eye corners {OUTER_EYE_KEYPOINTS} = {OUTER_EYE_DISTANCE_MM} mm"),
        "metrical_scale_padding_lines": len(padded) - len(truths),
        "keypoints": len(template_keypoint_def),
        "options": options.to_json(),
        "subjects": [{
            "id": t.subject_id, "mm_per_unit": t.mm_per_unit, "size_factor": t.size_factor,
            "scan_vertices": t.n_scan_vertices, "scan_faces": t.n_scan_faces,
            "scan_density": t.n_scan_vertices / n_face_vertices,
            "regions": {r: {"vertices": int(reg.scan_vertices.size), "faces": reg.n_faces}
                        for r, reg in t.regions.items()},
            "raw_transform": t.raw_transform.to_json(),
            "shape_parameters_mm": t.shape_parameters_mm,
        } for t in truths],
        "made_by": provenance(),
    }


SHAPE_FIELDS: tuple[str, ...] = ("size_factor_range", "scale_sd", "scale_limit", "global_rbf_count",
                                 "global_rbf_sigma_mm", "global_rbf_amplitude_sd_mm", "bumps", "amplitude_limit_sd")


def has_default_shape_model(out_root: str | Path) -> bool:
    """Whether the benchmark under ``out_root`` was generated with this code's default shape
    variation (its ``synth.json`` options); False when it is missing or unreadable. Benchmarks
    that reuse a generated folder call this so an older generator's subjects are not reused."""
    try:
        stored = json.loads((Path(out_root) / SYNTH_JSON).read_text())["options"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    current = json.loads(json.dumps(SynthOptions().to_json()))
    return all(stored.get(k) == current[k] for k in SHAPE_FIELDS)


def read_subject_truth(out_root: str | Path, subject_id: str) -> dict[str, Any]:
    """The ground truth of one subject as written by :func:`generate_benchmark` (for tests and later stages)."""

    gt = Path(out_root) / GROUND_TRUTH_DIR / str(subject_id)
    if not gt.is_dir():
        raise InputError("no ground truth for this subject (run `realy-build synth` first)", gt, str(subject_id))
    with np.load(gt / "regions.npz") as z:
        arrays = {k: z[k] for k in z.files}
    transform = json.loads((gt / "transform.json").read_text())
    return {"retopo": read_obj(gt / "retopo.obj", str(subject_id)), "scan": read_obj(gt / "scan.obj", str(subject_id)),
            "arrays": arrays,
            "raw_transform": Similarity.from_json(transform),
            "mm_per_unit": float(transform.get("mm_per_unit", transform.get("metrical_scale")))}  # old key name


def read_truths(out_root: str | Path) -> list[SubjectTruth]:
    """The subjects of a benchmark written by :func:`generate_benchmark` as :class:`SubjectTruth`
    records, read back from its files (S_L, keypoints, raw transform, mm per unit; the region
    records are left empty): what :func:`~realy_build.synth.make_sample_predictions` needs."""
    root = Path(out_root)
    try:
        ids = [str(s["id"]) for s in json.loads((root / SYNTH_JSON).read_text(encoding="utf-8"))["subjects"]]
    except (OSError, ValueError, KeyError, TypeError):
        raise InputError("not a synthetic benchmark (no readable synth.json)", root / SYNTH_JSON) from None
    out = []
    for sid in ids:
        t = read_subject_truth(root, sid)
        kp = read_points(root / KEYPOINT_DIR / f"{sid}.obj", sid)
        out.append(SubjectTruth(sid, t["mm_per_unit"], 1.0, t["retopo"], kp, t["raw_transform"], {}, 0, 0,
                                root / GROUND_TRUTH_DIR / sid, {}))
    return out
