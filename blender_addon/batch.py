"""REALY Suite's Blender add-on without the UI: keypoint files and region masks for a folder of
meshes, headless.

    blender -b --factory-startup -P blender_addon/batch.py -- COMMAND ...
    python blender_addon/batch.py COMMAND ...          (a Python with the bpy module)

Commands (``--help`` after one explains its options):

* ``keypoints``: every mesh's keypoint file in another format (vertex indices <-> REALY barycentric
  <-> ``x y z`` rows), through the add-on's own loader and writer (the "Load/Save Keypoints" buttons);
* ``masks-to-blend``: every mesh with its masks folder as vertex groups (and its keypoints), one
  ``.blend`` per mesh for artists to paint;
* ``blend-to-masks``: the painted ``.blend`` files back to masks folders (and keypoint files).

The script puts its own folder on ``sys.path`` and enables the add-on ``realy_blender`` from there
(``--factory-startup`` keeps a user's own add-ons and preferences out of the batch). Every subject
(mesh or ``.blend``) is independent: a bad file is one line ``batch.py: SUBJECT: FILE: PROBLEM`` on
standard error and the batch goes on; the last line counts what was done and names what failed.
Exit code 0 when everything was done, 1 when a subject failed, 2 for unusable arguments. Inputs are
never modified; every output appears whole or not at all (temporary name, then rename).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys
from pathlib import Path

PROG = "batch.py"
HERE = Path(__file__).resolve().parent
ADDON = "realy_blender"
MESH_SUFFIXES = (".obj", ".ply")
KEYPOINT_SUFFIXES = (".txt", ".json", ".obj", ".npy", ".ljson")
FORMATS = ("BARYCENTRIC", "INDICES", "XYZ")
#: Written into every masks folder of ``blend-to-masks``: a folder it made may be replaced by it.
OWNER = "batch.py blend-to-masks"
#: The keypoint file written into each masks folder by ``blend-to-masks``.
KEYPOINTS_NAME = "keypoints.txt"

DESCRIPTION = """\
REALY keypoint files and region masks for a folder of meshes, headless (no Blender window):
  blender -b --factory-startup -P blender_addon/batch.py -- COMMAND ...
  python blender_addon/batch.py COMMAND ...        (a Python with the bpy module)

commands:
  keypoints       each mesh's keypoint file in another format: OUT/<stem>.txt
  masks-to-blend  each mesh with its masks folder as vertex groups: OUT/<stem>.blend, for painting
  blend-to-masks  each painted .blend back to a masks folder: OUT/<stem>/ (with keypoints.txt)

Every subject is independent: a bad file is one line on standard error and the others go on.
Exit code 0 when all were done, 1 when some failed, 2 for unusable arguments."""

KEYPOINTS_DESCRIPTION = """\
For every mesh (OBJ or PLY, keeping its vertex order and triangle ids) in --meshes, load its
keypoint file and write it in --format as OUT/<stem>.txt. The keypoint file is the one FILE for
every mesh (meshes of one topology), or DIR/<stem>.<ext> per mesh (.txt, .json, .obj, .npy or
.ljson; the mesh itself is never taken for its keypoints). Read: REALY barycentric
[[triangle, b1, b2], ...], vertex indices (one 0-based index per line), x y z rows, v rows (.obj),
.npy, menpo .ljson; 85 points (iBUG-68 then REALY's 17) or 68.
  BARYCENTRIC  [[triangle, b1, b2], ...] as REALY's HIFI3D.txt (points are attached to their
               closest surface point)
  INDICES      one 0-based vertex index per line: the triangle corner of largest weight (a
               warning counts the keypoints that were not on a vertex)
  XYZ          x y z rows, the points in the mesh file's coordinates
