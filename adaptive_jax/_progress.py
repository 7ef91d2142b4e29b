"""A small stderr progress line (runs done, rate, ETA) for long jobs."""

from __future__ import annotations

import sys
import time


class Progress:
    """Call with (done, total); prints only once the job has run for `after_s` seconds."""

    def __init__(
        self, label: str = "runs", *, quiet: bool = False, after_s: float = 2.0, stream=None
    ):
        self.label = label
        self.quiet = quiet
        self.after_s = after_s
        self.stream = stream if stream is not None else sys.stderr
        self.start = time.perf_counter()
        self.shown = False

    def __call__(self, done: int, total: int) -> None:
        if self.quiet:
            return
        elapsed = time.perf_counter() - self.start
        if elapsed < self.after_s and done < total:
            return
        if not self.shown and done >= total and elapsed < self.after_s:
            return
        rate = done / elapsed if elapsed > 0 else float("inf")
        eta = (total - done) / rate if rate > 0 else float("inf")
        end = "\n" if done >= total else ""
        self.stream.write(
            f"\r{self.label} {done}/{total}  {rate:.2f}/s  elapsed {elapsed:.0f} s  ETA {eta:.0f} s"
            + end
        )
        self.stream.flush()
        self.shown = True
