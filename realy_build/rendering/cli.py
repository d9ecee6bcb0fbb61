"""``realy-render``: the render stage's command line (also
``blender -b -P realy_build/render.py -- ARGS`` and ``python -m realy_build.render ARGS``)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ..core.console import logging_as
from ..core.errors import InputError
from ..render_config import load_config
from .views import render_subject

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="realy_build/render.py",
        description="Render a scan's views for a REALY-style benchmark: one frontal and N random views (RGB PNG, "
                    "planar depth EXR, mask, OpenCV K/R/t camera JSON, light set-up) with Cycles on the CPU, "
                    "plus a cropped set. Run with `blender -b -P realy_build/render.py -- ARGS` or "
                    "`python -m realy_build.render ARGS` (bpy wheel).")
    ap.add_argument("--mesh", required=True, type=Path,
                    help="OBJ (with MTL + texture), PLY (vertex colours) or plain mesh")
    ap.add_argument("--config", default="realy", help="preset name in render_configs/ (realy, preview) or a TOML path")
    ap.add_argument("--out", required=True, type=Path, help="output folder (replaced as a whole when done)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random views and lights (default 0)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, TOML syntax, e.g. --set cycles.samples=16 (repeatable)")
    ap.add_argument("--subject", default=None, help="subject name for messages and the manifest (default: mesh stem)")
    ap.add_argument("--quiet", action="store_true", help="no per-view progress lines (warnings and errors only)")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="more detail (debug messages)")
    return ap


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    args = build_parser().parse_args(argv)
    with logging_as("realy-render", quiet=args.quiet, verbose=args.verbose):
        return _run(args)


def _run(args) -> int:
    try:
        cfg = load_config(args.config, args.overrides)
        manifest = render_subject(args.mesh, args.out, cfg, args.seed, subject=args.subject, quiet=args.quiet)
    except InputError as exc:
        print(f"realy-render: error: {exc.line()}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"realy-render: {len(manifest['views'])} views of {manifest['subject']} in {manifest['seconds']:.1f} s"
              f" -> {args.out}", file=sys.stderr)
    return 0