example: a folder of vertex-index files to REALY barycentric files
  blender -b --factory-startup -P batch.py -- keypoints --meshes meshes/ --keypoints indices/ \\
      --format BARYCENTRIC --out barycentric/"""

MASKS_TO_BLEND_DESCRIPTION = """\
For every mesh (OBJ or PLY) in --meshes, load its masks folder as vertex groups named after the
regions and cavities (nose, mouth, forehead, cheek, eyeballs, nostrils, mouth_cavity; weight 1) with
a colour overlay, and its keypoints when --keypoints is given, and save the scene as
OUT/<stem>.blend for an artist to paint (with the add-on enabled, its REALY sidebar shows them).
--masks is one masks folder (holding masks.json) for every mesh, or a folder holding <stem>/ per
mesh. An existing OUT/<stem>.blend (perhaps painted already) is left alone unless --overwrite."""

BLEND_TO_MASKS_DESCRIPTION = """\
For every .blend in --blends, every mesh object with region vertex groups (nose, mouth, forehead,
cheek; a vertex belongs to a region when its weight is at least 0.5) is written as a masks folder
OUT/<stem>/ (OUT/<stem>_<object>/ when the file holds several such objects), with its keypoints as
OUT/<stem>/keypoints.txt (REALY barycentric) when every keypoint slot is placed. A mesh whose
topology changed since it was imported is refused. A folder is replaced only when this command
made it (its .realy-output marker). The .blend files are opened without running their scripts."""


class _AddonError(Exception):
    pass


def _enable_addon():
    """Import bpy, put this folder on ``sys.path`` and enable the add-on from it; returns the
    add-on's modules used here (a namespace)."""
    if str(HERE) not in sys.path:
        sys.path.insert(0, str(HERE))
    try:
        import bpy  # noqa: F401, I001 - first: the Blender module (in Blender, or the wheel) puts addon_utils on the path
        import addon_utils
    except ImportError as exc:
        raise _AddonError(f"no Blender Python module here ({exc}): run the script with blender -b -P, or a Python "
                          "with the bpy module") from None
    errors = []
    mod = addon_utils.enable(ADDON, default_set=False, handle_error=errors.append)
    if mod is None or errors:
        why = " ".join(f"{type(errors[0]).__name__}: {errors[0]}".split()) if errors else "it did not enable"
        raise _AddonError(f"cannot enable the add-on {ADDON} from {HERE} ({why[:300]})")
    import importlib

    ns = argparse.Namespace()
    for name in ("import_ops", "keypoint_ops", "mask_ops", "meshdata", "surface"):
        setattr(ns, name, importlib.import_module(f"{ADDON}.{name}"))
    for name in ("console", "errors", "fileio", "guard"):
        setattr(ns, name, importlib.import_module(f"{ADDON}.realy_build.core.{name}"))
    return ns


def _path(text: str) -> Path:
    """An argparse ``type=`` for a path: not empty (an unset shell variable) and without NUL bytes."""
    if text == "":
        raise argparse.ArgumentTypeError("is empty (an unset shell variable?); give a path")
    if "\0" in text:
        raise argparse.ArgumentTypeError("contains a NUL byte")
    return Path(text)


def _format(text: str) -> str:
    if text.upper() not in FORMATS:
        raise argparse.ArgumentTypeError(f"{text!r} is not one of {', '.join(FORMATS)}")
    return text.upper()


