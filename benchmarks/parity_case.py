"""Deterministic inputs for comparing ``realy-eval --protocol realy`` with the official REALY code.

Shared by ``benchmarks/compare_official.py`` (which measures the official numbers) and
``tests/test_official_parity.py`` (which checks ours against them), so both evaluate the very
same files. Nothing here runs or contains the official code.

The case:

* a synthetic benchmark from ``realy-build synth --template hifi3d --seed SEED --density D -n N``
  (REALY layout under ROOT: keypoints, scan regions, ``metrical_scale.txt``);
* predictions per topology, ``<pred_root>/<TOPOLOGY>/<id>.obj``:

  - ``HIFI3D``: each subject's S_L plus a smooth random error, in a random frame --
    :func:`realy_build.synth.make_sample_predictions` (``kind="perturbed"``, ``seed=SEED``), the
    same call ``realy-build synth --predictions`` makes, here applied to the S_L read back from
    ``ground_truth/<id>/retopo.obj`` so that an existing benchmark can be reused;
  - any other topology (``BFM09``, ``FLAME``, ...): the topology's mean shape
    ``<realy_data>/<T>.obj`` under a random similarity per subject (scale in [0.5, 2], uniform
    rotation, translation up to 3 bounding-box diagonals), seeded by (SEED, topology, subject);
    faces and UVs are kept as read (quads split (0,1,2),(0,2,3), as both readers do).

Subject ``i`` does not depend on N (the synth and the predictions use one random stream per
subject), so the first subjects of a 3-subject case are those of a 1-subject case.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import sys
import zlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np

REPO = Path(__file__).resolve().parents[1]
ANCHORS = REPO.parent / "shared" / "anchors"
REALY_DATA = ANCHORS / "realy_data"

REGIONS = ("nose", "mouth", "forehead", "cheek")
TOPOLOGIES = ("HIFI3D", "BFM09", "FLAME")
SEED = 7
DENSITY = 2
N_SUBJECTS = 3
KEYPOINT_DIR = "REALY_HIFI3D_keypoints"
REGION_DIR = "REALY_scan_region"
SCALE_FILE = "metrical_scale.txt"

MEAN_SHAPE_SCALE_RANGE = (0.5, 2.0)
MEAN_SHAPE_TRANSLATION_DIAGONALS = 3.0


def build_benchmark(root: str | Path, n_subjects: int = N_SUBJECTS, seed: int = SEED, density: int = DENSITY,
                    realy_data: str | Path = REALY_DATA) -> Path:
    """Run ``realy-build synth`` (in this process, its messages to stderr) into ``root``; returns ``root``."""
    from realy_build.cli import main as realy_build_main

    root = Path(root)
    with contextlib.redirect_stdout(sys.stderr):
        rc = realy_build_main(["synth", "--template", "hifi3d", "--realy-data", str(realy_data), "--out", str(root),
                               "-n", str(n_subjects), "--seed", str(seed), "--density", str(density), "--quiet"])
    if rc != 0:
        raise RuntimeError(f"realy-build synth failed with exit code {rc}")
    return root


def subject_ids(root: str | Path) -> list[str]:
    """Subject ids of a benchmark (from ``synth.json``), in order."""
    meta = json.loads((Path(root) / "synth.json").read_text())
    return [str(s["id"]) for s in meta["subjects"]]


def metrical_scales(root: str | Path) -> np.ndarray:
    return np.loadtxt(Path(root) / SCALE_FILE, ndmin=1, dtype=np.float64)


def write_hifi3d_predictions(root: str | Path, out_dir: str | Path, ids: list[str], seed: int = SEED,
                             realy_data: str | Path = REALY_DATA) -> list[Path]:
    """Perturbed S_L of each subject in a random frame (``make_sample_predictions``), ``out_dir/<id>.obj``."""
    from realy_build.core.obj import read_obj
    from realy_build.data import load_template
    from realy_build.synth import make_sample_predictions

    root = Path(root)
    tpl = load_template("hifi3d", realy_data=realy_data)
    scales = metrical_scales(root)
    truths = []
    for sid in ids:
        retopo = read_obj(root / "ground_truth" / sid / "retopo.obj", sid)
        truths.append(SimpleNamespace(subject_id=sid, retopo=retopo, mm_per_unit=float(scales[int(sid) - 1]),
                                      keypoints=tpl.keypoint_def.evaluate(retopo.vertices, tpl.mesh.faces)))
    preds = make_sample_predictions(truths, tpl.mesh, out_dir, kind="perturbed", seed=seed)
    return [p.path for p in preds]


def topology_salt(topology: str) -> int:
    return zlib.crc32(topology.encode("utf-8"))


def write_mean_shape_predictions(topology: str, out_dir: str | Path, ids: list[str], seed: int = SEED,
                                 realy_data: str | Path = REALY_DATA) -> list[Path]:
    """The topology's mean shape under a seeded random similarity per subject, ``out_dir/<id>.obj``."""
    from realy_build.core.obj import read_obj, write_obj
    from realy_build.core.transforms import random_pose

    mesh = read_obj(Path(realy_data) / f"{topology}.obj")
    diag = float(np.linalg.norm(mesh.vertices.max(0) - mesh.vertices.min(0)))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for sid in ids:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), topology_salt(topology), int(sid)]))
        sim = random_pose(rng, MEAN_SHAPE_SCALE_RANGE, MEAN_SHAPE_TRANSLATION_DIAGONALS * diag, scale_law="uniform",
                          translation_law="radial")
        path = out_dir / f"{sid}.obj"
        write_obj(path, mesh.copy(sim.apply(mesh.vertices)))
        paths.append(path)
    return paths


