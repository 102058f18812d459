"""A simulated UWB receiver on a serial port: the lines a DW1000-class receiver with a timing GNSS module
prints (``SYNC``/``RX``, ``docs/onboard.md``), from a known truth, so the onboard filter
(``onboard.receivers.TickClock``) can be judged against it.

The counter runs off a crystal ``ppm`` fast, its frequency drifting by ``drift_ppm_s`` a second (a TCXO
warming), wrapping at 40 bits. Each GNSS second s the timing module's PPS edge comes at s + q + j: q the
quantisation of its own clock (uniform in ±``qerr_ns``, which it reports on the SYNC line, as u-blox
TIM-TP does) and j its residual jitter (Gaussian, ``jitter_ns``): after the qErr correction an edge is
off by j alone, the σ_e of ``science.timing``. Everything is drawn from one seeded generator.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from aoa_rescue.onboard.receivers import DW1000_BITS, DW1000_TICK_PS

__all__ = ["PpsTruth", "serial_lines"]


@dataclass(frozen=True)
class PpsTruth:
    """The receiver's clock and its timing module (module docstring)."""

    jitter_ns: float = 5.0
    qerr_ns: float = 10.4  # half the period of a 48 MHz clock
    ppm: float = 20.0
    drift_ppm_s: float = 0.0002
    start_ticks: int = 123_456_789
    base_unix_s: int = 1_800_000_000

    def ticks_at(self, t_s: float) -> int:
        """The raw counter at GNSS time ``base_unix_s + t_s``."""
        nominal = 1e12 / DW1000_TICK_PS
        elapsed = t_s * (1.0 + self.ppm * 1e-6) + 0.5 * self.drift_ppm_s * 1e-6 * t_s * t_s
        return (self.start_ticks + round(nominal * elapsed)) % (1 << DW1000_BITS)


def serial_lines(truth: PpsTruth, arrivals_s: np.ndarray, seed: int) -> Iterator[tuple[str, float | None]]:
    """The receiver's lines in time order, each with the true arrival time (s after the base) for an
    ``RX`` line (None for ``SYNC``): a PPS edge every GNSS second from 1 up to the last arrival, and
    pulse i arriving at ``arrivals_s[i]`` (increasing, > 1)."""
    rng = np.random.default_rng(seed)
    arrivals = np.asarray(arrivals_s, dtype=np.float64)
    i = 0
    for s in range(1, int(arrivals[-1]) + 1):
        q = float(rng.uniform(-truth.qerr_ns, truth.qerr_ns)) * 1e-9
        edge = s + q + float(rng.normal(0.0, truth.jitter_ns)) * 1e-9
        yield f"SYNC {truth.ticks_at(edge)} {truth.base_unix_s + s} {round(q * 1e12)}", None
        while i < arrivals.size and arrivals[i] < s + 1:
            yield f"RX {i} {truth.ticks_at(float(arrivals[i]))}", float(arrivals[i])
            i += 1
