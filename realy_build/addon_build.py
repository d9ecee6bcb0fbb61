"""Build the installable Blender add-on (``realy-build addon``): the add-on's sources plus the
suite's numpy-only modules it imports, packed as a Blender 4.2+ extension zip and as a legacy
add-on zip for Blender 3.4-4.1.

In the repository the add-on (``blender_addon/realy_blender/``) reaches the suite's modules through
``realy_blender/realy_build``, a symbolic link to this package; a zip carries copies instead. Which
modules are copied is read from the imports (``ast``, nothing executed): every module the add-on
imports relatively from ``.realy_build``, what those import relatively, and the package
``__init__.py`` files on the way. Inside Blender only numpy and the standard library are there, so
a module of that closure importing anything else (scipy, trimesh, igl, ...) or importing
``realy_build`` absolutely (which would load another copy, or none) stops the build with one line:
that is the numpy-only rule of the files layer (CONTRIBUTING.md), checked where it matters.

The extension zip is built and then validated by Blender's own extension CLI (``blender_ext.py``,
shipped in the bpy wheel, run with this Python; bpy itself is not imported). Without the wheel the
same layout is written with :mod:`zipfile` and a note says it was not validated.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import time
import tomllib
import zipfile
from pathlib import Path

from .core import guard
from .core.errors import InputError, UsageError
from .core.fileio import staged_dir

#: the add-on's package name: its folder, the manifest's id, the legacy zip's top-level folder
ADDON_ID = "realy_blender"
#: the suite's package as the add-on carries it (``realy_blender/realy_build``)
PACKAGE = "realy_build"
#: the command whose output folder this is (the marker that lets a rebuild replace it)
OWNER = "realy-build addon"
MANIFEST = "blender_manifest.toml"
#: third-party packages a packed module may import: Blender's own Python has numpy and nothing else
ALLOWED_THIRD_PARTY = frozenset({"numpy"})
#: folders of the add-on's source that are not part of it
SKIPPED_DIRS = frozenset({PACKAGE, "tests", "__pycache__"})
#: the time stamp of every zip entry (and of the staged files the extension CLI packs), so that the
#: same sources give the same zips
FIXED_TIME = (2000, 1, 1, 0, 0, 0)
#: Blender's extension CLI inside the bpy wheel (``bpy/<version>/scripts/...``)
EXTENSION_CLI = Path("scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py")
CLI_TIMEOUT_S = 300

PACKAGE_DIR = Path(__file__).resolve().parent
#: the add-on's sources in a checkout of the repository (not part of an installed wheel)
DEFAULT_SOURCE = PACKAGE_DIR.parent / "blender_addon" / ADDON_ID


# -------------------------------------------------------------------------------------- imports

def _imports(path: Path, package: tuple[str, ...]) -> list[tuple[int, tuple[str, ...] | None, str, list[str]]]:
    """Every import of the module file ``path`` (function-level ones included) as (line, resolved
    target or None for an absolute import, the name as written, imported names). ``package`` is the
    package the module belongs to (for an ``__init__.py``, the package itself)."""
    try:
        tree = ast.parse(path.read_bytes(), filename=str(path))
    except OSError as exc:
        raise InputError(f"cannot be read ({exc.strerror or exc})", path) from None
    except (SyntaxError, ValueError) as exc:
        raise InputError(f"not readable Python ({exc.msg if isinstance(exc, SyntaxError) else exc})", path) from None
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, None, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [a.name for a in node.names]
            if not node.level:
                out.append((node.lineno, None, node.module or "", names))
                continue
            if node.level - 1 >= len(package):
                raise InputError(f"line {node.lineno}: a relative import goes above the top-level package", path)
            base = package[:len(package) - node.level + 1]
            target = base + (tuple(node.module.split(".")) if node.module else ())
            out.append((node.lineno, target, "." * node.level + (node.module or ""), names))
    return out


def _module_file(parts: tuple[str, ...], package_dir: Path) -> Path | None:
    """The source file of ``realy_build.<parts>`` (``parts`` without the leading package name)."""
    folder = package_dir.joinpath(*parts)
    if (folder / "__init__.py").is_file():
        return folder / "__init__.py"
    if parts and folder.with_suffix(".py").is_file():
        return folder.with_suffix(".py")
    return None


def _package_of(parts: tuple[str, ...], path: Path) -> tuple[str, ...]:
    """The package a module belongs to (its own name for a package's ``__init__.py``)."""
    full = (PACKAGE, *parts)
    return full if path.name == "__init__.py" else full[:-1]


def _targets(target: tuple[str, ...], names: list[str], package_dir: Path) -> list[tuple[str, ...]]:
    """The ``realy_build`` modules (as parts after ``realy_build``) that a relative import of
    ``target`` (``("realy_build", ...)``) loads: the target itself, and each imported name that is
    a module of it (``from .core import mesh``; in ``from .. import provenance`` it is a function)."""
    parts = target[1:]
    return [parts] + [parts + (n,) for n in names if n != "*" and _module_file(parts + (n,), package_dir) is not None]


def addon_files(source: Path) -> list[Path]:
    """The add-on's own files, relative to ``source``: every ``.py`` and the manifest, without the
    ``realy_build`` link, tests, caches, hidden entries and symbolic links."""
    out = []
    for folder, dirs, files in os.walk(source):
        here = Path(folder)
        top = here == source
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and d != "__pycache__"
                         and not (top and d in SKIPPED_DIRS) and not (here / d).is_symlink())
        for name in sorted(files):
            path = here / name
            if name.startswith(".") or path.is_symlink():
                continue
            if name.endswith(".py") or (top and name == MANIFEST):
                out.append(path.relative_to(source))
    return out