def write_predictions(root: str | Path, topology: str, out_dir: str | Path, ids: list[str], seed: int = SEED,
                      realy_data: str | Path = REALY_DATA) -> list[Path]:
    if topology == "HIFI3D":
        return write_hifi3d_predictions(root, out_dir, ids, seed, realy_data)
    return write_mean_shape_predictions(topology, out_dir, ids, seed, realy_data)


def build_case(work: str | Path, n_subjects: int = N_SUBJECTS, topologies=TOPOLOGIES, seed: int = SEED,
               density: int = DENSITY, realy_data: str | Path = REALY_DATA, bench: str | Path | None = None
               ) -> tuple[Path, list[str], dict[str, Path]]:
    """Benchmark (built in ``work/bench`` unless ``bench`` is given) and predictions ``work/predictions/<T>``.

    Returns (benchmark root, subject ids, {topology: prediction folder}). With ``bench`` the first
    ``n_subjects`` of its subjects are used (all of them if ``n_subjects`` is None).
    """
    work = Path(work)
    if bench is None:
        root = build_benchmark(work / "bench", n_subjects, seed, density, realy_data)
    else:
        root = Path(bench)
        if not (root / "synth.json").is_file():
            raise FileNotFoundError(f"{root} is not a finished synthetic benchmark (no synth.json)")
    ids = subject_ids(root)
    if n_subjects is not None:
        ids = ids[:n_subjects]
    folders = {}
    for topo in topologies:
        folder = work / "predictions" / topo
        if folder.exists():
            for old in folder.glob("*.obj"):
                old.unlink()
        write_predictions(root, topo, folder, ids, seed, realy_data)
        folders[topo] = folder
    return root, ids, folders


def subject_fingerprint(root: str | Path, prediction: str | Path, sid: str) -> str:
    """SHA-256 of everything one subject's evaluation reads: keypoints, 4 regions, its scale, the prediction."""
    root = Path(root)
    h = hashlib.sha256()
    files = [root / KEYPOINT_DIR / f"{sid}.obj", *(root / REGION_DIR / sid / f"{r}.obj" for r in REGIONS),
             Path(prediction)]
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    h.update(repr(float(metrical_scales(root)[int(sid) - 1])).encode())
    return h.hexdigest()


def parse_realy_error(path: str | Path) -> dict[str, dict[str, float]]:
    """``REALY_error.txt`` (``subject<TAB><TAB>nose<TAB>mouth<TAB>forehead<TAB>cheek``) -> {subject: {region: mm}}."""
    out: dict[str, dict[str, float]] = {}
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        cols = line.split("\t")
        if len(cols) != 6:
            raise ValueError(f"{path}: unexpected line {line!r}")
        out[cols[0]] = {r: float(v) for r, v in zip(REGIONS, cols[2:])}
    return out
