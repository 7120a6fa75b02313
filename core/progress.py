"""Progress reports from long computations, and a runner for them.

A long computation is a generator that yields :class:`Progress` and returns its result. The GUI iterates it in a
worker thread (progress bar, live preview, Cancel = stop iterating); scripts and tests call :func:`run`.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")


@dataclass(frozen=True)
class Progress:
    """fraction in [0, 1]; message for a status bar; preview: optional (n, 3) vertices for a live view."""

    fraction: float
    message: str = ""
    preview: np.ndarray | None = None


Job = Generator[Progress, None, T]


def run(job: Job[T], on_progress: Callable[[Progress], Any] | None = None) -> T:
    """Run a generator-style computation to the end and return its result."""
    while True:
        try:
            report = next(job)
        except StopIteration as stop:
            return stop.value
        if on_progress is not None:
            on_progress(report)


def scaled(job: Job[T], start: float, stop: float, prefix: str = "", preview=None) -> Job[T]:
    """Run a sub-job inside a larger one: its fractions mapped into [start, stop], its messages after `prefix`, its
    previews kept (or replaced by `preview` when given); returns the sub-job's result (``yield from scaled(...)``)."""
    try:
        report = next(job)
        while True:
            yield Progress(start + (stop - start) * report.fraction, prefix + report.message,
                           report.preview if preview is None else preview)
            report = next(job)
    except StopIteration as finished:
        return finished.value


class TextProgress:
    """A :func:`run` progress callback for command-line tools: reports on `stream` (default: stderr), never stdout.

    On a terminal: one line rewritten in place (carriage return), cleared by :meth:`close`. Otherwise (a pipe, a
    log file) nothing, so that a failing command's stderr is its one error line, unless `lines` (default: the
    environment variable ``OMOTE_PROGRESS=lines``): then a plain line when the stage changes (the message up to its
    first ":") or every `interval` seconds, none in the first `delay` seconds.
    """

    def __init__(self, stream=None, interval: float = 2.0, delay: float = 1.0, width: int = 70,
                 lines: bool | None = None) -> None:
        import os
        import sys
        import time

        self.stream = stream if stream is not None else sys.stderr
        self.interval, self.delay, self.width = interval, delay, width
        self._clock = time.monotonic
        self._start = self._clock()
        self._last_time, self._last_stage = None, None
        isatty = getattr(self.stream, "isatty", None)
        self.terminal = bool(isatty and isatty())
        self.lines = os.environ.get("OMOTE_PROGRESS") == "lines" if lines is None else lines

    def __call__(self, report: Progress) -> None:
        text = f"{report.fraction * 100:5.1f}%  {report.message}"
        if self.terminal:
            print("\r" + text[:self.width].ljust(self.width), end="", file=self.stream, flush=True)
            return
        now = self._clock()
        if not self.lines or now - self._start < self.delay:
            return
        stage = report.message.split(":", 1)[0]
        if stage != self._last_stage or self._last_time is None or now - self._last_time >= self.interval:
            print(text, file=self.stream, flush=True)
            self._last_time, self._last_stage = now, stage

    def close(self) -> None:
        if self.terminal:
            print("\r" + " " * self.width + "\r", end="", file=self.stream, flush=True)


def run_with_text_progress(job: Job[T], stream=None) -> T:
    """Run `job` to the end reporting its progress as text on `stream` (default stderr; :class:`TextProgress`)."""
    progress = TextProgress(stream)
    try:
        return run(job, progress)
    finally:
        progress.close()
