"""Writing files so that nothing half-written is ever seen: atomic files, staged folders.

numpy only: this module is imported inside Blender's own Python.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import stat
import tempfile
import time
from pathlib import Path

import numpy as np

from .console import signals_held
from .errors import InputError, UsageError

_UMASK = os.umask(0)
os.umask(_UMASK)


def format_rows(fmt: str, arr: np.ndarray) -> str:
    """Format every row of ``arr`` with ``fmt`` (one "%" operation for the whole array: fast)."""
    arr = np.asarray(arr)
    if arr.shape[0] == 0:
        return ""
    return ((fmt + "\n") * arr.shape[0]) % tuple(arr.ravel().tolist())


#: The file that marks a folder as a command's output, so that replacing it can never remove
#: anything else: one line, the command that wrote it.
OUTPUT_MARKER = ".realy-output"

_STAGING = re.compile(r"^\.(?P<name>.+)\.(?P<tag>[A-Za-z0-9_]+)-(?P<pid>\d+)(?:\.[^/]*)?$")
_SWEPT: set[str] = set()


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (on this machine)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_staging(folder: str | Path) -> list[Path]:
    """Remove the staging folders and temporary files (``.NAME.TAG-PID[...]``) that processes which
    no longer run left in ``folder`` (killed with SIGKILL, or a machine that lost power). Those of
    live processes, this one included, are left alone. Returns what was removed."""
    folder = Path(folder)
    removed = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        m = _STAGING.match(name)
        if m is None or m["tag"] not in ("partial", "old", "part") and not m["tag"].endswith("partial"):
            continue
        pid = int(m["pid"])
        if pid == os.getpid() or pid_alive(pid):
            continue
        path = folder / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                path.unlink()
        removed.append(path)
    return removed


def remove_now(folder: str | Path, tries: int = 50) -> bool:
    """Remove a staging folder that another thread of this process may still be writing into (the
    render's signal watcher, while Blender writes a view): renamed first to the name an old output
    of this process takes, so that no new file can land in it by its path, then deleted, again while
    anything is left (a file created between listing and removal). Returns whether it is gone."""
    folder = Path(folder)
    target = folder
    m = _STAGING.match(folder.name)
    if m is not None:
        aside = folder.with_name(folder.name[:m.start("tag")] + f"old-{m['pid']}")
        try:
            os.rename(folder, aside)
            target = aside
        except OSError:
            pass
    for _ in range(tries):
        for path in {target, folder}:  # (Blender makes a missing output folder again when it saves)
            shutil.rmtree(path, ignore_errors=True)
        if not (os.path.lexists(target) or os.path.lexists(folder)):
            return True
        time.sleep(0.01)
    return False


def _sweep_once(folder: Path) -> None:
    key = os.path.abspath(folder)
    if key not in _SWEPT:
        _SWEPT.add(key)
        remove_stale_staging(folder)


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path``; rename it into place only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _sweep_once(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.part-{os.getpid()}.", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def staged_outputs(out_dir: str | Path, tag: str):
    """Yield a hidden staging folder inside ``out_dir``; when the block succeeds, move everything in
    it into ``out_dir`` (replacing files and folders of the same names). The stage is always removed,
    so a failure leaves nothing half-written; stale stages of dead processes are removed first."""
    out_dir = Path(out_dir)
    if os.path.lexists(out_dir) and not out_dir.is_dir():
        raise UsageError("the output folder exists and is a file, not a folder", out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(out_dir)
    stage = out_dir / f".{tag}.partial-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    try:
        yield stage
        with signals_held():
            for item in sorted(stage.iterdir()):
                dest = out_dir / item.name
                if item.is_dir() and dest.is_dir() and not dest.is_symlink():
                    shutil.rmtree(dest)
                os.replace(item, dest)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def replaceable_problem(final: str | Path, owner: str) -> str | None:
    """Why folder ``final`` may not be replaced by ``owner``'s output, or None when it may: it does
    not exist, is empty, or holds the :data:`OUTPUT_MARKER` that ``owner`` wrote."""
    final = Path(final)
    if not os.path.lexists(final):
        return None
    if final.is_symlink() or not final.is_dir():
        return "exists and is not a folder"
    try:
        entries = os.listdir(final)
    except OSError as exc:
        return f"cannot be read ({exc.strerror or exc})"
    if not entries:
        return None
    marker = None
    path = final / OUTPUT_MARKER
    try:
        if stat.S_ISREG(os.lstat(path).st_mode) and path.stat().st_size < 4096:  # never a FIFO
            marker = path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError):
        pass
    if marker == owner:
        return None
    if marker:
        return f"holds the output of {marker}, not of {owner}; it is left alone"
    return (f"exists and is not an output of {owner} (no {OUTPUT_MARKER} marker): it is left alone; "
            "choose a new or empty folder")


def check_replaceable(final: str | Path, owner: str, flag: str = "--out") -> None:
    """A :class:`UsageError` when :func:`replaceable_problem` finds one."""
    problem = replaceable_problem(final, owner)
    if problem is not None:
        raise UsageError(f"{flag} {problem}", final)


@contextlib.contextmanager
def staged_dir(final: str | Path, tag: str = "partial", owner: str | None = None):
    """Yield a hidden staging folder beside ``final``; when the block succeeds, it takes the place of
    ``final`` (an older ``final`` is moved aside first, then removed). The staging folder is always
    removed, so a failure leaves ``final`` as it was and nothing half-written.

    ``owner`` (a command name) marks the folder as that command's output (:data:`OUTPUT_MARKER`)
    and refuses to replace a non-empty ``final`` that it did not mark; an existing file in the way
    is always refused. Stale staging folders of dead processes beside ``final`` are removed first."""
    final = Path(final)
    if os.path.lexists(final) and (final.is_symlink() or not final.is_dir()):
        raise UsageError("the output folder exists and is not a folder", final)
    if owner is not None:
        check_replaceable(final, owner)
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(final.parent)
    stage = final.parent / f".{final.name}.{tag}-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    try:
        yield stage
        if owner is not None:
            (stage / OUTPUT_MARKER).write_text(owner + "\n", encoding="utf-8")
            check_replaceable(final, owner)  # again: another process may have put something there
        with signals_held():
            if final.exists():
                old = final.parent / f".{final.name}.old-{os.getpid()}"
                shutil.rmtree(old, ignore_errors=True)
                final.rename(old)
                stage.rename(final)
                shutil.rmtree(old, ignore_errors=True)
            else:
                stage.rename(final)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write a UTF-8 text file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def parse_bytes(path: str | Path, parse, what: str, errors: tuple[type[BaseException], ...]):
    """``parse(data, path)`` of a file's bytes. The errors a malformed file raises in ``parse``
    (``errors``) become one :class:`InputError` naming the file and saying it is not a readable
    ``what``; an :class:`InputError` from ``parse`` passes through."""
    path = Path(path)
    data = path.read_bytes()
    try:
        return parse(data, path)
    except InputError:
        raise
    except errors as exc:
        raise InputError(f"not a readable {what} file ({type(exc).__name__}: {exc})", path) from None
