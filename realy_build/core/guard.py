"""Guards at the edges of every command: ids that become path components, numbers from flags and
config files, input paths that must be regular files or folders, and output paths that must be
writable and must not hold an input.

Each check raises :class:`~realy_build.core.errors.InputError` (a subject's data) or
:class:`~realy_build.core.errors.UsageError` (an argument: exit code 2) with one line that names
the file or flag and the problem. numpy-free: this module is imported inside Blender's Python.
"""

from __future__ import annotations

import errno
import math
import numbers
import os
import stat
import tempfile
from collections.abc import Iterable
from pathlib import Path

from .errors import InputError, UsageError

#: The longest file name most file systems take, in bytes.
NAME_MAX = 255


# ------------------------------------------------------------------------------------------ ids

def id_problem(value, reserve: int = 0) -> str | None:
    """Why ``value`` cannot be one path component (a file or folder name), or None when it can.

    ``reserve``: bytes the caller appends (``".obj"``: 4) that must still fit in :data:`NAME_MAX`."""
    if not isinstance(value, str):
        return f"must be text, got {type(value).__name__}"
    if value == "":
        return "is empty"
    if value in (".", ".."):
        return f"is {value!r}, which names a folder, not a subject"
    if "/" in value or "\\" in value or (os.altsep and os.altsep in value):
        return f"{value!r} contains a path separator"
    if value.startswith("."):
        return f"{value!r} starts with '.' (a hidden file)"
    if not value.isprintable():
        bad = next(c for c in value if not c.isprintable())
        return f"{value!r} contains the unprintable character U+{ord(bad):04X}"
    if value != value.strip():
        return f"{value!r} starts or ends with white space"
    try:
        size = len(value.encode("utf-8"))
    except UnicodeEncodeError:
        return f"{value!r} is not valid UTF-8 text"
    if size + reserve > NAME_MAX:
        return f"is {size} bytes long; a file name takes at most {NAME_MAX - reserve}"
    return None


def check_id(value, what: str = "subject id", path: str | Path | None = None, reserve: int = 0,
             usage: bool = True) -> str:
    """``value`` when it can be used as one path component; else a one-line error
    (:class:`UsageError` when ``usage``, else :class:`InputError` naming ``path``)."""
    problem = id_problem(value, reserve)
    if problem is None:
        return value
    cls = UsageError if usage else InputError
    raise cls(f"{what} {problem}: it names files and folders, so it must be a plain name "
              "(no '/', not '.' or '..', printable)", path)


# -------------------------------------------------------------------------------------- numbers

def check_number(value, name: str, *, minimum: float | None = None, maximum: float | None = None,
                 min_open: bool = False, max_open: bool = False, integer: bool = False,
                 path: str | Path | None = None):
    """``value`` as an int (``integer``) or float when it is a finite number in range; else a
    :class:`UsageError` naming ``name`` (a flag or config key) and, when given, the file."""
    kind = "a whole number" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise UsageError(f"{name} must be {kind}, got {value!r}", path)
    if integer:
        if isinstance(value, float):
            if not (math.isfinite(value) and value.is_integer()):
                raise UsageError(f"{name} must be {kind}, got {value!r}", path)
        value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise UsageError(f"{name} must be a finite number, got {value!r}", path)
    low = minimum is not None and (value <= minimum if min_open else value < minimum)
    high = maximum is not None and (value >= maximum if max_open else value > maximum)
    if low or high:
        raise UsageError(f"{name} must be {_range_text(minimum, maximum, min_open, max_open)}, got {value!r}", path)
    return value


def _range_text(minimum, maximum, min_open, max_open) -> str:
    def num(x):
        return f"{x:g}" if isinstance(x, float) else str(x)

    if minimum is not None and maximum is not None:
        return f"in {'(' if min_open else '['}{num(minimum)}, {num(maximum)}{')' if max_open else ']'}"
    if minimum is not None:
        if minimum == 0:
            return "positive" if min_open else "at least 0"
        return f"{'above' if min_open else 'at least'} {num(minimum)}"
    return f"{'below' if max_open else 'at most'} {num(maximum)}"


