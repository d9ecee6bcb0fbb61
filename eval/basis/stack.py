"""Reading a folder of same-topology meshes into one (meshes, vertices, 3) array, in worker processes."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from realy_build.core import guard
from realy_build.core.console import die_with_parent
from realy_build.core.errors import InputError
from realy_build.core.mesh import Mesh, read_mesh

log = logging.getLogger(__name__)


MESH_SUFFIXES = (".obj", ".ply")


def list_meshes(folder: str | Path) -> list[Path]:
    """The meshes (``.obj``, ``.ply``) directly in ``folder``, by name; hidden files (``.NAME``) are
    skipped, and an entry with a mesh suffix that is not a readable regular file (a folder, a FIFO, a
    broken link) is a one-line error naming it."""
    folder = guard.check_input_dir(folder, "mesh folder (--meshes)")
    try:
        names = sorted(os.listdir(folder))
    except OSError as exc:
        raise InputError(f"mesh folder cannot be read ({exc.strerror or exc})", folder) from None
    files = [folder / n for n in names if not n.startswith(".") and Path(n).suffix.lower() in MESH_SUFFIXES]
    for path in files:
        guard.check_input_file(path, "mesh")
    if not files:
        raise InputError("no meshes (.obj, .ply) in the folder", folder)
    return files


_FIRST: dict = {}


def _init_reader(first_name: str, n: int, faces: np.ndarray, parent_pid: int | None = None) -> None:
    if parent_pid is not None:  # a pool worker: it ends with the command, even after SIGKILL

        die_with_parent(parent_pid)
    _FIRST.update(name=first_name, n=n, faces=faces)


def _read_checked(path: Path) -> tuple[str, object]:
    """("ok", vertices) or ("error", problem) for one mesh against the first (in a worker)."""
    try:
        mesh = read_mesh(path, path.stem)
    except InputError as exc:
        return "error", exc.line()
    n, faces, name = _FIRST["n"], _FIRST["faces"], _FIRST["name"]
    if mesh.n_vertices != n:
        return "error", f"{path}: {mesh.n_vertices} vertices, but {name} has {n}: not the same topology"
    if mesh.faces.shape != faces.shape or not np.array_equal(mesh.faces, faces):
        if mesh.faces.shape != faces.shape:
            what = f"{mesh.n_faces} faces, {name} has {faces.shape[0]}"
        else:
            k = int(np.flatnonzero((mesh.faces != faces).any(axis=1))[0])
            what = f"face {k} is {mesh.faces[k].tolist()}, in {name} {faces[k].tolist()}"
        return "error", f"{path}: the faces differ from {name}'s ({what}): not the same topology"
    if not np.isfinite(mesh.vertices).all():
        return "error", f"{path}: non-finite vertex coordinates"
    return "ok", mesh.vertices


def load_stack(files: list[Path], progress: bool = False, workers: int | None = None
               ) -> tuple[np.ndarray, Mesh, list[str]]:
    """All meshes as one (m, n, 3) float64 array; the first mesh (faces, UVs) and the names.

    Every mesh must have the first one's vertex count and faces: the first (in file order) that
    does not is a one-line error naming it. OBJ parsing is the cost (~80 ms per 20k-vertex mesh):
    ``workers`` processes read in parallel (default: the CPU count, up to 8; 1 for small sets).
    """
    first = read_mesh(files[0], files[0].stem)
    n = first.n_vertices
    if n == 0 or first.n_faces == 0:
        raise InputError("the mesh is empty", files[0])
    if not np.isfinite(first.vertices).all():
        raise InputError("non-finite vertex coordinates", files[0])
    stack = np.empty((len(files), n, 3), dtype=np.float64)
    stack[0] = first.vertices
    rest = files[1:]
    if workers is None:
        workers = min(os.cpu_count() or 1, 8) if len(rest) >= 16 else 1
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(files), initial=1, desc="reading meshes", unit="mesh")
    pool = None
    try:
        if workers > 1:
            from concurrent.futures import ProcessPoolExecutor

            from realy_build.core.console import signals_held, stop_pool

            with signals_held():  # the readers are forked here; a stop signal comes after
                pool = ProcessPoolExecutor(workers, initializer=_init_reader,
                                           initargs=(files[0].name, n, first.faces, os.getpid()))
                results = pool.map(_read_checked, rest, chunksize=8)
        else:
            _init_reader(files[0].name, n, first.faces)
            results = map(_read_checked, rest)
        for i, (status, value) in enumerate(results, 1):
            if status != "ok":
                raise InputError(str(value))
            stack[i] = value
            if bar is not None:
                bar.update()
    except BaseException:  # a bad mesh, SIGTERM or Ctrl-C: the readers stop now
        if pool is not None:
            stop_pool(pool)
        raise
    finally:
        if bar is not None:
            bar.close()
    if pool is not None:
        pool.shutdown()
    return stack, first, [p.stem for p in files]