def build_parser(parser_class=argparse.ArgumentParser) -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    parser = parser_class(prog=PROG, description=DESCRIPTION, formatter_class=fmt)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--quiet", "-q", action="store_true", help="no progress line per subject (problems and the "
                                                                   "summary are still said)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=parser_class)
    sub.required = True

    kp = sub.add_parser("keypoints", parents=[common], formatter_class=fmt, description=KEYPOINTS_DESCRIPTION,
                        help="each mesh's keypoint file in another format")
    kp.add_argument("--meshes", type=_path, required=True, metavar="DIR", help="the folder of meshes (OBJ, PLY)")
    kp.add_argument("--keypoints", type=_path, required=True, metavar="FILE|DIR",
                    help="one keypoint file for every mesh, or a folder holding <stem>.<ext> per mesh")
    kp.add_argument("--format", type=_format, required=True, metavar="|".join(FORMATS),
                    help="the format written (see above)")
    kp.add_argument("--out", type=_path, required=True, metavar="DIR", help="where <stem>.txt are written")

    mb = sub.add_parser("masks-to-blend", parents=[common], formatter_class=fmt,
                        description=MASKS_TO_BLEND_DESCRIPTION, help="meshes with their masks as .blend files to paint")
    mb.add_argument("--meshes", type=_path, required=True, metavar="DIR", help="the folder of meshes (OBJ, PLY)")
    mb.add_argument("--masks", type=_path, required=True, metavar="DIR",
                    help="one masks folder (masks.json) for every mesh, or a folder holding <stem>/ per mesh")
    mb.add_argument("--keypoints", type=_path, metavar="FILE|DIR",
                    help="also load keypoints: one file for every mesh, or a folder holding <stem>.<ext> per mesh")
    mb.add_argument("--out", type=_path, required=True, metavar="DIR", help="where <stem>.blend are written")
    mb.add_argument("--overwrite", action="store_true", help="replace existing OUT/<stem>.blend files")

    bm = sub.add_parser("blend-to-masks", parents=[common], formatter_class=fmt,
                        description=BLEND_TO_MASKS_DESCRIPTION, help="painted .blend files back to masks folders")
    bm.add_argument("--blends", type=_path, required=True, metavar="DIR", help="the folder of .blend files")
    bm.add_argument("--out", type=_path, required=True, metavar="DIR",
                    help="where the masks folders <stem>/ are written")
    return parser


def script_args(argv: list[str], in_blender: bool) -> list[str]:
    """The script's own arguments: those after ``--`` inside Blender, else all but the script name."""
    if in_blender:
        return argv[argv.index("--") + 1:] if "--" in argv else []
    return argv[1:]


# ---------------------------------------------------------------------------------------- the batch
def _one_line(text) -> str:
    return " ".join(str(text).split())


class Batch:
    """Subjects done and failed; one progress line each (unless quiet), one line per failure."""

    def __init__(self, api, total: int, quiet: bool):
        self.api, self.total, self.quiet = api, total, quiet
        self.done: list[str] = []
        self.failed: list[str] = []
        self.k = 0

    def _say(self, stream, line: str) -> None:
        stream.write(self.api.errors.printable(line) + "\n")
        stream.flush()

    def progress(self, subject: str, text: str) -> None:
        self.done.append(subject)
        if not self.quiet:
            self._say(sys.stdout, f"{PROG}: [{self.k}/{self.total}] {subject}: {text}")

    def warn(self, subject: str, text: str) -> None:
        self._say(sys.stderr, f"{PROG}: {subject}: warning: {text}")

    def fail(self, subject: str, file, problem: str) -> None:
        self.failed.append(subject)
        where = f"{file}: " if file is not None else ""
        self._say(sys.stderr, f"{PROG}: {subject}: {where}{_one_line(problem)}")

    def run(self, subject: str, file, work) -> None:
        """``work() -> progress text``; its problems fail this subject only."""
        api = self.api
        api.console.check_stop()
        try:
            with api.console.working_on(None, file):
                text = work()
        except api.errors.InputError as exc:
            self.fail(subject, exc.path if exc.path is not None else file, exc.problem)
        except OSError as exc:
            self.fail(subject, exc.filename if exc.filename is not None else file, exc.strerror or str(exc))
        except Exception as exc:  # a bug or an unforeseen input: this subject fails, the others go on
            log = api.console.write_crash_log(PROG, exc)
            what = _one_line(f"{type(exc).__name__}: {exc}")[:300]
            self.fail(subject, file, f"unexpected failure ({what})" + (f"; the traceback is in {log}" if log else ""))
        else:
            self.progress(subject, text)

    def each(self, subjects, work) -> None:
        """``work(stem, mesh)`` for every ``(stem, mesh, problem)``; one with a problem fails at once."""
        for stem, mesh, problem in subjects:
            self.k += 1
            if problem is not None:
                self.fail(stem, mesh, problem)
                continue
            self.run(stem, mesh, lambda stem=stem, mesh=mesh: work(stem, mesh))

    def summary(self) -> int:
        line = f"{PROG}: {len(self.done)} done, {len(self.failed)} failed"
        if self.failed:
            line += ": " + ", ".join(self.failed)
        self._say(sys.stdout, line)
        return 1 if self.failed else 0


def _listing(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    """The files of ``folder`` with one of ``suffixes`` (any case), sorted, hidden ones left out."""
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in suffixes and not p.name.startswith(".")
                  and not p.is_dir())


def _subjects(api, folder: Path, suffixes: tuple[str, ...], what: str, flag: str):
    """``[(subject, path, problem or None)]``: a stem held by several files is a problem of each."""
    api.guard.check_input_dir(folder, f"{flag} folder", usage=True)
    files = _listing(folder, suffixes)
    if not files:
        raise api.errors.UsageError(f"{flag}: no {what} here", folder)
    stems: dict[str, list[Path]] = {}
    for p in files:
        stems.setdefault(p.stem, []).append(p)
    out = []
    for p in files:
        same = stems[p.stem]
        if len(same) > 1:
            out.append((p.name, p, f"{len(same)} files share the name {p.stem!r} ("
                                   f"{', '.join(q.name for q in same)}): their outputs would collide; rename one"))
        else:
            out.append((p.stem, p, None))
    return out


def _per_subject_file(api, source: Path, stem: str, mesh: Path) -> Path:
    """The keypoint file of ``stem``: ``source`` itself, or ``source/<stem>.<ext>`` (never ``mesh``)."""
    if not source.is_dir():
        return source
    found = [p for p in _listing(source, KEYPOINT_SUFFIXES) if p.stem == stem
             and os.path.realpath(p) != os.path.realpath(mesh)]
    if not found:
        raise api.errors.InputError(f"no keypoint file {stem}.<ext> here ({', '.join(KEYPOINT_SUFFIXES)})", source)
    if len(found) > 1:
        raise api.errors.InputError(f"{len(found)} keypoint files for {stem} ({', '.join(p.name for p in found)}): "
                                    "keep one", source)
    return found[0]


def _check_source(api, path: Path, flag: str, what: str) -> None:
    """A keypoint or masks source that is neither a file nor a folder is the arguments' problem."""
    if path.is_dir():
        api.guard.check_input_dir(path, f"{flag} folder", usage=True)
    else:
        api.guard.check_input_file(path, f"{flag} {what}", usage=True)


def _clear_scene(api) -> None:
    """Remove every object and mesh (and the surface trees kept for them): each subject starts from
    an empty scene, and a long batch does not grow."""
    import bpy

    api.surface.forget()
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj)
    for me in list(bpy.data.meshes):
        bpy.data.meshes.remove(me)
    bpy.context.view_layer.update()  # else the view layer still lists the removed objects (as None)


