"""Numeric warnings of a run, counted instead of printed.

A fit on real data meets NaN and overflow in trial steps of the solvers, which
are handled (the step is rejected, the model fails and the run goes on). Their
warnings (Python's ``RuntimeWarning`` and the like, and CasADi's
``CasADi - ... WARNING("... NaN detected ...")`` lines, which CasADi writes to
``sys.stderr``) say nothing the results do not, and on exit 2 they would bury
the one line that matters. :func:`captured` counts them; the command line
writes the counts into ``summary.json``.

Worker processes capture their own warnings when the driver's capture is
active (:func:`active`); their counts travel back with their results and are
added with :func:`merge`.
"""

from __future__ import annotations

import contextlib
import re
import sys
import warnings
from collections import Counter
from collections.abc import Iterator
from typing import Any, TextIO

__all__ = ["WarningCounts", "active", "captured", "current", "merge"]

_CASADI = "CasADi - "
# CasADi's warnings, e.g. 'CasADi - 2026-12-16 12:42:41 WARNING("s:nlp_grad_f failed: ...")'
_CASADI_WARNING = re.compile(r"CasADi - \S+ \S+ WARNING\(\"(?:[^:\"]*:)?\s*([^\"]*)")
_MAX_KINDS = 20  # distinct messages kept in the summary


class WarningCounts:
    """Counts of warnings by category and by (shortened) message."""

    def __init__(self) -> None:
        self.by_category: Counter[str] = Counter()
        self.by_message: Counter[str] = Counter()
        #: Messages of mmcsa_sym's own warnings (no compiler, a rebuilt cache entry), once
        #: each: not numeric noise, so the command line repeats them after a successful run.
        self.notices: list[str] = []

    @property
    def total(self) -> int:
        return sum(self.by_category.values())

    def add(self, category: str, message: str, n: int = 1) -> None:
        self.by_category[category] += n
        # Numbers differ from one occurrence to the next; the text does not.
        key = re.sub(r"[-+]?\d[\d.eE+-]*", "#", " ".join(message.split()))[:160]
        if key in self.by_message or len(self.by_message) < _MAX_KINDS:
            self.by_message[key] += n

    def update(self, other: WarningCounts) -> None:
        self.notices += [n for n in other.notices if n not in self.notices]
        for cat, n in other.by_category.items():
            self.by_category[cat] += n
        for msg, n in other.by_message.items():
            if msg in self.by_message or len(self.by_message) < _MAX_KINDS:
                self.by_message[msg] += n

    def summary(self) -> dict[str, Any]:
        """JSON-able: ``{"total", "by_category", "messages"}`` (most frequent first)."""
        return {
            "total": self.total,
            "by_category": dict(self.by_category.most_common()),
            "messages": dict(self.by_message.most_common()),
        }


class _StderrFilter:
    """A text stream that counts CasADi's warning lines and passes everything else on."""

    def __init__(self, target: TextIO, counts: WarningCounts) -> None:
        self._target = target
        self._counts = counts
        self._pending = ""

    def write(self, text: str) -> int:
        data, self._pending = self._pending + text, ""
        out = []
        while data:
            end = data.find("\n")
            line, data = (data, "") if end < 0 else (data[: end + 1], data[end + 1 :])
            may_be_casadi = line.startswith(_CASADI) or _CASADI.startswith(line)
            if may_be_casadi and end < 0:
                self._pending = line  # wait for the end of the line
            elif may_be_casadi and (match := _CASADI_WARNING.match(line)):
                self._counts.add("CasADi", match.group(1))
            else:
                out.append(line)
        if out:
            self._target.write("".join(out))
        return len(text)

    def close_pending(self) -> None:
        if self._pending:
            self._target.write(self._pending)
            self._pending = ""

    def flush(self) -> None:
        self._target.flush()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._target, name)


_ACTIVE: list[WarningCounts] = []


def active() -> bool:
    """Whether a :func:`captured` block is running in this process."""
    return bool(_ACTIVE)


def current() -> WarningCounts:
    """The innermost active capture (an empty one, not kept, when none is active)."""
    return _ACTIVE[-1] if _ACTIVE else WarningCounts()


def merge(counts: WarningCounts | None) -> None:
    """Add counts from elsewhere (a worker process) to the innermost active capture."""
    if counts is not None and _ACTIVE:
        _ACTIVE[-1].update(counts)


@contextlib.contextmanager
def captured() -> Iterator[WarningCounts]:
    """Count every warning (each occurrence) and CasADi warning line instead of printing it.

    Yields
    ------
    WarningCounts
        Filled while the block runs.
    """
    counts = WarningCounts()

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        counts.add(category.__name__, str(message))
        text = " ".join(str(message).split())
        if category.__module__.startswith("mmcsa_sym") and text not in counts.notices:
            counts.notices.append(text)

    stream = _StderrFilter(sys.stderr, counts)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        previous, sys.stderr = sys.stderr, stream
        _ACTIVE.append(counts)
        try:
            yield counts
        finally:
            _ACTIVE.pop()
            stream.close_pending()
            sys.stderr = previous
