"""Progress of long work as concise lines on stderr: stages, counts, solver iterations.

A `Progress` is passed down explicitly (no global switch): studies and CLI
commands build one from their ``--quiet`` / ``--progress`` options with
`Progress.from_flags`, library functions take ``progress=None`` and use the
silent `Progress.off()` then. By default lines are written only when the
stream is a terminal, so logs, pipes and tests stay clean unless asked.

Lines look like ``tune_pd: stage 2/4: width factor 0.1 ... done (31 iterations, 1.2 s)``
and ``robustness: Monte Carlo nominal: 1200/4000 draws (30 %), 2.4 s``; counts
are throttled to about two lines per second, and the last count is always
written.
"""

from __future__ import annotations

import functools
import sys
import time
from typing import TextIO

__all__ = ["Progress"]

_MIN_INTERVAL_S = 0.5  # between two count lines of one task


class Progress:
    """Writes progress lines for one study or command.

    Parameters
    ----------
    label : prefix of every line (e.g. the study name)
    enabled : write lines; None: only when ``stream`` is a terminal
    stream : where to write (default ``sys.stderr`` at call time)
    """

    def __init__(self, label: str, enabled: bool | None = None, stream: TextIO | None = None):
        self.label = label
        self._stream = stream
        if enabled is None:
            isatty = getattr(self.stream, "isatty", None)
            enabled = bool(isatty and isatty())
        self.enabled = bool(enabled)
        self._last_count = -float("inf")

    @property
    def stream(self) -> TextIO:
        return self._stream if self._stream is not None else sys.stderr

    @classmethod
    def off(cls) -> Progress:
        """A progress that writes nothing."""
        return cls("", enabled=False)

    @classmethod
    def from_flags(cls, label: str, quiet: bool = False, force: bool = False) -> Progress:
        """From CLI flags: ``--quiet`` silences, ``--progress`` writes even to a non-terminal."""
        return cls(label, enabled=False if quiet else (True if force else None))

    def child(self, label: str) -> Progress:
        """The same switch and stream under another prefix (e.g. ``tune_pd/deployable``)."""
        name = f"{self.label}/{label}" if self.label else label
        return Progress(name, self.enabled, self._stream)

    def say(self, text: str) -> None:
        """One line ``<label>: <text>``."""
        if self.enabled:
            prefix = f"{self.label}: " if self.label else ""
            print(f"{prefix}{text}", file=self.stream, flush=True)

    def count(self, done: int, total: int, what: str, started: float | None = None) -> None:
        """``what: done/total (pct), elapsed``; throttled, the last count always written."""
        if not self.enabled:
            return
        now = time.perf_counter()
        if done < total and now - self._last_count < _MIN_INTERVAL_S:
            return
        self._last_count = now
        pct = 100.0 * done / total if total else 100.0
        elapsed = "" if started is None else f", {now - started:.1f} s"
        self.say(f"{what}: {done}/{total} ({pct:.0f} %){elapsed}")

    def ipopt_callback(self, name: str, nx: int, ng: int, n_p: int = 0, every: int = 10):
        """A CasADi ``iteration_callback`` for IPOPT that reports every ``every`` iterations.

        ``nx``, ``ng``, ``n_p``: sizes of the NLP's x, g and p. Returns None when
        disabled, so the solver runs without a callback (no cost).
        """
        if not self.enabled:
            return None
        return _ipopt_progress_class()(name, (nx, ng, n_p), self, every)


@functools.cache
def _ipopt_progress_class():
    # built on first use: importing this module must not import CasADi
    import casadi as ca

    class IpoptProgress(ca.Callback):
        """Receives IPOPT's iterates (nlpsol's outputs); reports the objective."""

        def __init__(self, name: str, sizes: tuple, progress: Progress, every: int):
            ca.Callback.__init__(self)
            self.nx, self.ng, self.n_p = sizes
            self.progress, self.every, self.name = progress, every, name
            self.iteration = 0
            self.started = time.perf_counter()
            self.construct("ipopt_progress", {})  # the label may hold any text

        def get_n_in(self):
            return ca.nlpsol_n_out()

        def get_n_out(self):
            return 1

        def get_name_in(self, i):
            return ca.nlpsol_out(i)

        def get_name_out(self, i):
            return "ret"

        def get_sparsity_in(self, i):
            n = ca.nlpsol_out(i)
            if n == "f":
                return ca.Sparsity.scalar()
            if n in ("x", "lam_x"):
                return ca.Sparsity.dense(self.nx)
            if n in ("g", "lam_g"):
                return ca.Sparsity.dense(self.ng)
            return ca.Sparsity.dense(self.n_p)  # p, lam_p

        def eval(self, arg):
            self.iteration += 1
            if self.iteration % self.every == 0:
                elapsed = time.perf_counter() - self.started
                self.progress.say(
                    f"{self.name}: IPOPT iteration {self.iteration}, objective "
                    f"{float(arg[1]):.6g}, {elapsed:.1f} s"
                )
            return [0]

    return IpoptProgress
