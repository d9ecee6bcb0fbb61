"""The template-masks folder, numpy only (imported inside Blender's own Python by the add-on).

A masks folder holds ``<name>.txt`` (one vertex index per line) for each of the four REALY
regions and each cavity set, and ``masks.json``::

    {"format": "realy-suite template masks v1", "index_base": 0, "n_vertices": N,
     "regions": {"nose": "nose.txt", ...}, "cavities": {"eyeballs": "eyeballs.txt", ...},
     "made_by": {...}}

Regions overlap only slightly and only where they touch (see :mod:`realy_build.template_masks`):
nose/forehead, nose/cheek, forehead/cheek and mouth/cheek may share a band; nose/mouth and
forehead/mouth never do, and no region takes cavity vertices. :func:`mask_warnings` names what
breaks those rules (an edited folder still loads: the rules are advice, not format).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import provenance
from .errors import InputError
from .fileio import write_text_atomic
from .guard import check_id, check_input_dir
from .layout import CAVITIES, REGIONS
from .mesh import read_text_input

MASKS_FORMAT = "realy-suite template masks v1"

#: Region pairs that share a thin band where they touch; any other overlap is unexpected.
EXPECTED_OVERLAPS = frozenset({frozenset(p) for p in (("nose", "forehead"), ("nose", "cheek"),
                                                      ("forehead", "cheek"), ("mouth", "cheek"))})
#: Overlay colours (linear RGB) of the regions, in the figures and in Blender.
REGION_COLORS = {
    "nose": (0.90, 0.25, 0.20),
    "mouth": (0.20, 0.45, 0.90),
    "forehead": (0.95, 0.75, 0.15),
    "cheek": (0.25, 0.75, 0.35),
}


@dataclass
class TemplateMasks:
    """Vertex sets on a template: the four REALY regions and the cavity (pseudo-face) areas."""

    regions: dict[str, np.ndarray]  # name -> sorted vertex indices
    cavities: dict[str, np.ndarray]
    faces: np.ndarray | None = field(default=None, repr=False)  # template triangles, for region_faces
    n_vertices: int | None = None

    def region_faces(self, name: str) -> np.ndarray:
        """Boolean mask over the template's faces: all three vertices in region (or cavity) ``name``."""
        if self.faces is None or self.n_vertices is None:
            raise ValueError("these masks carry no template faces; build them with the mesh")
        idx = self.regions[name] if name in self.regions else self.cavities[name]
        inside = np.zeros(self.n_vertices, dtype=bool)
        inside[idx] = True
        return inside[self.faces].all(axis=1)

    def vertex_mask(self, name: str) -> np.ndarray:
        idx = self.regions[name] if name in self.regions else self.cavities[name]
        out = np.zeros(int(self.n_vertices), dtype=bool)
        out[idx] = True
        return out


