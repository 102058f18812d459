"""A stop's DToA that a few late (non-line-of-sight) arrivals cannot move: a skipped Huber M-estimate.

Each (stop, explorer) has a handful of per-pulse DToAs x_p. In a forest or rubble some arrivals come late
by metres (NLOS), so the errors are a Gaussian core plus a heavy tail, and a plain mean follows the tail.
The location μ of each group solves Σ ψ((x_p − μ)/s) = 0 with

    ψ(r) = r (|r| ≤ k),   k·sign(r) (k < |r| ≤ c),   0 (|r| > c),

k = ``HUBER_K`` and c = ``REJECT_C`` in units of one scale s pooled over the team's groups (the MAD of
each pulse about its group's median, scaled to σ for a Gaussian, then the sample σ of the pulses within
c of it). Pulses beyond c·s are *rejected*
(counted). The variance of μ̂ is the sandwich s²·E[ψ²]/E[ψ′]² / n, with both expectations taken over the
pooled residuals and Huber's small-sample factor K² (without it 20 % NLOS arrivals left var(μ̂) 8–18 %
short); ``RobustStops.sigma_m`` is that one-pulse equivalent σ, which the fusion uses where the
Gaussian model uses the pulses' scatter, so the printed interval carries the tail the data show; and
since a heavy tail also makes σ̂ itself less certain, its degrees of freedom shrink by 2/(k₄ − 1) (k₄ the
kurtosis of the ψ-values, 3 for a Gaussian). On
Gaussian data ψ is almost always the identity: μ̂ is the mean and σ the sample σ (efficiency ≈ 99 %).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["HUBER_K", "REJECT_C", "RobustStops", "robust_stops"]

HUBER_K = 2.5
REJECT_C = 5.0
MAD_TO_SIGMA = 1.482602218505602
IRLS_ITERATIONS = 20


@dataclass(frozen=True)
class RobustStops:
    """Per group: the robust DToA, the pulses kept and rejected; pooled: the one-pulse σ and its dof."""

    dtoa_m: NDArray[np.float64]
    kept: tuple[NDArray[np.bool_], ...]
    rejected: int
    sigma_m: float
    dof: int
    dof_factor: float = 1.0  # heavy tails make σ̂ less certain: its dof are dof × this (≤ 1)


def _psi(r: NDArray[np.float64]) -> NDArray[np.float64]:
    a = np.abs(r)
    return np.where(a <= HUBER_K, r, np.where(a <= REJECT_C, HUBER_K * np.sign(r), 0.0))


def _dpsi(r: NDArray[np.float64]) -> NDArray[np.float64]:
    return (np.abs(r) <= HUBER_K).astype(np.float64)


def robust_stops(groups: Sequence[NDArray[np.float64]], floor_m: float = 1e-6) -> RobustStops:
    """The module's estimate for each group of per-pulse DToAs (metres); ``floor_m`` keeps the scale
    positive when the pulses agree exactly (simulations without noise). Groups are padded into one
    (groups × pulses) array so that the iterations are vectorised."""
    xs = [np.asarray(g, dtype=np.float64).ravel() for g in groups]
    if not xs:
        return RobustStops(np.zeros(0), (), 0, math.nan, 0)
    n = np.array([x.size for x in xs])
    X = np.zeros((len(xs), int(n.max())))
    have = np.arange(X.shape[1])[None, :] < n[:, None]
    X[have] = np.concatenate(xs)
    med = np.nanmedian(np.where(have, X, np.nan), axis=1)
    dev = np.abs(X - med[:, None])[have]
    small = float(np.mean(n / np.maximum(n - 1, 1)))  # deviations about a group's own median run small
    s0 = max(MAD_TO_SIGMA * float(np.median(dev)) * math.sqrt(small), floor_m)
    # the MAD of five-pulse groups is a rough scale: refine it by the sample σ of the pulses within
    # REJECT_C of it (Gaussian data: the sample σ itself; a heavy tail: larger, never smaller than s0)
    inner = have & (np.abs(X - med[:, None]) <= REJECT_C * s0)
    cnt = inner.sum(axis=1)
    mean_in = np.where(cnt > 0, (X * inner).sum(axis=1) / np.maximum(cnt, 1), med)
    ss = float(((X - mean_in[:, None]) ** 2 * inner).sum())
    nu = int(np.maximum(cnt - 1, 0).sum())
    s = max(math.sqrt(ss / nu), s0) if nu else s0
    mu = med.copy()
    for _ in range(IRLS_ITERATIONS):
        r = (X - mu[:, None]) / s
        safe = np.abs(r) > 1e-12
        w = np.where(safe, _psi(r) / np.where(safe, r, 1.0), 1.0) * have
        tot = w.sum(axis=1)
        new = np.where(tot > 0, (w * X).sum(axis=1) / np.where(tot > 0, tot, 1.0), mu)
        done = float(np.max(np.abs(new - mu))) < 1e-9 * s
        mu = new
        if done:
            break
    R = (X - mu[:, None]) / s
    keep = have & (np.abs(R) <= REJECT_C)
    kept = tuple(keep[i, : n[i]] for i in range(len(xs)))
    rejected = int((have & ~keep).sum())
    allr = R[have]
    dof = int(np.maximum(keep.sum(axis=1) - 1, 0).sum())
    n_kept = int(keep.sum())
    dp = float(np.mean(_dpsi(allr)))
    if dof < 1 or dp <= 0.0:
        return RobustStops(mu, kept, rejected, math.nan, 0)
    # sandwich, with a sample variance's small-sample factor (each group spends one pulse on μ)
    psi = _psi(allr)
    # Huber's small-sample correction of the sandwich (1981, §7.6): K = 1 + (p/n)·var ψ′ / (E ψ′)², one
    # location (p = 1) per group of n pulses
    k_huber = 1.0 + (len(xs) / allr.size) * (1.0 - dp) / dp
    var = k_huber**2 * s**2 * float(np.sum(psi**2)) / dof * (n_kept / allr.size) / dp**2
    # σ̂²'s own variance is (k₄ − 1)/n·σ⁴ for ψ-values of kurtosis k₄ (2/n for a Gaussian, k₄ = 3):
    # a heavy tail leaves σ̂ less certain than a χ² with dof degrees of freedom says
    m2 = float(np.mean(psi[psi != 0.0] ** 2)) if np.any(psi != 0.0) else 0.0
    k4 = float(np.mean(psi[psi != 0.0] ** 4)) / m2**2 if m2 > 0 else 3.0
    factor = float(np.clip(2.0 / max(k4 - 1.0, 1e-9), 0.25, 1.0))
    return RobustStops(mu, kept, rejected, math.sqrt(var), dof, factor)
