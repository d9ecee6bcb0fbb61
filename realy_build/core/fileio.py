"""Writing files so that nothing half-written is ever seen: atomic files, staged folders.

numpy only: this module is imported inside Blender's own Python.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from .errors import InputError

_UMASK = os.umask(0)
os.umask(_UMASK)


def format_rows(fmt: str, arr: np.ndarray) -> str:
    """Format every row of ``arr`` with ``fmt`` (one "%" operation for the whole array: fast)."""
    arr = np.asarray(arr)
    if arr.shape[0] == 0:
        return ""
    return ((fmt + "\n") * arr.shape[0]) % tuple(arr.ravel().tolist())


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path``; rename it into place only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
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
    so a failure leaves nothing half-written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stage = out_dir / f".{tag}.partial-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    try:
        yield stage
        for item in sorted(stage.iterdir()):
            dest = out_dir / item.name
            if item.is_dir() and dest.is_dir():
                shutil.rmtree(dest)
            os.replace(item, dest)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


@contextlib.contextmanager
def staged_dir(final: str | Path, tag: str = "partial"):
    """Yield a hidden staging folder beside ``final``; when the block succeeds, it takes the place of
    ``final`` (an older ``final`` is moved aside first, then removed). The staging folder is always
    removed, so a failure leaves ``final`` as it was and nothing half-written."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    stage = final.parent / f".{final.name}.{tag}-{os.getpid()}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    try:
        yield stage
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