def save_template_masks(masks: TemplateMasks, directory: str | Path) -> Path:
    """Write ``<name>.txt`` (0-based vertex index per line) per region and cavity, and ``masks.json``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    files: dict[str, dict[str, str]] = {"regions": {}, "cavities": {}}
    for kind, sets in (("regions", masks.regions), ("cavities", masks.cavities)):
        for name, idx in sets.items():
            fname = f"{name}.txt"
            write_text_atomic(directory / fname, "".join(f"{int(i)}\n" for i in np.sort(idx)))
            files[kind][name] = fname
    n = masks.n_vertices
    if n is None:
        all_idx = [a for s in (masks.regions, masks.cavities) for a in s.values() if len(a)]
        n = int(max(a.max() for a in all_idx)) + 1 if all_idx else 0
    meta = {"format": MASKS_FORMAT, "index_base": 0, "n_vertices": int(n), **files, "made_by": provenance()}
    write_text_atomic(directory / "masks.json", json.dumps(meta, indent=2) + "\n")
    return directory / "masks.json"


def _read_index_file(path: Path, n_vertices: int | None, base: int, name: str, kind: str) -> np.ndarray:
    """One mask file: a vertex index (``base``-based) per line, every one on the template."""
    text = read_text_input(path, f"mask file of {name!r} (listed in masks.json)")
    vals = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        row = raw.partition("#")[0].strip()
        if not row:
            continue
        digits = row[1:] if row[0] in "+-" else row
        if not (digits.isascii() and digits.isdigit()) or len(row) > 18:
            what = "several values: one index per line is expected" if len(row.split()) > 1 else "not a vertex index"
            raise InputError(f"line {lineno}: {what}: {row[:40]!r}", path)
        vals.append(int(row))
    idx = np.asarray(vals, dtype=np.int64) - base
    if idx.size > 2 and set(np.unique(idx + base).tolist()) <= {0, 1} \
            and (n_vertices is None or idx.size == n_vertices):
        raise InputError(f"holds {idx.size} values that are all 0 or 1: a 0/1 mask with one value per vertex, but "
                         "a mask file lists the region's vertex indices, one per line", path)
    if idx.size and idx.min() < 0:
        raise InputError(f"negative vertex index {int(idx.min()) + base} (index base {base})", path)
    if n_vertices is not None and idx.size and idx.max() >= n_vertices:
        raise InputError(f"vertex index {int(idx.max()) + base} out of range: the template has {n_vertices} "
                         "vertices (masks made for another template?)", path)
    if kind == "regions" and not idx.size:
        raise InputError(f"region {name!r} is empty (no vertex indices)", path)
    return np.unique(idx)


def _whole(meta: dict, key: str, meta_path: Path, allowed=None, minimum: int = 0):
    value = meta.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum \
            or (allowed is not None and value not in allowed):
        need = " or ".join(map(str, allowed)) if allowed else f"a whole number from {minimum}"
        raise InputError(f"'{key}' must be {need}, got {json.dumps(value)[:40]}", meta_path)
    return value


def load_template_masks(directory: str | Path, n_vertices: int | None = None,
                        faces: np.ndarray | None = None) -> TemplateMasks:
    """Read masks written by :func:`save_template_masks` (or edited by the add-on). Every problem
    (a missing or malformed file, an index past the template, a file name that is not a plain name
    in the folder) is a one-line :class:`InputError` naming the file."""
    directory = Path(directory)
    if os.path.lexists(directory):  # a file, a broken link, no permission: say so
        check_input_dir(directory, "template masks folder", usage=False)
    meta_path = directory / "masks.json"
    if not os.path.lexists(meta_path):
        raise InputError("masks.json not found: not a template-masks folder (run the masks stage first)", meta_path)
    try:
        meta = json.loads(read_text_input(meta_path, "masks.json"))
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc.msg} at line {exc.lineno})", meta_path) from None
    except RecursionError:
        raise InputError("not valid JSON (nested too deeply)", meta_path) from None
    if not isinstance(meta, dict) or meta.get("format") != MASKS_FORMAT:
        raise InputError(f"unknown format {meta.get('format') if isinstance(meta, dict) else None!r} "
                         f"(expected {MASKS_FORMAT!r})", meta_path)
    file_n = _whole(meta, "n_vertices", meta_path, minimum=1)
    if n_vertices is not None and file_n is not None and int(file_n) != int(n_vertices):
        raise InputError(f"masks were made for a template with {file_n} vertices, this one has {n_vertices}",
                         meta_path)
    n = int(n_vertices) if n_vertices is not None else file_n
    base = _whole(meta, "index_base", meta_path, allowed=(0, 1)) or 0
    sets: dict[str, dict[str, np.ndarray]] = {}
    for kind, names in (("regions", REGIONS), ("cavities", CAVITIES)):
        listed = meta.get(kind)
        if not isinstance(listed, dict):
            raise InputError(f"'{kind}' missing or not an object", meta_path)
        missing = [nm for nm in names if nm not in listed]
        if kind == "regions" and missing:
            raise InputError(f"regions missing: {', '.join(missing)}", meta_path)
        for nm, fn in listed.items():
            if not isinstance(fn, str):
                raise InputError(f"'{kind}.{nm}' must be a file name, got {json.dumps(fn)[:40]}", meta_path)
            check_id(fn, f"the file name of '{kind}.{nm}'", meta_path, usage=False)
        sets[kind] = {nm: _read_index_file(directory / fn, n, base, nm, kind) for nm, fn in listed.items()}
    return TemplateMasks(sets["regions"], sets["cavities"], faces=faces, n_vertices=n)


def mask_warnings(regions: dict[str, np.ndarray], cavities: dict[str, np.ndarray] | None = None) -> list[str]:
    """One line per problem the format does not expect: a missing or empty region, two regions that
    overlap although they never touch, a region holding cavity vertices."""
    out = [f"region {r!r} is empty" for r in REGIONS if not len(regions.get(r, ()))]
    names = [r for r in REGIONS if len(regions.get(r, ()))]
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            both = np.intersect1d(regions[a], regions[b])
            if both.size and frozenset((a, b)) not in EXPECTED_OVERLAPS:
                out.append(f"regions {a!r} and {b!r} overlap on {both.size} vertices (they never touch in REALY)")
    for r in names:
        for c, idx in (cavities or {}).items():
            both = np.intersect1d(regions[r], idx)
            if both.size:
                out.append(f"region {r!r} holds {both.size} vertices of the cavity set {c!r}")
    return out