@contextlib.contextmanager
def _blender_output_hidden():
    """Blender's own lines on standard output ("Info: Saved ...", "Read blend: ...") are left out
    around a file operation: the batch's lines are the user's record. Its errors still come back
    as exceptions."""
    try:
        import ctypes

        flush = ctypes.CDLL(None).fflush
    except (OSError, AttributeError):
        flush = None
    sys.stdout.flush()
    try:
        saved = os.dup(1)
        devnull = os.open(os.devnull, os.O_WRONLY)
    except OSError:
        yield
        return
    if flush is not None:
        flush(None)
    os.dup2(devnull, 1)
    os.close(devnull)
    try:
        yield
    finally:
        if flush is not None:
            flush(None)
        os.dup2(saved, 1)
        os.close(saved)


def _blender_problem(exc: RuntimeError) -> str:
    """Blender's report of a failed operator, as one line."""
    lines = [re.sub(r"^(Error|Warning): ", "", ln.strip()) for ln in str(exc).splitlines() if ln.strip()]
    return "; ".join(lines) or type(exc).__name__


def _blend_version(path: Path) -> tuple[int, int] | None:
    """The Blender version that saved ``path`` (from its header), or None when it says none."""
    try:
        with open(path, "rb") as f:
            head = f.read(17)
    except OSError:
        return None
    m = re.match(rb"BLENDER(?:[_-][vV](\d)(\d\d)|\d\d-\d\d[vV](\d\d)(\d\d))", head)
    if m is None:
        return None
    major, minor = (m[1], m[2]) if m[1] is not None else (m[3], m[4])
    return int(major), int(minor)


def _open_problem(exc: RuntimeError, path: Path) -> str:
    import bpy

    problem = f"cannot open: {_blender_problem(exc)}"
    saved = _blend_version(path)
    if saved is not None and saved > tuple(bpy.app.version[:2]):
        problem += (f" (saved by Blender {saved[0]}.{saved[1]}, newer than this Blender "
                    f"{bpy.app.version[0]}.{bpy.app.version[1]}: run the batch with that one)")
    return problem


def _context():
    import bpy

    return bpy.context


