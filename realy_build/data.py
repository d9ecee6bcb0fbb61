"""Where templates come from: REALY's HIFI3D template, menpo3d's mean face, or any mesh + keypoints.

* ``"hifi3d"``: REALY's template (``HIFI3D.obj`` + 85 barycentric keypoints ``HIFI3D.txt``) from
  REALY's public ``data/`` folder, passed as ``realy_data``. Its units are REALY's normalised scan
  space (each subject has its own metrical scale), so ``mm_per_unit`` is None.
* ``"menpo3d"``: the mean face ``template.ply`` + 68 iBUG landmarks ``template.ljson`` shipped in the
  menpo3d 0.8.6 source package (BSD-3). :func:`menpo3d_data_dir` fetches it once into a cache.
* a path to an OBJ/PLY plus a keypoint file (REALY barycentric JSON, vertex indices, or ``x y z`` rows).

Units. Every template is used in REALY's normalised scan space, about :data:`REALY_UNIT_MM` mm per
unit: REALY's protocol has constants in scan units (the correspondence rejection floor of one unit,
the bICP stiffness, the rICP tolerance), tuned on REALY's scans, so a benchmark built or generated in
micrometres or millimetres measures something else (issue 25: menpo3d's micrometres moved a built
benchmark's nose mean by 3x). A template whose outer eye corners give a mm per unit more than
:data:`REALY_UNIT_TOLERANCE` times away from REALY's is scaled about the origin until they give
exactly :data:`REALY_UNIT_MM` (HIFI3D's 9.27 units); its known mm per unit, if any, is scaled with
it. HIFI3D stays as it is. The rule reads only the geometry, so a template loaded by name or from
its files comes out the same.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from .core.errors import InputError
from .core.face import mm_per_unit_from_keypoints
from .core.geometry import SurfaceQuery
from .core.guard import check_input_dir, check_input_file
from .core.keypoints import BarycentricKeypoints, read_keypoint_definition, read_ljson, read_points
from .core.mesh import Mesh, read_mesh
from .core.obj import read_obj
from .core.ply import read_ply

MENPO3D_VERSION = "0.8.6"
MENPO3D_FILES = ("template.ply", "template.ljson", "james.obj", "james.obj.mtl", "james.jpg", "james.ljson")
ENV_MENPO3D_DATA = "REALY_MENPO3D_DATA"
ENV_CACHE = "REALY_CACHE"

#: menpo3d template units. The ljson/ply coordinates are about 1 micrometre per unit: the outer
#: eye-corner distance (iBUG 36-45) of template.ljson is 87,292 units, i.e. 87.3 mm at 1e-3 mm per
#: unit, inside the adult range (~85-100 mm); the face is ~150,000 units (150 mm) wide.
MENPO3D_MM_PER_UNIT = 1e-3

#: millimetres per unit of REALY's normalised scan space: HIFI3D's outer eye corners (iBUG 36, 45)
#: are 9.27 units apart, 90 mm (:data:`realy_build.core.face.OUTER_EYE_DISTANCE_MM`) / 9.27; REALY's
#: metrical scales of its 100 subjects are 8.5-9.9 mm per unit
REALY_UNIT_MM = 9.71
#: a template within this factor of :data:`REALY_UNIT_MM` keeps its own frame
REALY_UNIT_TOLERANCE = 2.0

# --------------------------------------------------------------------------------------- menpo3d


def cache_root(cache_dir: str | Path | None) -> Path:
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get(ENV_CACHE)
    return Path(env) if env else Path.home() / ".cache" / "realy-suite"


def _complete(folder: Path) -> bool:
    return all((folder / f).is_file() and (folder / f).stat().st_size > 0 for f in MENPO3D_FILES)


#: The menpo3d source package the data files come from, pinned by version and by its sha256 (the
#: file PyPI serves as ``menpo3d-0.8.6.tar.gz``, 3,809,590 bytes, downloaded 2026-12-15).
MENPO3D_SDIST = f"menpo3d-{MENPO3D_VERSION}.tar.gz"
MENPO3D_SHA256 = "96ad2c8b55b74e026cdc190cf6b1564ad7c8e6c53976cf897d6a1bf4940f084a"


def _by_hand(final: Path) -> str:
    """How to provide the data without the download (the end of every fetch error)."""
    return (f"to provide it by hand, put {', '.join(MENPO3D_FILES)} from menpo3d/data/ of {MENPO3D_SDIST} "
            f"(sha256 {MENPO3D_SHA256}) into {final}, or set {ENV_MENPO3D_DATA} to a folder with them")


def _pip_download(dest: Path) -> Path:
    """Download menpo3d's pinned source package into ``dest`` with ``pip download``; return the tarball.

    Runs ``python -m pip download --no-deps --no-binary :all: -r REQ -d DEST`` with this
    interpreter, REQ pinning ``menpo3d==MENPO3D_VERSION --hash=sha256:MENPO3D_SHA256``, so pip uses
    the machine's own index configuration and, in hash-checking mode, refuses a file with another
    hash before preparing it. Raises :class:`InputError` when pip cannot run, fails (offline, index
    unreachable) or reports a hash mismatch.
    """
    import re

    dest.mkdir(parents=True, exist_ok=True)
    req = dest.parent / "menpo3d-requirement.txt"
    req.write_text(f"menpo3d=={MENPO3D_VERSION} --hash=sha256:{MENPO3D_SHA256}\n", encoding="utf-8")
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--no-binary", ":all:", "-r", str(req),
           "-d", str(dest), "--disable-pip-version-check", "--no-input"]
    what = f"pip download menpo3d=={MENPO3D_VERSION}"
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, stdin=subprocess.DEVNULL)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise InputError(f"{what} could not run ({exc})") from None
    tarball = dest / MENPO3D_SDIST
    output = f"{proc.stdout or ''}\n{proc.stderr or ''}"
    if "DO NOT MATCH THE HASHES" in output:
        got = re.search(r"Got\s+([0-9a-fA-F]{64})", output)
        raise _hash_mismatch(MENPO3D_SDIST, MENPO3D_SHA256, got.group(1).lower() if got else "(not reported by pip)")
    if proc.returncode == 0 and tarball.is_file():
        return tarball
    lines = [ln.strip() for ln in (proc.stderr or proc.stdout or "").splitlines() if ln.strip()]
    last = next((ln for ln in reversed(lines) if ln.startswith("ERROR")), lines[-1] if lines else "")
    raise InputError(f"{what} failed (exit code {proc.returncode}; offline or index unreachable? pip said: "
                     f"{last[:200] or 'nothing'})")


class _HashMismatch(InputError):
    """The downloaded source package is not the pinned one."""


def _hash_mismatch(name: str | Path, expected: str, got: str) -> InputError:
    return _HashMismatch(f"sha256 mismatch: expected {expected}, got {got} (a different or tampered file; "
                         "not extracted)", name)


def _verify_sha256(path: Path, expected: str) -> None:
    """Raise :class:`InputError` naming ``path``, the expected and the actual sha256 when they differ."""
    import hashlib

    digest = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    except OSError as exc:
        raise InputError(f"cannot read the menpo3d source package ({exc})", path) from None
    if digest.hexdigest() != expected.lower():
        raise _hash_mismatch(path, expected.lower(), digest.hexdigest())


def _extract_menpo3d_data(tarball: Path, dest: Path, sha256: str | None = None) -> None:
    """Check the tarball's sha256 (``sha256``, default :data:`MENPO3D_SHA256`), then extract only
    regular files ``<root>/menpo3d/data/<name>`` (and the licence) into ``dest``, flat, no links.
    A mismatch raises :class:`InputError` (file, expected and actual hash) before anything is written."""
    _verify_sha256(tarball, MENPO3D_SHA256 if sha256 is None else sha256)
    dest.mkdir(parents=True, exist_ok=True)
    try:
        with tarfile.open(tarball, "r:gz") as tar:
            for member in tar:
                parts = PurePosixPath(member.name).parts
                if not member.isfile():  # no links, devices or directories
                    continue
                if len(parts) == 4 and parts[1:3] == ("menpo3d", "data"):
                    name = parts[3]
                elif len(parts) == 2 and parts[1] == "LICENSE.txt":  # BSD-3: keep the licence with the data
                    name = parts[1]
                else:
                    continue
                if name in ("", ".", "..") or "/" in name or "\\" in name:
                    continue
                src = tar.extractfile(member)
                if src is None:
                    continue
                with src, open(dest / name, "wb") as out:
                    shutil.copyfileobj(src, out)
    except (tarfile.TarError, OSError, EOFError) as exc:
        raise InputError(f"cannot read the menpo3d source package ({exc})", tarball) from None


def menpo3d_data_dir(cache_dir: str | Path | None = None) -> Path:
    """A folder with menpo3d 0.8.6's data files (template.ply/.ljson, james.obj/.mtl/.jpg/.ljson).

    Looks at ``$REALY_MENPO3D_DATA`` first, then ``<cache>/menpo3d-0.8.6/data`` (cache: argument,
    ``$REALY_CACHE`` or ``~/.cache/realy-suite``); otherwise downloads the pinned source package
    (:data:`MENPO3D_SDIST`) once with ``pip download`` (:func:`_pip_download`), checks its sha256
    against :data:`MENPO3D_SHA256`, extracts ``menpo3d/data/`` into a staging folder inside the
    cache and renames it into place, so the cache never holds a partial copy. Offline and not
    cached, it raises a one-line :class:`InputError`: what failed, where the cache is and how to
    provide the files by hand.
    """
    env = os.environ.get(ENV_MENPO3D_DATA)
    if env:
        folder = Path(env)
        if not _complete(folder):
            missing = [f for f in MENPO3D_FILES if not (folder / f).is_file()]
            raise InputError(f"{ENV_MENPO3D_DATA} folder lacks {', '.join(missing)}", folder)
        return folder
    root = cache_root(cache_dir)
    final = root / f"menpo3d-{MENPO3D_VERSION}" / "data"
    if _complete(final):
        return final
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the menpo3d cache folder ({exc.strerror or exc}); {_by_hand(final)}",
                         root) from None
    with tempfile.TemporaryDirectory(prefix=".menpo3d-", dir=root) as tmp:
        tmp = Path(tmp)
        try:
            tarball = _pip_download(tmp / "download")
        except _HashMismatch:
            raise
        except (InputError, OSError) as exc:
            why = exc.problem if isinstance(exc, InputError) else str(exc)
            raise InputError(f"menpo3d {MENPO3D_VERSION} data is not cached at {final} and downloading "
                             f"{MENPO3D_SDIST} failed: {why}; {_by_hand(final)}") from None
        staged = tmp / "data"
        _extract_menpo3d_data(tarball, staged)
        if not _complete(staged):
            missing = [f for f in MENPO3D_FILES if not (staged / f).is_file()]
            raise InputError(f"the menpo3d source package lacks data files {', '.join(missing)}; "
                             f"{_by_hand(final)}", tarball)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():  # incomplete leftover from an interrupted run
            shutil.rmtree(final)
        try:
            os.replace(staged, final)
        except OSError:
            if not _complete(final):  # another process may have won the race
                raise
    return final


# -------------------------------------------------------------------------------------- templates


@dataclass
class Template:
    """A face template: mesh, keypoint positions and (when defined on the topology) their definition."""

    mesh: Mesh
    keypoints: np.ndarray  # (k, 3) positions, k = 68 or 85, iBUG order first
    keypoint_def: BarycentricKeypoints | None
    name: str
    mm_per_unit: float | None  # millimetres per mesh unit, when known
    rescaled: float = 1.0  # the factor its file's coordinates were multiplied by (:func:`in_realy_space`)


def in_realy_space(template: Template) -> Template:
    """``template`` in REALY's normalised scan space (the module's "Units"): unchanged when the mm
    per unit its outer eye corners give is within :data:`REALY_UNIT_TOLERANCE` of
    :data:`REALY_UNIT_MM`, otherwise scaled about the origin until it is exactly that (the keypoint
    definition, being barycentric, and the vertex order are unchanged)."""
    k = mm_per_unit_from_keypoints(template.keypoints) / REALY_UNIT_MM
    if 1.0 / REALY_UNIT_TOLERANCE <= k <= REALY_UNIT_TOLERANCE:
        return template
    mesh = template.mesh.copy(np.asarray(template.mesh.vertices, dtype=np.float64) * k)
    return Template(mesh, np.asarray(template.keypoints, dtype=np.float64) * k, template.keypoint_def, template.name,
                    template.mm_per_unit / k if template.mm_per_unit else None, template.rescaled * k)


def keypoints_on_surface(mesh: Mesh, points: np.ndarray) -> BarycentricKeypoints:
    """Keypoints as barycentric positions of their closest points on ``mesh``."""
    query = SurfaceQuery(mesh.vertices, mesh.faces)
    cp = query.closest(points)
    w = np.clip(query.barycentric(cp), 0.0, 1.0)
    w /= w.sum(axis=1, keepdims=True)
    return BarycentricKeypoints(cp.faces.astype(np.int64), w)


def _read_template_keypoints(mesh: Mesh, path: Path) -> tuple[np.ndarray, BarycentricKeypoints]:
    """Keypoint file of any supported kind -> positions and a barycentric definition."""
    check_input_file(path, "keypoint file")
    if path.suffix.lower() == ".ljson":
        pts = read_ljson(path)
        return pts, keypoints_on_surface(mesh, pts)
    text = path.read_text(encoding="utf-8", errors="replace").strip()
    first = text.splitlines()[0].split() if text else []
    if len(first) == 1 and not text.startswith("["):  # one vertex index per line
        try:
            idx = np.loadtxt(path, dtype=np.int64, ndmin=1).ravel()
        except ValueError as exc:
            raise InputError(f"cannot parse vertex indices ({exc})", path) from None
        if idx.size and (idx.min() < 0 or idx.max() >= mesh.n_vertices):
            raise InputError(f"vertex index out of range (mesh has {mesh.n_vertices} vertices)", path)
        kdef = BarycentricKeypoints.from_vertex_indices(idx, mesh.faces)
        return kdef.evaluate(mesh.vertices, mesh.faces), kdef
    if text.startswith("["):  # REALY barycentric JSON
        kdef = read_keypoint_definition(path, mesh.faces)
        kdef.check_topology(mesh.n_faces, path)
        return kdef.evaluate(mesh.vertices, mesh.faces), kdef
    pts = read_points(path)
    return pts, keypoints_on_surface(mesh, pts)


def load_template(name_or_path: str | Path, realy_data: str | Path | None = None,
                  keypoints: str | Path | None = None, cache_dir: str | Path | None = None) -> Template:
    """``"hifi3d"`` (needs ``realy_data``), ``"menpo3d"``, or a mesh path with a ``keypoints`` file,
    in REALY's normalised scan space (:func:`in_realy_space`)."""
    return in_realy_space(_load_template(name_or_path, realy_data, keypoints, cache_dir))


