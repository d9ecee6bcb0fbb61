"""One error type for bad input, so every stage reports problems the same way.

A :class:`InputError` renders as a single line naming the subject (when known), the file and
the problem, e.g. ``subject 7: data/7/nose.obj: face 12 references vertex 900 (file has 850)``.
Batch drivers catch it, record the subject as failed and go on with the others.
"""

from __future__ import annotations

from pathlib import Path


def printable(text) -> str:
    """``text`` with every unprintable character (newline, tab, other control characters, the
    undecodable bytes of a file name) written as its Python escape: one line, always UTF-8 encodable."""
    text = str(text)
    return text if text.isprintable() else "".join(c if c.isprintable() else _escape(c) for c in text)


def _escape(c: str) -> str:
    if 0xDC80 <= ord(c) <= 0xDCFF:  # a byte of a file name that is not UTF-8 (surrogateescape)
        return f"\\x{ord(c) - 0xDC00:02x}"
    return c.encode("unicode_escape").decode("ascii")


class SubjectError(Exception):
    """A problem with one subject, as one line: ``subject ID: FILE: problem`` (parts optional)."""

    def __init__(self, problem: str, path: str | Path | None = None, subject: str | None = None):
        self.problem = " ".join(str(problem).split())  # always one line
        self.path = None if path is None else str(path)
        self.subject = None if subject is None else str(subject)
        super().__init__(self.line())

    def __reduce__(self):  # rebuilt from its parts when it crosses a process boundary
        return (type(self), (self.problem, self.path, self.subject))

    def line(self) -> str:
        parts = []
        if self.subject is not None:
            parts.append(f"subject {self.subject}")
        if self.path is not None:
            parts.append(self.path)
        parts.append(self.problem)
        return printable(": ".join(parts))  # a name holding a newline cannot split the line


class InputError(SubjectError, ValueError):
    """Bad input data: a file that is missing, malformed or inconsistent."""

    def with_subject(self, subject: str) -> InputError:
        """The same error with the subject filled in (keeps an existing one)."""
        return InputError(self.problem, self.path, self.subject if self.subject is not None else subject)


class UsageError(InputError):
    """An argument that cannot be used (a flag's value, an output path, a missing input folder):
    the command stops before any work, with exit code 2."""