def number_type(*, integer: bool = False, **limits):
    """An argparse ``type=`` that parses a number and applies :func:`check_number` (the flag's
    name is filled in by :class:`~realy_build.core.console.Parser`)."""
    import argparse

    def parse(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {'a whole number' if integer else 'a number'}, "
                                             f"got {text!r}") from None
        try:
            return check_number(value, "value", integer=integer, **limits)
        except UsageError as exc:
            raise argparse.ArgumentTypeError(exc.problem.removeprefix("value ")) from None

    parse.__name__ = "integer" if integer else "number"
    return parse


def path_type(text: str) -> Path:
    """An argparse ``type=`` for a path: not empty (an unset shell variable) and without NUL bytes."""
    import argparse

    if text == "":
        raise argparse.ArgumentTypeError("is empty (an unset shell variable?); give a path")
    if "\0" in text:
        raise argparse.ArgumentTypeError("contains a NUL byte")
    return Path(text)


# ----------------------------------------------------------------------------------------- inputs

def _stat(path: Path, what: str, subject, cls, missing: str | None = None) -> os.stat_result:
    try:
        return os.stat(path)
    except FileNotFoundError:
        if os.path.islink(path):
            raise cls(f"{what} is a broken symbolic link", path, subject) from None
        raise cls(missing or f"{what} not found", path, subject) from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise cls(f"{what} is a symbolic link loop", path, subject) from None
        if exc.errno == errno.ENOTDIR:
            raise cls(f"{what} not found (a parent of it is a file, not a folder)", path, subject) from None
        raise cls(f"{what} cannot be read ({exc.strerror or exc})", path, subject) from None


def _kind(mode: int) -> str:
    if stat.S_ISFIFO(mode):
        return "a named pipe (FIFO)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def check_input_file(path: str | Path, what: str = "file", subject: str | None = None,
                     usage: bool = False, missing: str | None = None) -> Path:
    """``path`` when it is a readable regular file; else one line saying what it is instead (a
    folder, a FIFO, a link loop, missing, unreadable). Never opens it, so a FIFO cannot hang.
    ``missing``: the problem to say when it does not exist (default ``WHAT not found``)."""
    path = Path(path)
    cls = UsageError if usage else InputError
    st = _stat(path, what, subject, cls, missing)
    if stat.S_ISDIR(st.st_mode):
        raise cls(f"{what} is a folder, not a file", path, subject)
    if not stat.S_ISREG(st.st_mode):
        raise cls(f"{what} is {_kind(st.st_mode)}, not a regular file", path, subject)
    if not os.access(path, os.R_OK):
        raise cls(f"{what} cannot be read (permission denied)", path, subject)
    return path


def check_input_dir(path: str | Path, what: str = "folder", subject: str | None = None,
                    usage: bool = True) -> Path:
    """``path`` when it is a readable folder; else one line (:class:`UsageError` by default)."""
    path = Path(path)
    cls = UsageError if usage else InputError
    st = _stat(path, what, subject, cls)
    if not stat.S_ISDIR(st.st_mode):
        raise cls(f"{what} is a file, not a folder" if stat.S_ISREG(st.st_mode) else
                  f"{what} is {_kind(st.st_mode)}, not a folder", path, subject)
    if not os.access(path, os.R_OK | os.X_OK):
        raise cls(f"{what} cannot be read (permission denied)", path, subject)
    return path


def read_input_bytes(path: str | Path, what: str = "file", subject: str | None = None) -> bytes:
    """The bytes of a regular file, with :func:`check_input_file`'s one-line errors."""
    path = check_input_file(path, what, subject)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise InputError(f"{what} cannot be read ({exc.strerror or exc})", path, subject) from None


# ---------------------------------------------------------------------------------------- outputs

def _resolved(path: str | Path) -> Path:
    return Path(os.path.abspath(os.path.expanduser(str(path))))


