"""Progress of a stage step: a tqdm bar on a terminal, a line now and then in a log."""
from __future__ import annotations

import contextlib
import sys
import time

# seconds between progress lines in a log that is not a terminal (a bar writes one per update there)
LOG_EVERY = 60


class _Lines:
    """Progress as a line now and then and one at the end, for a log that is not a terminal."""

    def __init__(self, total: int, desc: str, quiet: bool = False):
        self.total, self.desc, self.quiet, self.n = total, desc, quiet, 0
        self.t0 = self.last = time.monotonic()

    def update(self, n: int = 1) -> None:
        self.n += n
        if time.monotonic() - self.last >= LOG_EVERY:
            self.last = time.monotonic()
            self.line()

    def line(self) -> None:
        if not self.quiet:
            print(f"{self.desc}: {self.n}/{self.total} task(s) done, {time.monotonic() - self.t0:.0f} s",
                  file=sys.stderr, flush=True)


@contextlib.contextmanager
def steps(total: int, desc: str, progress: bool = True):
    """Progress over ``total`` tasks (``.update(n)``): a tqdm bar on a terminal, else a line
    every ``LOG_EVERY`` seconds and one when the step ends; nothing if not ``progress``."""
    if progress and sys.stderr.isatty():
        from tqdm import tqdm
        with tqdm(total=total, desc=desc, unit="task") as bar:
            yield bar
        return
    lines = _Lines(total, desc, quiet=not progress)
    yield lines
    lines.line()