def module_closure(source: str | Path | None = None, package_dir: str | Path | None = None) -> list[Path]:
    """The ``realy_build`` source files the add-on needs, relative to ``package_dir`` and sorted:
    what the add-on imports relatively from ``.realy_build``, transitively, with the ``__init__.py``
    of every package on the way. A one-line :class:`InputError` when one of them imports something
    Blender's Python lacks (anything but the standard library and numpy), imports ``realy_build``
    absolutely, or names a module that does not exist."""
    source = Path(source if source is not None else DEFAULT_SOURCE)
    package_dir = Path(package_dir if package_dir is not None else PACKAGE_DIR)
    todo: list[tuple[tuple[str, ...], Path, int]] = []  # (module parts, importing file, line)
    for rel in addon_files(source):
        if rel.suffix != ".py":
            continue
        path = source / rel
        package = (ADDON_ID, *rel.parent.parts)  # a module's package; an __init__.py's own, the same folder
        for line, target, written, names in _imports(path, package):
            if target is None:
                if written.split(".")[0] == PACKAGE:
                    raise InputError(f"line {line}: imports {written} absolutely; the add-on must import the suite's "
                                     f"modules relatively (from .{PACKAGE}...), as the zip carries its own copy", path)
                continue
            if target[:2] == (ADDON_ID, PACKAGE):
                todo += [(parts, path, line) for parts in _targets(target[1:], names, package_dir)]
            elif target == (ADDON_ID,) and PACKAGE in names:
                todo.append(((), path, line))
    seen: dict[tuple[str, ...], Path] = {}
    while todo:
        parts, importer, line = todo.pop()
        for k in range(len(parts) + 1):  # the packages on the way are imported first
            sub = parts[:k]
            if sub in seen:
                continue
            path = _module_file(sub, package_dir)
            if path is None:
                name = ".".join((PACKAGE, *sub))
                raise InputError(f"line {line}: imports {name}, which is not a module of {package_dir}", importer)
            seen[sub] = path
            for ln, target, written, names in _imports(path, _package_of(sub, path)):
                if target is not None:
                    if target[0] != PACKAGE:  # pragma: no cover - _imports stops at the top already
                        raise InputError(f"line {ln}: a relative import leaves {PACKAGE}", path)
                    todo += [(t, path, ln) for t in _targets(target, names, package_dir)]
                    continue
                top = written.split(".")[0]
                if top == PACKAGE:
                    raise InputError(f"line {ln}: imports {written} absolutely; a module packed into the Blender "
                                     f"add-on must import the suite's modules relatively", path)
                if top != "__future__" and top not in sys.stdlib_module_names and top not in ALLOWED_THIRD_PARTY:
                    raise InputError(f"line {ln}: imports {top}, which Blender's own Python does not have (the "
                                     f"add-on may pack only modules that need numpy and the standard library)", path)
    return sorted(p.relative_to(package_dir) for p in seen.values())