def _probe_writable(folder: Path, flag: str, target: Path) -> None:
    """Create and remove a file in ``folder``: the only test that also sees read-only mounts."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".realy-write-test.", dir=folder)
    except OSError as exc:
        raise UsageError(f"{flag}: cannot write in {folder} ({exc.strerror or exc})", target) from None
    os.close(fd)
    os.unlink(tmp)


def _nearest_existing(path: Path, flag: str) -> Path:
    """The closest existing ancestor of ``path`` (``path`` itself when it exists); an ancestor that
    is a file means the path can never be made."""
    for parent in [path, *path.parents]:
        if os.path.lexists(parent):
            if parent != path and not parent.is_dir():
                raise UsageError(f"{flag} cannot be made: {parent} is a file, not a folder", path)
            return parent
    return Path(path.anchor or "/")


def _inputs_inside(out: Path, inputs: Iterable[str | Path | None]) -> Path | None:
    """The input that ``out`` equals (first) or contains, if any."""
    outs = {out, Path(os.path.realpath(out))}  # as written and with symbolic links followed
    paths = [q for item in inputs if item is not None
             for q in dict.fromkeys((_resolved(item), Path(os.path.realpath(_resolved(item)))))]
    return (next((p for p in paths if p in outs), None)
            or next((p for p in paths if any(o in p.parents for o in outs)), None))


#: Bytes an output's name must leave free for the staging and temporary names made beside it
#: (``.NAME.partial-PID``, ``.NAME.part-PID.XXXXXXXX``).
STAGING_RESERVE = 32


def _check_name_lengths(res: Path, flag: str, shown) -> None:
    """Every component of ``res`` that does not exist yet fits a file name, with room for the
    staging names made beside it; the whole path fits the system's limit."""
    try:
        path_max = os.pathconf("/", "PC_PATH_MAX")
    except (OSError, ValueError, AttributeError):
        path_max = 4096
    if len(os.fsencode(str(res))) + STAGING_RESERVE >= path_max:
        raise UsageError(f"{flag} is a path of {len(os.fsencode(str(res)))} bytes; paths take at most "
                         f"{path_max - STAGING_RESERVE - 1} here", shown)
    for part in [res, *res.parents]:
        if os.path.lexists(part):
            break
        size = len(os.fsencode(part.name))
        if size + STAGING_RESERVE > NAME_MAX:
            raise UsageError(f"{flag}: the name {part.name[:40]!r}... is {size} bytes long; a file or folder name "
                             f"takes at most {NAME_MAX - STAGING_RESERVE} here", shown)


def _not_a_folder(res: Path, flag: str, shown) -> None:
    if os.path.islink(res) and not os.path.exists(res):
        raise UsageError(f"{flag} is a broken symbolic link (to {os.readlink(res)})", shown)
    raise UsageError(f"{flag} exists and is a file, not a folder", shown)


def check_output_dir(out: str | Path, flag: str = "--out", inputs: Iterable[str | Path | None] = (),
                     probe: bool = True) -> Path:
    """Refuse, before any work, an output folder that is an existing file, that equals or contains
    one of ``inputs``, whose name is too long, or that cannot be created or written. Returns
    ``out`` unchanged."""
    res = _resolved(out)
    if os.path.lexists(res) and not res.is_dir():
        _not_a_folder(res, flag, out)
    _check_name_lengths(res, flag, out)
    held = _inputs_inside(res, inputs)
    if held is not None:
        what = "is" if held in (res, Path(os.path.realpath(res))) else "contains"
        raise UsageError(f"{flag} {what} the input {held}: writing there could replace or delete it; "
                         "choose another folder", out)
    base = _nearest_existing(res, flag)
    if probe:
        _probe_writable(base, flag, Path(out))
    return Path(out)


def check_output_file(path: str | Path, flag: str = "--out", inputs: Iterable[str | Path | None] = (),
                      probe: bool = True) -> Path:
    """Refuse, before any work, an output file that is a folder, that is one of ``inputs``, or
    whose folder cannot be created or written. Returns ``path`` unchanged."""
    res = _resolved(path)
    _check_name_lengths(res, flag, path)
    if res.is_dir():
        raise UsageError(f"{flag} is a folder; a file name is expected", path)
    if os.path.lexists(res) and not res.is_file():
        raise UsageError(f"{flag} exists and is not a regular file", path)
    held = _inputs_inside(res, inputs)
    if held is not None:
        raise UsageError(f"{flag} is the input {held}: it would be overwritten; choose another name", path)
    base = _nearest_existing(res.parent, flag)
    if probe:
        _probe_writable(base, flag, Path(path))
    return Path(path)
