"""What every benchmark records about the machine, and how it writes its results."""

from __future__ import annotations

import importlib.metadata as md
import json
import os
import platform
from pathlib import Path


def machine_info(packages: tuple[str, ...] = ()) -> dict:
    """Platform, Python, CPU count and model, load average now; versions of ``packages``."""
    model = ""
    try:
        model = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                      if ln.startswith("model name")), "")
    except OSError:
        pass
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count(),
            "cpu_model": model or platform.processor()}
    if packages:
        versions = {}
        for pkg in packages:
            try:
                versions[pkg] = md.version(pkg)
            except md.PackageNotFoundError:
                versions[pkg] = None
        info["versions"] = versions
    info["load_avg_at_start"] = [round(x, 2) for x in os.getloadavg()]
    return info


def write_results(path: Path | None, summary: dict) -> None:
    """The results as indented JSON (``default=str`` for paths and the like), when a path is given."""
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(summary, indent=1, default=str))
