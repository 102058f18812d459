"""Adaptive operation of one team: stop when the target is met, and re-plan the next stops toward the
estimate. Pure numpy, batched over N independent operations (the study runs thousands at once).

Model (plane wave, the team's frame, the CR at the origin). At stop k each explorer m at p_km hears P
pulses; each pulse's DToA is p_km·u(φ) + e_C − e_m, with e ~ N(0, σ²/2) per robot (σ the one-pulse DToA
error, the CR's error shared by every explorer at that pulse). Per stop the ground keeps the mean DToAs
d̄_k and the within-stop sum of squares, so it can estimate σ itself: σ̂² = SS / (K·M·(P−1)), which does
not depend on φ. With C₀ the (M, M) shape of one stop's covariance (2 on the diagonal, 1 off it, times
σ²/(2P)), the information is S = Σ p_kᵀ C₀⁻¹ p_k and b = Σ p_kᵀ C₀⁻¹ d̄_k (in units of 1/σ²); the exact
global ML φ̂ maximises bᵀu − ½uᵀSu (``estimators.circle_lsq``), and σ̂_φ = σ̂ / √(u⊥ᵀ S u⊥).

Termination: after stop k ≥ ``initial`` the team stops when the half-width of its 95 % interval,
t₀.₉₇₅(ν)·σ̂_φ with ν = K·M·(P−1) degrees of freedom, is at most 1.96 × target (the target σ with the
noise known), the mirror solution is resolved, and σ̂ rests on at least ``NU_MIN`` degrees of freedom.
Deciding from the data biases the interval (optional stopping): the rule stops when σ̂ happens to be
small. The t quantile (instead of 1.96 with σ̂ plugged in) and ``NU_MIN`` are what bring the final
interval's coverage back into its binomial band; a TRF team stopping after one stop (ν = 8) covered
only 92.9 % without ``NU_MIN`` (measured by ``aoa-rescue study adaptive``, ``docs/adaptive.md``).

Re-planning (``lag`` = 1, the operation's rule: the stop being flown stays as planned, so stop k rests on
the estimate after stop k − 2): every explorer's next stop stays on the static design's radial schedule (radius L0 + k·d,
so legs and the geofence are as planned) but its angle is chosen, among ``ANGLES`` directions, to
maximise the expected information per second of flight: E[u⊥ᵀ A u⊥] / (leg + hover), the expectation over
φ ~ N(φ̂, σ̂_φ²) in closed form (E[u⊥u⊥ᵀ] = ½I + ½e^{−2σ²}R(2φ̂)), A the stop's information. While the
estimate is ambiguous, the static design's next stops are flown instead. Explorers of one team keep at
least ``MIN_SEPARATION_RAD`` between their angles.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from aoa_rescue.science.prediction import std_at_bearing_deg

__all__ = [
    "ANGLES",
    "AdaptiveConfig",
    "OperationsResult",
    "replan_stops",
    "simulate_operations",
    "stops_to_target",
]

ANGLES = 72  # candidate directions for each explorer's next stop (5°)
MIN_SEPARATION_RAD = math.radians(30.0)
GRID = 360  # bearings the ML starts from (1°), then Newton
NEWTON_STEPS = 6
NU_MIN = 12  # no termination on fewer degrees of freedom of σ̂: stopping on a lucky small σ̂ undercovers
Z95 = 1.959963984540054

Legs = Callable[[NDArray[np.float64]], NDArray[np.float64]]  # horizontal distance (m) → leg time (s)


@dataclass(frozen=True)
class AdaptiveConfig:
    """One team's operation: the static stops, the noise planned and true, the target, the rules.

    ``static_en_m`` (K_s, M, 2) are the static design's stops (the team's frame, any start bearing);
    ``adaptive`` False flies them all (the static plan), True terminates and re-plans; ``max_stops``
    bounds K (the endurance); ``initial`` stops of the static design are flown before any decision;
    ``lag`` = 1 is the operation's rule (the stop being flown when a re-plan is made stays as planned, so
    stop k is designed from the estimate after stop k − 2), 0 re-plans the very next stop."""

    static_en_m: NDArray[np.float64]
    radius_m: float
    step_m: float
    sigma_planned_m: float
    sigma_true_m: float
    pulses: int
    target_deg: float
    hover_s: float
    adaptive: bool = True
    initial: int = 2
    max_stops: int = 30
    lag: int = 1  # stops between the data a re-plan rests on and the first stop it designs


@dataclass(frozen=True)
class OperationsResult:
    """Per operation: stops flown, flight time (legs and hovers), final estimate, σ̂_φ, its 95 % interval's
    half-width, and the truth. ``met``: the final half-width ≤ 1.96 × target; ``covered``: the truth in
    the interval."""

    stops: NDArray[np.int64]
    flight_s: NDArray[np.float64]
    phi_rad: NDArray[np.float64]
    std_deg: NDArray[np.float64]
    half_deg: NDArray[np.float64]
    truth_rad: NDArray[np.float64]
    target_deg: float

    @property
    def error_deg(self) -> NDArray[np.float64]:
        """Signed error, degrees in (−180, 180]."""
        d = np.degrees(self.phi_rad - self.truth_rad)
        return np.asarray((d + 180.0) % 360.0 - 180.0)

    @property
    def met(self) -> NDArray[np.bool_]:
        """The target met, as the team's own (honest) interval says."""
        return np.asarray(self.half_deg <= Z95 * self.target_deg * (1 + 1e-9))

    @property
    def covered(self) -> NDArray[np.bool_]:
        """The truth inside the final 95 % interval."""
        return np.asarray(np.abs(self.error_deg) <= self.half_deg)