# ------------------------------------------------------------------------------------- manifest

def addon_version(source: Path) -> str:
    """The add-on's version from its manifest, checked against ``bl_info`` and the package name."""
    manifest = source / MANIFEST
    try:
        doc = tomllib.loads(manifest.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("the add-on has no extension manifest", manifest) from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"not a readable manifest ({' '.join(str(exc).split())})", manifest) from None
    if doc.get("id") != ADDON_ID:
        raise InputError(f"id is {doc.get('id')!r}; the add-on's package is {ADDON_ID!r}", manifest)
    version = doc.get("version")
    if not isinstance(version, str) or not version:
        raise InputError("has no version", manifest)
    init = source / "__init__.py"
    bl_version = None
    try:
        tree = ast.parse(init.read_bytes(), filename=str(init))
    except (OSError, SyntaxError, ValueError) as exc:
        raise InputError(f"the add-on's __init__.py is not readable ({exc})", init) from None
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "bl_info" for t in node.targets):
            try:
                bl_version = ast.literal_eval(node.value).get("version")
            except (ValueError, AttributeError):
                bl_version = None
    if bl_version is None or ".".join(map(str, bl_version)) != version:
        raise InputError(f"bl_info's version {bl_version} is not the manifest's {version}; make them agree", init)
    return version


# ------------------------------------------------------------------------------------------ zips

def extension_cli() -> Path | None:
    """Blender's extension CLI in the installed bpy wheel, found without importing bpy."""
    import importlib.util

    try:
        spec = importlib.util.find_spec("bpy")
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        found = sorted(Path(folder).glob(str(Path("*") / EXTENSION_CLI)))
        if found:
            return found[-1]
    return None


def _fix_times(folder: Path) -> None:
    stamp = time.mktime((*FIXED_TIME, 0, 0, -1))
    for path in folder.rglob("*"):
        os.utime(path, (stamp, stamp))