# ---------------------------------------------------------------------------------------- commands
def cmd_keypoints(api, args) -> int:
    subjects = _subjects(api, args.meshes, MESH_SUFFIXES, "mesh files (.obj, .ply)", "--meshes")
    _check_source(api, args.keypoints, "--keypoints", "keypoint file")
    api.guard.check_output_dir(args.out, "--out", inputs=(args.meshes, args.keypoints))
    batch = Batch(api, len(subjects), args.quiet)

    def work(stem: str, mesh: Path) -> str:
        _clear_scene(api)
        kp_file = _per_subject_file(api, args.keypoints, stem, mesh)
        obj = api.import_ops.import_mesh_file(_context(), mesh)
        with api.console.working_on(None, kp_file):
            n = api.keypoint_ops.load_onto(obj, kp_file)
            text, moved = api.keypoint_ops.keypoints_text(obj, args.format)
        out = args.out / f"{stem}.txt"
        api.fileio.write_text_atomic(out, text)
        if moved:
            batch.warn(stem, f"{moved} of {n} keypoints were not on a vertex: saved the corner of largest weight")
        return f"{n} keypoints from {kp_file.name} -> {out} ({args.format})"

    batch.each(subjects, work)
    _clear_scene(api)
    return batch.summary()


def _show_vertex_colors_everywhere() -> None:
    """Every 3D view of the saved file shows the colour overlay (the artist opens it ready to paint)."""
    import bpy

    for screen in bpy.data.screens:
        for area in screen.areas:
            for space in area.spaces:
                if space.type == "VIEW_3D":
                    space.shading.type = "SOLID"
                    space.shading.color_type = "VERTEX"


def save_blend_atomic(api, final: Path) -> None:
    """Save the scene as ``final`` (a copy: the session's own file name is unchanged) through a
    temporary name beside it, renamed into place only once Blender has written it whole."""
    import bpy

    final.parent.mkdir(parents=True, exist_ok=True)
    api.fileio.remove_stale_staging(final.parent)
    tmp = final.parent / f".{final.name}.part-{os.getpid()}.blend"  # new: no .blend1 backup is made
    leftovers = (tmp, Path(f"{tmp}@"), Path(f"{tmp}1"))
    for p in leftovers:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    try:
        with _blender_output_hidden():
            bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(tmp), copy=True, compress=False, relative_remap=False)
        if not tmp.is_file():
            raise api.errors.InputError("Blender wrote no file", final)
        with api.console.signals_held():
            os.replace(tmp, final)
    except RuntimeError as exc:
        raise api.errors.InputError(f"cannot save: {_blender_problem(exc)}", final) from None
    finally:
        for p in leftovers:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()


def cmd_masks_to_blend(api, args) -> int:
    import bpy

    subjects = _subjects(api, args.meshes, MESH_SUFFIXES, "mesh files (.obj, .ply)", "--meshes")
    api.guard.check_input_dir(args.masks, "--masks folder", usage=True)
    shared_masks = os.path.lexists(args.masks / "masks.json")
    if args.keypoints is not None:
        _check_source(api, args.keypoints, "--keypoints", "keypoint file")
    api.guard.check_output_dir(args.out, "--out", inputs=(args.meshes, args.masks, args.keypoints))
    with _blender_output_hidden():
        bpy.ops.wm.read_homefile(use_empty=True)  # no Cube, camera or light in the artists' files
    batch = Batch(api, len(subjects), args.quiet)

    def work(stem: str, mesh: Path) -> str:
        _clear_scene(api)
        final = args.out / f"{stem}.blend"
        if os.path.lexists(final) and not args.overwrite:
            raise api.errors.InputError("exists (perhaps painted already): it is left alone; remove it, choose "
                                        "another --out, or give --overwrite", final)
        if os.path.lexists(final) and (final.is_symlink() or not final.is_file()):
            raise api.errors.InputError("exists and is not a regular file: it is left alone", final)
        masks = args.masks
        if not shared_masks:
            masks = args.masks / stem
            if not os.path.lexists(masks):
                raise api.errors.InputError(f"no masks folder {stem}/ here (nor a masks.json for every mesh)",
                                            args.masks)
        kp_file = None if args.keypoints is None else _per_subject_file(api, args.keypoints, stem, mesh)
        obj = api.import_ops.import_mesh_file(_context(), mesh)
        with api.console.working_on(None, masks):
            warnings = api.mask_ops.load_masks(obj, masks)
        done = f"masks from {masks}"
        if kp_file is not None:
            with api.console.working_on(None, kp_file):
                n = api.keypoint_ops.load_onto(obj, kp_file)
            done += f" and {n} keypoints from {kp_file.name}"
        _show_vertex_colors_everywhere()
        save_blend_atomic(api, final)
        for line in warnings:
            batch.warn(stem, f"{masks}: {line}")
        return f"{done} -> {final}"

    batch.each(subjects, work)
    _clear_scene(api)
    return batch.summary()


