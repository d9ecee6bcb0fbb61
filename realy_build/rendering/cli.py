"""``realy-render``: the render stage's command line (also
``blender -b -P realy_build/render.py -- ARGS`` and ``python -m realy_build.render ARGS``).

Every argument, the config, the mesh with its material files and the output folder are checked
before any Blender work (:func:`~realy_build.rendering.plan.prepare_render`); a problem is one
line and exit code 2. The command runs behind :func:`~realy_build.core.console.run_command`:
SIGTERM / SIGHUP remove the staging folder and exit 143 / 129, Ctrl-C 130, an unexpected failure
is one line with the path of a log file (exit 1). While Cycles renders, the main thread is in C
and no Python signal handler can run until the render returns (minutes at high sample counts):
a watcher thread (:func:`exit_promptly_during_render`) then removes the staging folder and ends
the process itself, within a fraction of a second.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path

from ..core.console import Parser, logging_as, run_command
from ..core.fileio import remove_now
from ..core.guard import number_type
from ..render_config import load_config
from .plan import MAX_SEED
from .scene import IN_CYCLES, PENDING_SIGNALS
from .views import ACTIVE_STAGING, render_subject

log = logging.getLogger(__name__)

PROG = "realy-render"
_EXIT_CODES = {signal.SIGTERM: 143, signal.SIGINT: 130, getattr(signal, "SIGHUP", signal.SIGTERM): 129}


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(
        prog=PROG,
        description="Render a scan's views for a REALY-style benchmark: one frontal and N random views (RGB PNG, "
                    "planar depth EXR, mask, OpenCV K/R/t camera JSON, light set-up) with Cycles on the CPU, "
                    "plus a cropped set. Run with `blender -b -P realy_build/render.py -- ARGS` or "
                    "`python -m realy_build.render ARGS` (bpy wheel). Exit codes: 0 done, 2 an argument or "
                    "input that cannot be used (nothing written), 1 an unexpected failure (the message names "
                    "a log file), 130 Ctrl-C, 143 SIGTERM.")
    ap.add_argument("--mesh", required=True, type=Path,
                    help="OBJ (with MTL + texture), PLY (vertex colours) or plain mesh")
    ap.add_argument("--config", default="realy", help="preset name in render_configs/ (realy, preview) or a TOML path")
    ap.add_argument("--out", required=True, type=Path,
                    help="output folder: new, empty, or an earlier output of realy-render (replaced as a whole "
                         "when done); never one that holds the inputs")
    ap.add_argument("--seed", type=number_type(integer=True, minimum=0, maximum=MAX_SEED), default=0,
                    help="seed of the random views and lights, a whole number >= 0 (default 0)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, TOML syntax, e.g. --set cycles.samples=16 (repeatable)")
    ap.add_argument("--subject", default=None,
                    help="subject id for messages and the manifest, a plain name (default: the mesh file's name)")
    ap.add_argument("--quiet", action="store_true", help="no per-view progress lines (warnings and errors only)")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="more detail (debug messages)")
    return ap


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # a usage error (one line, already printed) or --help
        return exc.code if isinstance(exc.code, int) else 2
    with logging_as(PROG, quiet=args.quiet, verbose=args.verbose), exit_promptly_during_render(PROG):
        return run_command(PROG, lambda: _run(args))


def _run(args) -> int:
    cfg = load_config(args.config, args.overrides)
    manifest = render_subject(args.mesh, args.out, cfg, args.seed, subject=args.subject, quiet=args.quiet)
    if not args.quiet:
        print(f"{PROG}: {len(manifest['views'])} views of {manifest['subject']} in {manifest['seconds']:.1f} s"
              f" -> {args.out}", file=sys.stderr)
    return 0


@contextlib.contextmanager
def exit_promptly_during_render(prog: str):
    """End the process at once on SIGTERM, SIGHUP or SIGINT that arrives while Cycles renders.

    Python runs signal handlers in the main thread between bytecodes; inside
    ``bpy.ops.render.render`` it gets no chance until the render returns, and then the exception
    is raised inside Cycles' own Python render callback, where Blender prints and swallows it (the
    command would go on and exit 0). A thread woken by the signal (``signal.set_wakeup_fd``)
    records it (:data:`~.scene.PENDING_SIGNALS`, raised again by ``cycles_render``) and watches
    :data:`~.scene.IN_CYCLES`: while the main thread is inside Cycles, it removes the staging
    folders of the renders in progress (:data:`~.views.ACTIVE_STAGING`), says so in one line and
    exits with 128 + the signal number. Otherwise the Python handler
    (:func:`~realy_build.core.console.run_command`'s) unwinds as usual.
    In the ``blender`` binary, Ctrl-C is Blender's own (it lets the render finish, then skips
    writing the image): Python's is installed instead, for the same behaviour as the bpy wheel.
    Only in the main thread; elsewhere (or when the wakeup fd is taken) this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    rsock, wsock = socket.socketpair()
    wsock.setblocking(False)
    try:
        previous = signal.set_wakeup_fd(wsock.fileno(), warn_on_full_buffer=False)
    except (ValueError, OSError):
        rsock.close()
        wsock.close()
        yield
        return
    if signal.getsignal(signal.SIGINT) is None:  # a handler from outside Python: Blender's, which lets the render
        signal.signal(signal.SIGINT, signal.default_int_handler)  # finish, then skips writing its image
    done = threading.Event()

    def act(signum: int) -> None:
        PENDING_SIGNALS.append(signum)  # raised again by cycles_render if Blender swallows the handler's
        while not done.is_set():
            if IN_CYCLES.is_set():
                for folder in list(ACTIVE_STAGING):  # Blender may be writing a view into it right now
                    remove_now(folder)
                with contextlib.suppress(Exception):
                    sys.stderr.write(f"{prog}: stopped by signal {signum} during a render; nothing half-written "
                                     "was kept\n")
                    sys.stderr.flush()
                os._exit(_EXIT_CODES.get(signum, 128 + signum))
            time.sleep(0.02)

    def watch() -> None:
        while not done.is_set():
            try:
                data = rsock.recv(64)
            except OSError:
                return
            if not data or done.is_set():
                return
            for signum in data:
                if signum in _EXIT_CODES:
                    act(signum)  # until the process ends: at once if it is (or gets) inside Cycles
                    return

    thread = threading.Thread(target=watch, name="realy-render-signals", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        PENDING_SIGNALS.clear()
        signal.set_wakeup_fd(previous)
        with contextlib.suppress(OSError):
            wsock.send(b"\0")  # wake the thread so that it sees `done`
        thread.join(timeout=1.0)
        rsock.close()
        wsock.close()