def _stop_shape(M: int) -> NDArray[np.float64]:
    C0 = np.ones((M, M)) + np.eye(M)  # × σ²/(2P): the CR's error shared by every explorer
    return np.asarray(np.linalg.inv(C0))


def _ml(
    S: NDArray[np.float64], b: NDArray[np.float64], scale: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Global ML of φ for a batch of (S, b): the best of ``GRID`` bearings, then Newton on
    f(φ) = bᵀu − ½uᵀSu. ``scale`` × f is the log-likelihood; the estimate is ambiguous while another
    mode (20° or more away) is within ln 1000 of it (its posterior odds above 1:1000)."""
    g = np.linspace(-math.pi, math.pi, GRID, endpoint=False)
    ug = np.stack([np.cos(g), np.sin(g)], axis=1)  # (G, 2)
    f = b @ ug.T - 0.5 * np.einsum("gi,nij,gj->ng", ug, S, ug)  # (n, G)
    best = np.argmax(f, axis=1)
    phi = g[best]
    for _ in range(NEWTON_STEPS):
        u = np.stack([np.cos(phi), np.sin(phi)], axis=1)
        up = np.stack([-np.sin(phi), np.cos(phi)], axis=1)
        d1 = np.einsum("ni,ni->n", b, up) - np.einsum("ni,nij,nj->n", up, S, u)
        d2 = (
            -np.einsum("ni,ni->n", b, u)
            - np.einsum("ni,nij,nj->n", up, S, up)
            + np.einsum("ni,nij,nj->n", u, S, u)
        )
        step = np.where(d2 < 0, -d1 / np.where(d2 < 0, d2, -1.0), 0.0)
        phi = phi + np.clip(step, -0.05, 0.05)
    far = np.abs((g[None, :] - phi[:, None] + math.pi) % (2 * math.pi) - math.pi) >= math.radians(20.0)
    other = np.where(far, f, -np.inf).max(axis=1)
    top = f[np.arange(f.shape[0]), best]
    amb = (top - other) * scale < math.log(1000.0)
    return (phi + math.pi) % (2 * math.pi) - math.pi, np.asarray(amb)


def _info_at(S: NDArray[np.float64], phi: NDArray[np.float64]) -> NDArray[np.float64]:
    up = np.stack([-np.sin(phi), np.cos(phi)], axis=-1)
    return np.asarray(np.einsum("ni,nij,nj->n", up, S, up))


def _candidates(M: int) -> NDArray[np.float64]:
    """(C, M) candidate angle sets: every explorer on the angle grid, at least the separation apart."""
    a = np.linspace(0.0, 2.0 * math.pi, ANGLES, endpoint=False)
    if M == 1:
        return a[:, None]
    grid = np.stack(np.meshgrid(*([a] * M), indexing="ij"), axis=-1).reshape(-1, M)
    d = np.abs((grid[:, :, None] - grid[:, None, :] + math.pi) % (2 * math.pi) - math.pi)
    ok = np.all((d >= MIN_SEPARATION_RAD) | np.eye(M, dtype=bool)[None], axis=(1, 2))
    return np.asarray(grid[ok])


def simulate_operations(
    cfg: AdaptiveConfig, n: int, rng: np.random.Generator, leg_time_s: Legs
) -> OperationsResult:
    """``n`` operations toward bearings drawn uniformly; ``leg_time_s`` maps leg lengths to seconds."""
    X = np.asarray(cfg.static_en_m, dtype=np.float64)
    Ks, M = X.shape[0], X.shape[1]
    P = max(int(cfg.pulses), 2)  # the within-stop scatter needs two pulses
    Kmax = Ks if not cfg.adaptive else max(cfg.max_stops, Ks)
    W = _stop_shape(M)  # C₀⁻¹
    truth = rng.uniform(-math.pi, math.pi, n)
    u_true = np.stack([np.cos(truth), np.sin(truth)], axis=1)
    S = np.zeros((n, 2, 2))
    b = np.zeros((n, 2))
    ss = np.zeros(n)
    pos = np.zeros((n, M, 2))  # where each explorer is (after its last stop)
    stops = np.zeros(n, dtype=np.int64)
    flight = np.zeros(n)
    active = np.ones(n, dtype=bool)
    phi = np.zeros(n)
    std = np.full(n, np.inf)
    half = np.full(n, np.inf)
    amb = np.ones(n, dtype=bool)
    cands = _candidates(M)
    s2 = cfg.sigma_true_m**2 / 2.0
    history: list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]] = []
    for k in range(Kmax):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        radius = cfg.radius_m + k * cfg.step_m
        nxt = np.broadcast_to(
            X[k] if k < Ks else X[-1] * (radius / np.linalg.norm(X[-1], axis=1))[:, None], (idx.size, M, 2)
        ).copy()
        if cfg.adaptive and k >= cfg.initial + cfg.lag:
            ph_k, sd_k, am_k = history[k - 1 - cfg.lag]  # the estimate the re-plan of stop k rested on
            nxt = _replan(nxt, idx, ph_k, sd_k, am_k, pos, radius, cands, W, cfg.hover_s, leg_time_s)
        legs = np.linalg.norm(nxt - pos[idx], axis=2) if k > 0 else np.zeros((idx.size, M))
        flight[idx] += leg_time_s(legs.max(axis=1)) + cfg.hover_s
        pos[idx] = nxt
        # P pulses: CR and explorer errors, DToA per pulse, the stop's mean and within-stop scatter
        eC = rng.normal(0.0, math.sqrt(s2), (idx.size, 1, P))
        eE = rng.normal(0.0, math.sqrt(s2), (idx.size, M, P))
        d = np.einsum("nmi,ni->nm", nxt, u_true[idx])[:, :, None] + eC - eE
        dbar = d.mean(axis=2)
        ss[idx] += ((d - dbar[:, :, None]) ** 2).sum(axis=(1, 2))
        S[idx] += np.einsum("nmi,mq,nqj->nij", nxt, W, nxt)
        b[idx] += np.einsum("nmi,mq,nq->ni", nxt, W, dbar)
        stops[idx] += 1
        # the estimate after this stop, with the noise the data say
        nu = stops[idx] * M * (P - 1)
        sig_hat2 = ss[idx] / nu
        ph, am = _ml(S[idx], b[idx], 2.0 * P / sig_hat2)
        info = _info_at(S[idx], ph) * (2.0 * P / sig_hat2)  # Fisher information of φ, 1/rad²
        with np.errstate(divide="ignore"):
            sd = np.sqrt(1.0 / np.maximum(info, 1e-300))
        phi[idx], amb[idx] = ph, am | ~np.isfinite(sd)
        std[idx] = np.degrees(sd)
        half[idx] = stats.t.ppf(0.975, nu) * std[idx]
        history.append((phi.copy(), std.copy(), amb.copy()))
        if cfg.adaptive and k + 1 >= cfg.initial:
            done = (half[idx] <= Z95 * cfg.target_deg) & ~amb[idx] & (nu >= NU_MIN)
            active[idx[done]] = False
    # back home: each explorer returns to where it took off (its first stop)
    home = np.broadcast_to(X[0], (n, M, 2))
    flight += leg_time_s(np.linalg.norm(pos - home, axis=2).max(axis=1))
    return OperationsResult(stops, flight, phi, std, half, truth, cfg.target_deg)


def _replan(
    static_next: NDArray[np.float64],
    idx: NDArray[np.intp],
    phi: NDArray[np.float64],
    std_deg: NDArray[np.float64],
    amb: NDArray[np.bool_],
    pos: NDArray[np.float64],
    radius: float,
    cands: NDArray[np.float64],
    W: NDArray[np.float64],
    hover_s: float,
    leg_time_s: Legs,
    mirror: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """The next stop of every explorer of each operation in ``idx`` (module docstring); ``mirror``: the
    other candidate bearing of an ambiguous estimate (NaN: not known)."""
    ph = phi[idx]
    s2 = np.radians(np.where(np.isfinite(std_deg[idx]), std_deg[idx], 180.0)) ** 2
    damp = np.exp(-2.0 * s2)
    c2, s2a = np.cos(2 * ph) * damp, np.sin(2 * ph) * damp
    E = 0.5 * np.eye(2)[None] + 0.5 * np.stack(
        [np.stack([-c2, -s2a], axis=1), np.stack([-s2a, c2], axis=1)], axis=1
    )  # E[u⊥u⊥ᵀ], (n, 2, 2)
    U = np.stack([np.cos(cands), np.sin(cands)], axis=-1) * radius  # (C, M, 2)
    A = np.einsum("cmi,mq,cqj->cij", U, W, U)  # (C, 2, 2) a stop's information, 1/σ² units
    gain = np.einsum("nij,cij->nc", E, A)  # (n, C)
    here = pos[idx]  # (n, M, 2)
    dist = np.linalg.norm(U[None, :, :, :] - here[:, None, :, :], axis=3).max(axis=2)  # (n, C)
    rate = gain / (leg_time_s(dist) + hover_s)
    best = np.argmax(rate, axis=1)
    out = U[best]
    keep = amb[idx]  # ambiguous: tell the bearing from its mirror where the mirror is known …
    if mirror is not None:
        tell = keep & np.isfinite(mirror[idx])
        if tell.any():
            # the candidates' predicted DToAs differ by x·(u₁ − u₂) at an explorer at x: the stop
            # that separates them most per second of flight, (u₁ − u₂)ᵀ A_c (u₁ − u₂) / (leg + hover)
            du = np.stack([np.cos(ph) - np.cos(mirror[idx]), np.sin(ph) - np.sin(mirror[idx])], axis=1)
            split = np.einsum("ni,cij,nj->nc", du, A, du) / (leg_time_s(dist) + hover_s)
            out[tell] = U[np.argmax(split, axis=1)][tell]
            keep = keep & ~tell
    out[keep] = static_next[keep]  # … else fly the static design's next stops
    return np.asarray(out)


def replan_stops(
    phi_rad: float,
    std_deg: float,
    ambiguous: bool,
    here_m: NDArray[np.float64],
    radii_m: NDArray[np.float64],
    static_next_m: NDArray[np.float64],
    hover_s: float,
    leg_time_s: Legs,
    mirror_rad: float = math.nan,
) -> NDArray[np.float64]:
    """The remaining stops of one team, (R, M, 2), one radius of ``radii_m`` each, by the study's rule
    applied stop after stop from the explorers' positions ``here_m`` (M, 2), the estimate held fixed
    (it is refined by the data only once they are measured). Ambiguous: the first designed stop is the
    one that best tells ``phi_rad`` from ``mirror_rad`` per second of flight (the static design's when
    the mirror is not known), the others the static design's (the next re-plan sees the answer)."""
    M = here_m.shape[0]
    W = _stop_shape(M)
    cands = _candidates(M)
    idx = np.zeros(1, dtype=np.intp)
    out = np.empty((len(radii_m), M, 2))
    pos = np.asarray(here_m, dtype=np.float64)[None].copy()
    for j, r in enumerate(radii_m):
        nxt = _replan(
            np.asarray(static_next_m[j], dtype=np.float64)[None].copy(),
            idx,
            np.array([phi_rad]),
            np.array([std_deg]),
            np.array([ambiguous]),
            pos,
            float(r),
            cands,
            W,
            hover_s,
            leg_time_s,
            np.array([mirror_rad if j == 0 else math.nan]),
        )
        out[j] = nxt[0]
        pos = nxt
    return out


def stops_to_target(
    flown_en_m: NDArray[np.float64],
    flown_pulses: list[int],
    next_en_m: NDArray[np.float64],
    pulses: int,
    phi_rad: float,
    sigma_m: float,
    target_deg: float,
    dof: int,
    gnss_sigma_m: float = 0.0,
    clock_offset_sigma_m: float = 0.0,
    timing_sigma_ns: float = 0.0,
    pulse_period_s: float = 1.0,
) -> int | None:
    """How many of the designed stops ``next_en_m`` (R, M, 2) the team still needs, after the stops
    flown (``flown_en_m`` with the pulses heard at each), for the termination rule's interval to meet
    ``target_deg`` at the noise the data show (``sigma_m``, on ``dof`` degrees of freedom so far, each
    further stop adding M·(pulses − 1)): the smallest j with t₀.₉₇₅(ν_j)·σ_φ(φ̂) ≤ 1.96·target, σ_φ the
    CRLB at the estimate (``prediction.std_at_bearing_deg``). None: not even all R are enough."""
    M = flown_en_m.shape[1]
    for j in range(len(next_en_m) + 1):
        stops = np.concatenate([flown_en_m, next_en_m[:j]])
        std = std_at_bearing_deg(
            stops, [*flown_pulses, *[pulses] * j], phi_rad, sigma_m, gnss_sigma_m, clock_offset_sigma_m,
            timing_sigma_ns, pulse_period_s,
        )  # fmt: skip
        nu = max(dof + j * M * max(pulses - 1, 0), 1)
        if float(stats.t.ppf(0.975, nu)) * std <= Z95 * target_deg:
            return j
    return None