def _load_template(name_or_path: str | Path, realy_data: str | Path | None, keypoints: str | Path | None,
                   cache_dir: str | Path | None) -> Template:
    key = str(name_or_path).lower()
    if key == "hifi3d":
        if realy_data is None:
            raise InputError("the hifi3d template needs REALY's public data folder (HIFI3D.obj, HIFI3D.txt): "
                             "give it with --realy-data <REALY repo>/data (realy_data= in Python)")
        folder = check_input_dir(realy_data, "REALY's data folder (--realy-data)", usage=False)
        mesh = read_obj(check_input_file(folder / "HIFI3D.obj", "REALY's template mesh"))
        pts, kdef = _read_template_keypoints(mesh, folder / "HIFI3D.txt")
        return Template(mesh, pts, kdef, "hifi3d", None)
    if key == "menpo3d":
        folder = menpo3d_data_dir(cache_dir)
        mesh = read_ply(folder / "template.ply")
        pts = read_ljson(folder / "template.ljson")
        return Template(mesh, pts, keypoints_on_surface(mesh, pts), "menpo3d", MENPO3D_MM_PER_UNIT)
    path = Path(name_or_path)
    if not os.path.lexists(path):
        raise InputError("template not found: expected 'hifi3d', 'menpo3d' or a path to an OBJ/PLY", path)
    mesh = read_mesh(check_input_file(path, "template mesh"))
    if keypoints is None:
        guess = [path.with_suffix(s) for s in (".txt", ".ljson", ".json")]
        keypoints = next((g for g in guess if g.is_file()), None)
        if keypoints is None:
            raise InputError("no keypoint file given and none found beside the mesh (.txt, .ljson, .json)", path)
    pts, kdef = _read_template_keypoints(mesh, Path(keypoints))
    if pts.shape[0] < 68:
        raise InputError(f"a template needs at least 68 keypoints in iBUG order, got {pts.shape[0]}", keypoints)
    return Template(mesh, pts, kdef, path.stem, None)


