"""REALY Suite: build region-aware 3D face benchmarks from raw scans, render them, and evaluate
face reconstructions region by region (REALY, ECCV 2022). See README.md and CONTRIBUTING.md."""

from __future__ import annotations

import functools
import subprocess
from importlib import metadata
from pathlib import Path

try:
    __version__ = metadata.version("realy-suite")
except metadata.PackageNotFoundError:  # run from a checkout that is not installed (blender -b -P ...)
    __version__ = "0.1.0+unknown"


@functools.lru_cache(maxsize=1)
def _git_commit() -> str | None:
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return None
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return out + ("-dirty" if dirty else "") if out else None


def provenance() -> dict:
    """What made an output: ``{"realy_suite": version, "commit": git commit or None}`` (the commit
    has ``-dirty`` appended when the checkout has uncommitted changes). Every JSON the suite writes
    carries it under the key ``"made_by"``."""
    return {"realy_suite": __version__, "commit": _git_commit()}
