"""The sweep's text progress bar (stderr); it decides nothing that a store holds."""

from __future__ import annotations

import sys
import time

from rcm_jax.apps.progress import drew


class Progress:
    """`sweep [#####.....] 3/8 chunks  768/2048 members  1.2e+06 env-steps/s  ETA 32 s`.

    `draw(within)` redraws (at most twice a second) with `within` in [0, 1] of the current
    chunk done; `chunk_done(wall, first_of_call)` counts a finished chunk. The rate and ETA
    leave out the first chunk of a call, which pays for the compilation."""

    def __init__(self, name, n_chunks, done, chunk, n_steps, stream=None, width=30):
        self.name, self.n_chunks, self.chunk, self.n_steps = name, n_chunks, chunk, n_steps
        self.done0 = self.done = done
        self.stream = stream or sys.stderr
        self.width = width
        self.t0 = time.perf_counter()
        self.run_s = 0.0  # wall time of chunks after the first of this call (compile apart)
        self.timed_chunks = 0
        self.last_rate = float("nan")
        self._last = 0.0

    def draw(self, within: float = 0.0, force: bool = False):
        now = time.perf_counter()
        if not force and now - self._last < 0.5:
            return  # at most two redraws a second
        self._last = now
        frac = (self.done + within) / self.n_chunks
        n = int(round(self.width * frac))
        rate = (
            self.timed_chunks * self.chunk * self.n_steps / self.run_s
            if self.run_s
            else self.last_rate
        )
        left = self.n_chunks - self.done - within
        per = self.run_s / self.timed_chunks if self.timed_chunks else float("nan")
        eta = left * per
        members = min(self.done * self.chunk, self.n_chunks * self.chunk)
        drew(
            self.stream,
            f"\r{self.name} [{'#' * n}{'.' * (self.width - n)}] {self.done}/{self.n_chunks} chunks"
            f"  {members} members  {rate:.3g} env-steps/s  ETA {eta:.0f} s   ",
        )

    def chunk_done(self, wall: float, first_of_call: bool):
        self.done += 1
        if first_of_call:
            self.last_rate = self.chunk * self.n_steps / wall
        else:
            self.run_s += wall
            self.timed_chunks += 1
        self.draw(force=True)
        if self.done == self.n_chunks:
            drew(self.stream, "\n")

    @property
    def env_steps_per_s(self) -> float | None:
        """Member-steps per second of the timed chunks (None before the second chunk)."""
        if not self.timed_chunks:
            return None
        return self.timed_chunks * self.chunk * self.n_steps / self.run_s
