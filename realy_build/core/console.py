"""How the command-line tools show what the library logs.

Library modules never print: they log to loggers under ``realy_build`` and ``realy_eval``. Each
command calls :func:`configure_logging` once; messages then reach standard error as
``PROG: message`` (progress), ``PROG: warning: message`` and ``PROG: error: message``. The default
shows progress and warnings, ``--quiet`` only warnings and errors, ``-v`` adds debug detail.

Standard library only: this module is imported inside Blender's own Python.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import time
from pathlib import Path

_LOGGERS = ("realy_build", "realy_eval")


class _Formatter(logging.Formatter):
    def __init__(self, prog: str):
        super().__init__()
        self.prog = prog

    def format(self, record: logging.LogRecord) -> str:
        level = "" if record.levelno == logging.INFO else f"{record.levelname.lower()}: "
        return f"{self.prog}: {level}{record.getMessage()}"


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time (tests and callers may redirect it)."""

    @property
    def stream(self):  # noqa: D401 - a property of StreamHandler
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:
        pass


_HANDLER = _StderrHandler()


def configure_logging(prog: str, quiet: bool = False, verbose: int = 0) -> None:
    """Show the suite's log records on standard error under ``prog`` (idempotent)."""
    level = logging.WARNING if quiet else (logging.DEBUG if verbose else logging.INFO)
    _HANDLER.setFormatter(_Formatter(prog))
    for name in _LOGGERS:
        logger = logging.getLogger(name)
        logger.setLevel(level)
        if _HANDLER not in logger.handlers:
            logger.addHandler(_HANDLER)
        logger.propagate = False


@contextlib.contextmanager
def logging_as(prog: str, quiet: bool = False, verbose: int = 0):
    """:func:`configure_logging` for the block, then what was configured before: a command run
    in-process by another one (the demo runs ``realy-render``) keeps the caller's prefix after it."""
    before = _HANDLER.formatter, {n: logging.getLogger(n).level for n in _LOGGERS}
    configure_logging(prog, quiet, verbose)
    try:
        yield
    finally:
        _HANDLER.setFormatter(before[0])
        for name, level in before[1].items():
            logging.getLogger(name).setLevel(level)


# ------------------------------------------------------------------ the commands' last line of defence

class Terminated(BaseException):
    """SIGTERM (or SIGHUP) arrived: unwinding runs every ``finally`` (staging folders are removed),
    then the command exits with 128 + the signal number (143 for SIGTERM)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


#: the signals that stop a command
STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGHUP", "SIGINT") if hasattr(signal, name))

_STOPPED: list[int] = []  # the stop signals received since handle_termination


def _raise_stop(signum: int):
    if signum == getattr(signal, "SIGINT", None):
        raise KeyboardInterrupt
    raise Terminated(signum)


def _stop_here(signum, frame):  # noqa: ARG001 - a signal handler's signature
    _STOPPED.append(signum)
    _raise_stop(signum)


def handle_termination() -> dict:
    """SIGTERM, SIGHUP (:class:`Terminated`) and SIGINT (``KeyboardInterrupt``) raise in this
    (main) thread, and are remembered: a library that catches ``BaseException`` (trimesh does, in
    places) cannot swallow the stop; :func:`check_stop` raises it again. Returns the handlers they
    had, for :func:`restore_handlers` (a command run in-process keeps its caller's)."""
    import threading

    _STOPPED.clear()
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {sig: signal.signal(sig, _stop_here) for sig in STOP_SIGNALS}


def check_stop() -> None:
    """Raise the stop a signal asked for, if one came (and was swallowed on the way): call between
    subjects and before outputs are moved into place."""
    if _STOPPED:
        _raise_stop(_STOPPED[0])


@contextlib.contextmanager
def signals_held():
    """Hold SIGTERM, SIGHUP and SIGINT until the block ends (then they are delivered). Around the
    few renames that put finished outputs in place, so they are never cut in two, and around the
    forking of pool workers: a handler that raises inside ``os.fork``'s callbacks is lost with a
    traceback, or leaves the pool half made. Workers inherit the held signals;
    :func:`die_with_parent` takes them back."""
    import threading

    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)


