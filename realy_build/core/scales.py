"""The metrical scale file (``metrical_scale.txt``): one mm-per-unit value per subject, line k for
subject k (1-based). The file is line-indexed: a blank or broken line is that subject's problem,
never a shift of every later subject (``np.loadtxt`` skips blank lines, which would give subject
2 the scale of subject 3).

Standard library only: this module is imported inside Blender's own Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError
from .guard import read_input_bytes

#: A metrical scale above this many mm per unit is not a face scan's (REALY's are 0.1 to 10).
MAX_MM_PER_UNIT = 1e6


@dataclass(frozen=True)
class MetricalScales:
    """The lines of a metrical scale file, parsed one by one; :meth:`of` gives a subject's scale or
    that subject's one-line error."""

    path: Path
    values: tuple  # per line: a float, or the problem (str) of that line

    def __len__(self) -> int:
        return len(self.values)

    def of(self, subject_id: int, subject: str | None = None) -> float:
        """The mm per unit of ``subject_id`` (line ``subject_id``), or an :class:`InputError`."""
        if not isinstance(subject_id, int) or subject_id < 1 or subject_id > len(self.values):
            raise InputError(f"no metrical scale for subject {subject_id} (the file has {len(self.values)} lines)",
                             self.path, subject)
        value = self.values[subject_id - 1]
        if isinstance(value, str):
            raise InputError(f"line {subject_id} (the scale of subject {subject_id}) {value}", self.path, subject)
        return value


def _parse_line(line: str) -> float | str:
    fields = line.replace(",", " ").split()
    if not fields:
        return "is blank: one positive number of mm per scan unit is expected"
    if len(fields) > 1:
        return (f"has {len(fields)} values ({' '.join(fields[:3])}{' ...' if len(fields) > 3 else ''}): "
                "one number per line is expected")
    try:
        value = float(fields[0])
    except ValueError:
        return f"is not a number ({fields[0][:40]!r})"
    if not math.isfinite(value) or value <= 0:
        return f"is {value}: a metrical scale must be a positive number of mm per scan unit"
    if value > MAX_MM_PER_UNIT:
        return f"is {value:g} mm per unit, beyond any face scan's scale (at most {MAX_MM_PER_UNIT:g})"
    return value


def parse_scales(data: bytes, path: str | Path) -> MetricalScales:
    """Parse the bytes of a metrical scale file (UTF-8, an optional BOM, LF or CRLF)."""
    path = Path(path)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"metrical scale file is not UTF-8 text (byte {exc.start})", path) from None
    if "\x00" in text:
        raise InputError("metrical scale file is binary (it holds NUL bytes), not text", path)
    lines = text.splitlines()
    while lines and not lines[-1].strip():  # trailing blank lines belong to no subject
        lines.pop()
    if not lines:
        raise InputError("metrical scale file is empty", path)
    values = tuple(_parse_line(line) for line in lines)
    if not any(isinstance(v, float) for v in values):  # the whole file is unusable: say so once
        raise InputError(f"no line holds a metrical scale: line 1 {values[0]}", path)
    return MetricalScales(path, values)


def read_scales(path: str | Path) -> MetricalScales:
    """Read a metrical scale file; file-level problems (missing, a folder, not text, empty) raise
    :class:`InputError`, a line's problem only when that subject's scale is asked for."""
    return parse_scales(read_input_bytes(path, "metrical scale file"), path)
