"""The time-transfer error: how far a receiver's arrival times are off GNSS time after its PPS filter.

Each receiver maps its counter to GNSS time by the least-squares line (offset and rate) through its last
F = ``FIT_EDGES`` PPS edges (``onboard.receivers.TickClock``). An edge is off by its residual jitter ε_j
(after the receiver's qErr correction), independent between edges and receivers, σ_e each. An arrival at
GNSS time t, x₀ = t − n past the newest edge n, is then off by the fit's value there:

    e(t) = Σ_j w_j(t) ε_j,   w_j = 1/F + (x_j − x̄)(x₀ − x̄) / Σ(x_j − x̄)²,   x_j = j − n ∈ {1−F, …, 0},

so one arrival carries σ_e √(Σ w_j²) (0.65–0.78 σ_e for F = 8), and two arrivals less than F seconds apart
share most of their edges: their errors correlate. A stop's mean over P pulses a period T apart is off by
(1/P) Σ_i e(t_i), whose variance is σ_e² · v(P, T) with v = (1/P²) Σ_j (Σ_i w_j(t_i))², exactly. The
noise model takes, per receiver and stop, σ_e² · max over the arrivals' phase of v (the phase of the
pulses against the PPS is unknown at planning: the worst is an honest bound), and assumes two stops'
errors independent (their pulses are a transit apart; at ≥ F s a stop's fit shares no edge with the
next one's). The errors also vary within a stop and so add to the pulses' scatter (``scatter_factor``),
which the fusion takes out of the noise it estimates from that scatter. A DToA subtracts two receivers' errors: its variance carries 2 σ_e² v, the explorers of a
stop share the CR's σ_e² v. What this costs: σ_e = 1 ns is 0.30 m of range per edge, the designed DToA
σ of 0.54 m is 0.38 m per ToA.
"""

from __future__ import annotations

import functools
import math

import numpy as np

__all__ = [
    "C_M_S",
    "FIT_EDGES",
    "arrival_weights",
    "edge_var_m2",
    "scatter_factor",
    "stop_timing_var_m2",
    "timing_factor",
]

C_M_S = 299_792_458.0
FIT_EDGES = 8  # PPS edges in the receiver's fit (``TickClock``)
PHASES = 16  # arrival phases against the PPS the worst case is taken over


def arrival_weights(arrivals_s: np.ndarray, fit_edges: int = FIT_EDGES) -> tuple[np.ndarray, np.ndarray]:
    """(edges, W): the whole-second PPS edges the arrivals' fits use, and W (P, E) with
    e(t_i) = Σ_j W[i, j] ε(edges[j]) (module docstring)."""
    t = np.asarray(arrivals_s, dtype=np.float64)
    newest = np.floor(t).astype(np.int64)
    edges = np.arange(int(newest.min()) - fit_edges + 1, int(newest.max()) + 1)
    x = np.arange(1 - fit_edges, 1, dtype=np.float64)
    xm, sxx = x.mean(), float(np.sum((x - x.mean()) ** 2))
    W = np.zeros((t.size, edges.size))
    for i, (ti, n) in enumerate(zip(t, newest, strict=True)):
        w = 1.0 / fit_edges + (x - xm) * ((ti - n) - xm) / sxx
        j0 = int(n - edges[0]) - fit_edges + 1
        W[i, j0 : j0 + fit_edges] = w
    return edges, W


def _phases(pulses: int, period_s: float, fit_edges: int) -> list[np.ndarray]:
    """W for the stop's arrivals at each of ``PHASES`` phases against the PPS."""
    p = max(int(pulses), 1)
    return [arrival_weights(ph + period_s * np.arange(p), fit_edges)[1] for ph in np.arange(PHASES) / PHASES]


@functools.lru_cache(maxsize=1024)
def timing_factor(pulses: int, period_s: float, fit_edges: int = FIT_EDGES) -> float:
    """v(P, T): the variance of a stop's mean mapping error per σ_e², averaged over the arrivals' phase."""
    return float(np.mean([np.sum(W.mean(axis=0) ** 2) for W in _phases(pulses, period_s, fit_edges)]))


@functools.lru_cache(maxsize=1024)
def scatter_factor(pulses: int, period_s: float, fit_edges: int = FIT_EDGES) -> float:
    """What the mapping errors add to a stop's pulse scatter, per σ_e² and degree of freedom:
    E[Σ(e_i − ē)²] / ((P − 1) σ_e²) = tr((I − 11ᵀ/P) W Wᵀ) / (P − 1), averaged over the phase (0 for P = 1).
    The fusion takes it out of the noise its scatter shows, which the time transfer is not."""
    p = max(int(pulses), 1)
    if p < 2:
        return 0.0
    H = np.eye(p) - 1.0 / p
    return float(np.mean([np.trace(H @ W @ W.T) for W in _phases(p, period_s, fit_edges)])) / (p - 1)


def edge_var_m2(timing_sigma_ns: float) -> float:
    """σ_e² as a length²: one PPS edge's jitter."""
    return (C_M_S * timing_sigma_ns * 1e-9) ** 2


def stop_timing_var_m2(pulses: int, period_s: float, timing_sigma_ns: float) -> float:
    """One receiver's share of a stop's averaged ToA variance from its time transfer, in m²."""
    if not timing_sigma_ns:
        return 0.0
    return edge_var_m2(timing_sigma_ns) * timing_factor(pulses, period_s)


def one_arrival_sigma(fit_edges: int = FIT_EDGES) -> float:
    """σ of one arrival's mapping error per σ_e, the worst over the phase (√(Σ w²) just before an edge)."""
    x = np.arange(1 - fit_edges, 1, dtype=np.float64)
    w = 1.0 / fit_edges + (x - x.mean()) * (1.0 - x.mean()) / float(np.sum((x - x.mean()) ** 2))
    return math.sqrt(float(np.sum(w**2)))
