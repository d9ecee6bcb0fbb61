"""Writing a basis: NAME.npz, NAME.mat, the variation meshes, the figures and NAME_report.json, all at once."""

from __future__ import annotations

import json
import logging
import zipfile
from pathlib import Path

import numpy as np

from realy_build import provenance
from realy_build.core.fileio import OUTPUT_MARKER, atomic_path, staged_outputs
from realy_build.core.mesh import Mesh
from realy_build.core.obj import write_obj

from .figures import Renderer, plot_measures, plot_variations
from .model import Basis

log = logging.getLogger(__name__)

#: who writes NAME_meshes/: its marker file says so, and only such a folder is ever replaced
OWNER = "realy-eval basis"


def output_path(out: str | Path) -> Path:
    """``--out`` as the .npz it names: ``NAME.npz`` as given, any other name with ``.npz`` appended
    (``model.v2`` -> ``model.v2.npz``)."""
    out = Path(out)
    return out if out.suffix == ".npz" else out.with_name(out.name + ".npz")


def save_npz(basis: Basis, path: Path) -> None:
    arrays = {"mean": basis.mean, "mu_shape": basis.mean.reshape(1, -1), "components": basis.components,
              "eigenvalues": basis.eigenvalues, "std": basis.std,
              "explained_variance_ratio": basis.explained_variance_ratio,
              "all_eigenvalues": basis.all_eigenvalues, "total_variance": np.array(basis.total_variance),
              "triangles": basis.triangles, "n_meshes": np.array(basis.n_meshes),
              "procrustes": np.array(basis.procrustes), "names": np.array(basis.names)}
    for name in ("uv", "face_uv", "keypoints", "keypoint_triangles", "keypoint_bary"):
        v = getattr(basis, name)
        if v is not None:
            arrays[name] = v
    # np.savez's own zip file, interrupted (SIGTERM), is closed later by the garbage collector on a
    # closed file, with a traceback on stderr: the same .npz, written with context managers instead
    with atomic_path(path) as tmp, open(tmp, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED) as zf:
        for key, value in arrays.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def save_mat(basis: Basis, path: Path) -> None:
    """HIFI3D-style keys: mu_shape 1 x 3n, basis_shape k x 3n, EVs k, tri (1-based), keypoints (1-based)."""
    from scipy.io import savemat

    d = {"mu_shape": basis.mean.reshape(1, -1), "basis_shape": basis.components, "EVs": basis.eigenvalues,
         "tri": basis.triangles + 1, "explained_variance_ratio": basis.explained_variance_ratio}
    if basis.keypoints is not None:
        d["keypoints"] = basis.keypoints + 1
    if basis.uv is not None:
        d["uv"] = basis.uv
    if basis.face_uv is not None:
        d["tri_uv"] = basis.face_uv + 1
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            savemat(fh, d, do_compression=False, oned_as="row")


def load_npz(path: str | Path) -> Basis:
    z = np.load(path, allow_pickle=False)
    get = lambda k: z[k] if k in z.files else None  # noqa: E731
    return Basis(z["mean"], z["components"], z["eigenvalues"], z["explained_variance_ratio"],
                 float(z["total_variance"]), z["all_eigenvalues"], z["triangles"], int(z["n_meshes"]),
                 [str(s) for s in z["names"]], str(z["procrustes"]), get("uv"), get("face_uv"), get("keypoints"),
                 get("keypoint_triangles"), get("keypoint_bary"))


def write_variation_meshes(basis: Basis, folder: Path, k: int = 3, sigmas: float = 3.0) -> list[tuple[str, Path]]:
    """mean.obj and pc{i}_plus3sd.obj / pc{i}_minus3sd.obj for the first k components (with UVs)."""
    folder.mkdir(parents=True, exist_ok=True)
    made = []

    def mesh(v):
        return Mesh(v, basis.triangles, basis.uv, basis.face_uv)

    write_obj(folder / "mean.obj", mesh(basis.mean))
    made.append(("mean", folder / "mean.obj"))
    for i in range(min(k, basis.k)):
        for sign, tag in ((1, "plus"), (-1, "minus")):
            c = np.zeros(i + 1)
            c[i] = sign * sigmas * basis.std[i]
            p = folder / f"pc{i + 1}_{tag}{sigmas:g}sd.obj"
            write_obj(p, mesh(basis.shape(c)))
            made.append((f"PC{i + 1} {'+' if sign > 0 else '-'}{sigmas:g} sd", p))
    return made


def write_all(basis: Basis, out: Path, meas: dict | None, k_vis: int = 3, keypoint_positions=None,
              plot: str = "auto", renderer: Renderer | None = None) -> dict:
    """NAME.npz, NAME.mat, NAME_meshes/ (mean, +-3 sd), NAME_variations.png, NAME_report.json and
    NAME_measures.png beside ``out``: written into a hidden staging folder (``.NAME.partial-PID``),
    then moved into place; NAME_meshes/ carries the :data:`OUTPUT_MARKER` of :data:`OWNER`."""
    out = output_path(out)
    name = out.stem
    with staged_outputs(out.parent, name) as stage:
        save_npz(basis, stage / f"{name}.npz")
        save_mat(basis, stage / f"{name}.mat")
        meshes = write_variation_meshes(basis, stage / f"{name}_meshes", k_vis)
        (stage / f"{name}_meshes" / OUTPUT_MARKER).write_text(OWNER + "\n", encoding="utf-8")
        how = plot_variations(basis, meshes, stage / f"{name}_variations.png", keypoint_positions, plot, renderer)
        report = {"n_meshes": basis.n_meshes, "n_vertices": int(basis.mean.shape[0]), "components": basis.k,
                  "explained_variance": float(basis.explained_variance_ratio.sum()),
                  "total_variance": basis.total_variance, "procrustes": basis.procrustes,
                  "eigenvalues": basis.eigenvalues.tolist(), "std": basis.std.tolist(),
                  "explained_variance_ratio": basis.explained_variance_ratio.tolist(),
                  "files": {"npz": f"{name}.npz", "mat": f"{name}.mat", "meshes": f"{name}_meshes/",
                            "variations_png": f"{name}_variations.png", "variations_rendered_with": how},
                  "timing_s": basis.info, "made_by": provenance()}
        if meas is not None:
            report["measures"] = meas
            plot_measures(meas, stage / f"{name}_measures.png")
            report["files"]["measures_png"] = f"{name}_measures.png"
        (stage / f"{name}_report.json").write_text(json.dumps(report, indent=1))
        from realy_build.core.console import check_stop

        check_stop()  # a stop that came while writing (and was swallowed): nothing is moved into place
    return report