def stop_pool(pool, timeout: float = 5.0) -> None:
    """End a ``ProcessPoolExecutor`` now: queued work is cancelled, running workers get SIGTERM
    (SIGKILL when they are still there after ``timeout`` seconds), and they are waited for, so that
    nothing they would write can land after the caller cleaned up."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    manager = getattr(pool, "_executor_manager_thread", None)
    results = getattr(pool, "_result_queue", None)  # shutdown() forgets it
    for proc in procs:
        with contextlib.suppress(Exception):
            proc.terminate()
    pool.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + timeout
    for proc in procs:
        with contextlib.suppress(Exception):
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)
    # A worker killed while sending a result leaves half a message in the result pipe, and the pool's
    # thread waits for the rest forever (then so does the interpreter's exit). This process never
    # writes there: with its copy of the writing end closed, no writer is left, the thread reads the
    # end of the pipe, takes the pool as broken and ends.
    if results is not None:
        with contextlib.suppress(Exception):
            results._writer.close()
    if manager is not None:
        manager.join(timeout)


def restore_handlers(before: dict) -> None:
    """Put back the signal handlers :func:`handle_termination` returned."""
    for sig, handler in before.items():
        if handler is not None:
            signal.signal(sig, handler)


def die_with_parent(parent_pid: int | None = None) -> None:
    """For a worker process: default signal handling, and exit when the parent process dies, also
    when it was killed with SIGKILL (Linux: the kernel sends SIGTERM, ``PR_SET_PDEATHSIG``; elsewhere
    a thread notices the new parent within a second)."""
    import threading

    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent decides
    parent = parent_pid if parent_pid is not None else os.getppid()
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the line above
        os._exit(143)

    def watch():
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(143)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()
    if hasattr(signal, "pthread_sigmask"):  # held by the parent while forking (signals_held)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


_CONTEXT: list[tuple[str | None, str | None]] = []


@contextlib.contextmanager
def working_on(subject=None, path=None):
    """Say which subject and file the block works on, for the one-line message of an unexpected
    error (see :func:`run_command`)."""
    _CONTEXT.append((None if subject is None else str(subject), None if path is None else str(path)))
    try:
        yield
    except BaseException as exc:
        if getattr(exc, "realy_context", None) is None:
            with contextlib.suppress(AttributeError, TypeError):
                exc.realy_context = _context_text()  # where it happened, for run_command's line
        raise
    finally:
        _CONTEXT.pop()


def _context_text() -> str:
    subject = next((s for s, _ in reversed(_CONTEXT) if s is not None), None)
    path = next((p for _, p in reversed(_CONTEXT) if p is not None), None)
    parts = ([f"subject {subject}"] if subject else []) + ([path] if path else [])
    return ": ".join(parts) + (": " if parts else "")


def log_dir() -> Path:
    """Where commands write the traceback of an unexpected error: ``$REALY_LOG_DIR``, else
    ``logs/`` in the suite's cache (``$REALY_CACHE`` or ``~/.cache/realy-suite``), else the
    temporary folder."""
    env = os.environ.get("REALY_LOG_DIR")
    if env:
        return Path(env)
    cache = os.environ.get("REALY_CACHE")
    return (Path(cache) if cache else Path.home() / ".cache" / "realy-suite") / "logs"


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error: ``PROG: error: MESSAGE (see PROG --help)``, exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def _say(line: str) -> None:
    """One line on standard error (the commands' messages to the user)."""
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


def write_crash_log(prog: str, exc: BaseException) -> Path | None:
    """Write ``exc``'s traceback (with the command line and context) to a new file in
    :func:`log_dir` (or the temporary folder); returns its path, or None when none can be written."""
    import tempfile
    import traceback

    stamp = time.strftime("%Y%m%d-%H%M%S")
    where = getattr(exc, "realy_context", None) or _context_text() or "-"
    text = (f"{prog} {' '.join(sys.argv[1:])}\n{time.strftime('%Y-%m-%d %H:%M:%S')} pid {os.getpid()}\n"
            f"context: {where}\n\n" + "".join(traceback.format_exception(exc)))
    for folder in (log_dir(), Path(tempfile.gettempdir())):
        try:
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / f"{prog.replace(' ', '-')}-{stamp}-{os.getpid()}.log"
            path.write_text(text, encoding="utf-8")
            return path
        except OSError:
            continue
    return None


def run_command(prog: str, body, input_error_code: int = 2) -> int:
    """Run a command's ``body() -> exit code`` behind the last line of defence: a
    :class:`~realy_build.core.errors.UsageError` is one line and exit 2; an ``InputError`` one line
    and ``input_error_code``; SIGTERM/SIGHUP unwind (outputs staged so far are removed) and exit
    128 + signal; Ctrl-C exits 130; any other exception becomes one line naming the subject and file
    being worked on and the log file that holds the traceback, exit 1. No traceback reaches the user."""
    from .errors import InputError, UsageError

    handlers = handle_termination()
    try:
        return int(body())
    except UsageError as exc:
        _say(f"{prog}: error: {exc.line()}")
        return 2
    except InputError as exc:
        _say(f"{prog}: error: {exc.line()}")
        return input_error_code
    except Terminated as exc:
        _say(f"{prog}: stopped by signal {exc.signum}; nothing half-written was kept")
        return 128 + exc.signum
    except KeyboardInterrupt:
        _say(f"{prog}: interrupted; nothing half-written was kept")
        return 130
    except SystemExit:
        raise
    except BrokenPipeError:
        return 1
    except Exception as exc:  # the last line of defence
        where = getattr(exc, "realy_context", None) or _context_text()
        log = write_crash_log(prog, exc)
        what = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
        _say(f"{prog}: error: {where}unexpected failure ({what})"
              + (f"; the traceback is in {log}" if log else ""))
        return 1
    finally:
        _CONTEXT.clear()
        restore_handlers(handlers)