def template_input_paths(template: str | Path, template_keypoints: str | Path | None = None,
                         realy_data: str | Path | None = None, masks_dir: str | Path | None = None) -> list[Path]:
    """The files and folders a template argument reads (nothing is read or fetched here): an
    output folder must not hold any of them."""
    key = str(template).lower()
    paths = [template_keypoints, masks_dir]
    if key == "hifi3d":
        if realy_data is not None:
            paths += [Path(realy_data) / "HIFI3D.obj", Path(realy_data) / "HIFI3D.txt"]
    elif key == "menpo3d":
        env = os.environ.get(ENV_MENPO3D_DATA)
        paths.append(Path(env) if env else cache_root(None) / f"menpo3d-{MENPO3D_VERSION}" / "data")
    else:
        mesh = Path(template)
        paths += [mesh] + ([mesh.with_suffix(s) for s in (".txt", ".ljson", ".json")] if template_keypoints is None
                           else [])
    return [Path(p) for p in paths if p is not None]


# ------------------------------------------------------------------ a template with its masks


@dataclass
class TemplateInputs:
    """A template with its keypoint definition, keypoint positions and region masks: what the
    synth, wrap and masks commands start from."""

    template: Template
    mesh: Mesh
    keypoint_def: BarycentricKeypoints
    keypoints: np.ndarray
    masks: Any  # realy_build.template_masks.TemplateMasks
    name: str
    known_mm_per_unit: float | None  # the template's known mm per unit (None: estimate from the eye corners)

    @property
    def mm_per_unit(self) -> float:
        """Known millimetres per unit, else the eye-corner estimate (:mod:`realy_build.core.face`)."""
        return self.known_mm_per_unit or mm_per_unit_from_keypoints(self.keypoints)


