"""How the command-line tools show what the library logs.

Library modules never print: they log to loggers under ``realy_build`` and ``realy_eval``. Each
command calls :func:`configure_logging` once; messages then reach standard error as
``PROG: message`` (progress), ``PROG: warning: message`` and ``PROG: error: message``. The default
shows progress and warnings, ``--quiet`` only warnings and errors, ``-v`` adds debug detail.

Standard library only: this module is imported inside Blender's own Python.
"""

from __future__ import annotations

import contextlib
import logging
import sys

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