def write_zip(folder: Path, zip_path: Path, prefix: str = "") -> None:
    """Every file under ``folder`` into ``zip_path`` as ``prefix + relative path``: sorted entries,
    fixed time stamps and modes, so the same files give the same bytes."""
    files = sorted((p.relative_to(folder).as_posix(), p) for p in folder.rglob("*") if p.is_file())
    with zipfile.ZipFile(zip_path, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        for rel, path in files:
            info = zipfile.ZipInfo(prefix + rel, FIXED_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o100644 << 16
            zf.writestr(info, path.read_bytes(), compresslevel=9)


def sort_zip(zip_path: Path) -> None:
    """Rewrite ``zip_path`` with its entries sorted by name (Blender's CLI adds them in the order the
    file system lists them), so that the extension zip too has the same bytes on every machine."""
    with zipfile.ZipFile(zip_path) as zf:
        entries = sorted(((info, zf.read(info)) for info in zf.infolist()), key=lambda e: e[0].filename)
    tmp = zip_path.with_name(f".{zip_path.name}.sorted")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        for info, data in entries:
            new = zipfile.ZipInfo(info.filename, FIXED_TIME)
            new.compress_type, new.external_attr = info.compress_type, 0o100644 << 16
            zf.writestr(new, data, compresslevel=9)
    os.replace(tmp, zip_path)


def _run_cli(cli: Path, *args: str, what: Path, staged: Path, source: Path) -> None:
    """Run Blender's extension CLI with this Python; its complaint as one line when it refuses (the
    staged copy's paths in it shown as the sources')."""
    try:
        res = subprocess.run([sys.executable, "-I", str(cli), *args], capture_output=True, text=True,
                             timeout=CLI_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise InputError(f"Blender's extension CLI ({args[0]}) did not finish in {CLI_TIMEOUT_S} s", what) from None
    if res.returncode != 0:
        lines = [ln.strip() for ln in (res.stderr + "\n" + res.stdout).splitlines() if ln.strip()]
        said = " ".join(lines[-1].replace(str(staged), str(source)).split())[:300] if lines else \
            f"exit code {res.returncode}"
        raise InputError(f"Blender's extension CLI refused the add-on ({args[0]}): {said}", what)


# ----------------------------------------------------------------------------------------- build

def build_addon(out_dir: str | Path, source: str | Path | None = None, flag: str = "--out") -> dict:
    """Write ``realy_blender-<version>.zip`` (extension, Blender 4.2+) and
    ``realy_blender-<version>-legacy.zip`` (add-on, Blender 3.4-4.1) into the folder ``out_dir``,
    which appears complete or not at all (it may be new, empty or an earlier output of this command).

    Returns ``{"version", "extension_zip", "legacy_zip", "modules" (packed realy_build files,
    relative), "addon_files", "validated" (by Blender's extension CLI), "note" (or None),
    "seconds"}``. A one-line :class:`UsageError` for an unusable output folder, :class:`InputError`
    for sources that cannot be packed; nothing is written then."""
    t0 = time.perf_counter()
    source = Path(os.path.realpath(source if source is not None else DEFAULT_SOURCE))
    if not (source / "__init__.py").is_file():
        raise UsageError("the add-on's sources (blender_addon/realy_blender/__init__.py) are not there; run from a "
                         "checkout of the repository or give the folder with --source", source)
    if source.name != ADDON_ID:
        raise UsageError(f"the add-on's folder must be named {ADDON_ID} (its package name)", source)
    files = addon_files(source)
    modules = module_closure(source, PACKAGE_DIR)
    inputs = [source / f for f in files] + [PACKAGE_DIR / m for m in modules]
    guard.check_output_dir(out_dir, flag, inputs)
    real_out = Path(os.path.realpath(os.path.abspath(os.path.expanduser(str(out_dir)))))
    for folder in (source, PACKAGE_DIR):
        if folder == real_out or folder in real_out.parents:
            raise UsageError(f"{flag} lies inside the sources ({folder}); choose a folder outside them", out_dir)
    version = addon_version(source)
    ext_name, legacy_name = f"{ADDON_ID}-{version}.zip", f"{ADDON_ID}-{version}-legacy.zip"
    cli = extension_cli()
    out = Path(out_dir)
    with staged_dir(out, tag="partial", owner=OWNER) as stage:
        build = stage / ".build"
        staged = build / ADDON_ID
        for rel in files:
            (staged / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source / rel, staged / rel)
        for rel in modules:
            (staged / PACKAGE / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(PACKAGE_DIR / rel, staged / PACKAGE / rel)
        _fix_times(staged)
        if cli is not None:
            _run_cli(cli, "build", "--source-dir", str(staged), "--output-filepath", str(stage / ext_name),
                     what=source / MANIFEST, staged=staged, source=source)
            sort_zip(stage / ext_name)
            _run_cli(cli, "validate", str(stage / ext_name), what=source / MANIFEST, staged=staged, source=source)
            note = None
        else:
            write_zip(staged, stage / ext_name)
            note = ("the extension zip was not validated: Blender's extension CLI comes with the bpy wheel, which is "
                    "not installed (pip install 'realy-suite[render]')")
        write_zip(staged, stage / legacy_name, prefix=ADDON_ID + "/")
        shutil.rmtree(build)
    return {"version": version, "extension_zip": out / ext_name, "legacy_zip": out / legacy_name,
            "modules": modules, "addon_files": files, "validated": cli is not None, "note": note,
            "seconds": time.perf_counter() - t0}