def load_template_inputs(template: str | Path, template_keypoints: str | Path | None = None,
                         realy_data: str | Path | None = None, masks_dir: str | Path | None = None) -> TemplateInputs:
    """Load a template (``hifi3d``, ``menpo3d`` or an OBJ path), its keypoints and masks for the CLI.

    ``template_keypoints`` overrides the template's own keypoints: a REALY barycentric file, a list of
    vertex indices, or 3D points (``.npy``/``.txt``/``.obj``, projected onto the surface). Masks are
    read from ``masks_dir`` when given, otherwise generated from the template and its keypoints.
    """
    from .template_masks import generate_template_masks, load_template_masks

    is_name = str(template).lower() in ("hifi3d", "menpo3d")
    tpl = load_template(template, realy_data=realy_data,
                        keypoints=None if is_name else template_keypoints)
    mesh = tpl.mesh
    kdef = tpl.keypoint_def
    if template_keypoints is not None:
        check_input_file(template_keypoints, "template keypoints (--template-keypoints)")
    if masks_dir is not None:
        check_input_dir(masks_dir, "template masks folder", usage=False)
    if template_keypoints is not None and is_name:
        path = Path(template_keypoints)
        try:
            kdef = read_keypoint_definition(path, mesh.faces)
        except InputError:
            kdef = keypoints_on_surface(mesh, read_points(path) * tpl.rescaled)  # the file's own units
    elif kdef is None:
        kdef = keypoints_on_surface(mesh, np.asarray(tpl.keypoints, dtype=np.float64))
    kdef.check_topology(mesh.n_faces, path=template_keypoints)
    keypoints = kdef.evaluate(mesh.vertices, mesh.faces)
    if masks_dir is not None:
        masks = load_template_masks(masks_dir, mesh.n_vertices, faces=mesh.faces)
    else:
        masks = generate_template_masks(mesh, keypoints)
    return TemplateInputs(tpl, mesh, kdef, keypoints, masks, str(tpl.name), tpl.mm_per_unit)