def _safe_name(name: str) -> str:
    """An object's name as a plain folder-name part (letters, digits, ``.``, ``-``, ``_``)."""
    return re.sub(r"[^\w.-]+", "_", name).strip("._") or "object"


def _mask_objects(api) -> list:
    import bpy

    groups = set(api.mask_ops.GROUPS)
    return sorted((o for o in bpy.data.objects if o.type == "MESH" and any(g.name in groups for g in o.vertex_groups)),
                  key=lambda o: o.name)


def _write_masks_folder(api, obj, final: Path) -> tuple[str, list[str]]:
    """``final``: the object's masks (and its keypoints when every slot is placed), staged whole."""
    tri, _w, _xyz = api.meshdata.keypoints_of(obj)
    has_kp = "realy_kp_tri" in obj and len(tri) > 0 and bool((tri >= 0).all())
    with api.fileio.staged_dir(final, owner=OWNER) as stage:
        warnings = api.mask_ops.save_masks(obj, stage)
        if has_kp:
            text, _moved = api.keypoint_ops.keypoints_text(obj, "BARYCENTRIC")
            (stage / KEYPOINTS_NAME).write_text(text, encoding="utf-8")
    if has_kp:
        kp = f" and {len(tri)} keypoints ({KEYPOINTS_NAME})"
    elif "realy_kp_tri" in obj and (tri >= 0).any():
        kp = f"; keypoints not written: {int((tri < 0).sum())} of {len(tri)} slots are empty"
    else:
        kp = "; no keypoints"
    return kp, warnings


def cmd_blend_to_masks(api, args) -> int:
    import bpy

    api.guard.check_input_dir(args.blends, "--blends folder", usage=True)
    blends = _listing(args.blends, (".blend",))
    if not blends:
        raise api.errors.UsageError("--blends: no .blend files here", args.blends)
    api.guard.check_output_dir(args.out, "--out", inputs=(args.blends,))
    batch = Batch(api, len(blends), args.quiet)
    written: dict[str, str] = {}  # output folder -> what it holds, in this batch

    for blend in blends:
        batch.k += 1
        stem = blend.stem
        api.console.check_stop()
        try:
            with api.console.working_on(None, blend):
                api.guard.check_input_file(blend, ".blend file")
                with _blender_output_hidden():
                    bpy.ops.wm.open_mainfile(filepath=os.path.abspath(blend), load_ui=False, use_scripts=False)
                objects = _mask_objects(api)
                if not objects:
                    raise api.errors.InputError("no mesh object with region vertex groups (nose, mouth, forehead, "
                                                "cheek)", blend)
        except api.errors.InputError as exc:
            batch.fail(stem, exc.path or blend, exc.problem)
            continue
        except RuntimeError as exc:
            batch.fail(stem, blend, _open_problem(exc, blend))
            continue
        except OSError as exc:
            batch.fail(stem, blend, exc.strerror or str(exc))
            continue
        if len(objects) > 1:
            batch.total += len(objects) - 1
        for i, obj in enumerate(objects):
            if i:
                batch.k += 1
            name = stem if len(objects) == 1 else f"{stem}_{_safe_name(obj.name)}"
            source = f"{blend}, object {obj.name!r}" if len(objects) > 1 else str(blend)

            def work(obj=obj, name=name, source=source) -> str:
                if name in written:
                    raise api.errors.InputError(f"the output folder {name}/ is already written for {written[name]} "
                                                "in this batch: rename one")
                final = args.out / name
                kp, warnings = _write_masks_folder(api, obj, final)
                written[name] = source
                for line in warnings:
                    batch.warn(name, line)
                return f"masks of {obj.name!r}{kp} -> {final}"

            batch.run(name, source, work)
    return batch.summary()


COMMANDS = {"keypoints": cmd_keypoints, "masks-to-blend": cmd_masks_to_blend, "blend-to-masks": cmd_blend_to_masks}


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        in_blender = bool(getattr(sys.modules.get("bpy"), "app", None) and sys.modules["bpy"].app.binary_path)
        argv = script_args(sys.argv, in_blender)
    try:
        api = _enable_addon()
    except _AddonError as exc:
        sys.stderr.write(f"{PROG}: error: {_one_line(exc)}\n")
        return 1

    def body() -> int:
        args = build_parser(api.console.Parser).parse_args(argv)
        return COMMANDS[args.command](api, args)

    return api.console.run_command(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
