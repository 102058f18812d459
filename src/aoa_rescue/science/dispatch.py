"""Where the next team should set up, from the bearings measured so far.

The person is somewhere in the search area (a disk, the prior: uniform). Each team i at s_i (East/North,
m) has measured a bearing b_i (degrees from North) with its honest σ_i, from a transmitter between
``range_min`` and ``range_max`` of it; an ambiguous bearing is a mixture of b_i and its mirror. Their
posterior is drawn by importance sampling: proposals from the first team's wedge (angle Gaussian about
b, range with density ∝ r, the area element), weighted by the other teams' likelihoods and the prior.

A new team at c measuring with σ_c adds, at a true position x, the information of one bearing,
J_c(x) = u⊥u⊥ᵀ / (σ_c² |x − c|²) (u⊥ the unit vector across the line of sight), if x is within its reach.
With the teams' information J(x) = Σ J_i(x), the fix's 95 % region at x is the ellipse of area
π χ²₂(0.95) / √det(J + J_c), capped at the search area (a lone bearing, or a new one along it, fixes
nothing). The criterion is that area's expectation over the posterior: the expected 95 % area after
the new team has measured. ``suggest`` minimises it over sites in the search area and outside the no-go
areas, by a polar search about the posterior's mean and a pattern search from the best; for several
teams, one after the other, each new site's information added to the next one's J; teams already set up
that have not measured yet (``Pending``) add theirs first, as they will have measured by the time the new
one does (their predicted σ). The linearisation is
the fix's own (``fusion.fix``); it underrates a shallow crossing's lens, which the criterion avoids anyway.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import stats

__all__ = [
    "Bearing",
    "Pending",
    "SearchArea",
    "Site",
    "current_area_m2",
    "expected_area_m2",
    "log_likelihood",
    "posterior_samples",
    "rule_of_thumb",
    "suggest",
]

Q95 = float(stats.chi2.ppf(0.95, 2))


@dataclass(frozen=True)
class Bearing:
    """A team's measured bearing: its site (East, North m), the bearing and its σ (degrees), the mirror
    candidate when ambiguous, and the ranges its receivers reach."""

    east_m: float
    north_m: float
    bearing_deg: float
    std_deg: float
    range_min_m: float
    range_max_m: float
    mirror_deg: float | None = None


@dataclass(frozen=True)
class Pending:
    """A team set up and measuring that has no bearing yet: its site (East, North m), its predicted σ
    (degrees) and the ranges its receivers reach."""

    east_m: float
    north_m: float
    std_deg: float
    range_min_m: float
    range_max_m: float


@dataclass(frozen=True)
class SearchArea:
    """Where the person may be (a disk) and where a team may not set up (polygons, East/North m)."""

    east_m: float
    north_m: float
    radius_m: float
    no_go: tuple[tuple[tuple[float, float], ...], ...] = ()

    @property
    def area_m2(self) -> float:
        """The disk's area."""
        return math.pi * self.radius_m**2

    def allowed(self, en_m: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Which sites (N, 2) are inside the disk and outside every no-go polygon."""
        p = np.atleast_2d(np.asarray(en_m, dtype=np.float64))
        ok = np.hypot(p[:, 0] - self.east_m, p[:, 1] - self.north_m) <= self.radius_m
        for poly in self.no_go:
            ok &= ~_inside(p, np.asarray(poly, dtype=np.float64))
        return np.asarray(ok)


@dataclass(frozen=True)
class Site:
    """A suggested site: where, the expected 95 % area after that team has measured, and the crossing
    angle of its line of sight with the first team's at the posterior's mean."""

    east_m: float
    north_m: float
    expected_area_m2: float
    crossing_deg: float
    distance_m: float  # from the posterior's mean


def _inside(p: NDArray[np.float64], poly: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Ray casting: which points lie inside the polygon."""
    x, y = p[:, 0][:, None], p[:, 1][:, None]
    x0, y0 = poly[:, 0][None, :], poly[:, 1][None, :]
    x1, y1 = np.roll(poly[:, 0], -1)[None, :], np.roll(poly[:, 1], -1)[None, :]
    crosses = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / np.where(y1 == y0, 1e-300, y1 - y0) + x0)
    return np.asarray(np.sum(crosses, axis=1) % 2 == 1)


def _wedge(b: Bearing, n: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """n positions from one team's bearing: angle Gaussian about it (or its mirror), range ∝ r."""
    centre = np.full(n, b.bearing_deg)
    if b.mirror_deg is not None:
        centre = np.where(rng.random(n) < 0.5, centre, b.mirror_deg)
    theta = np.radians(centre + rng.normal(0.0, b.std_deg, n))
    r = np.sqrt(rng.uniform(b.range_min_m**2, b.range_max_m**2, n))
    return np.stack([b.east_m + r * np.sin(theta), b.north_m + r * np.cos(theta)], axis=1)


def log_likelihood(b: Bearing, x: NDArray[np.float64]) -> NDArray[np.float64]:
    """log p(b | x) up to a constant: the bearing's Gaussian (the nearer of it and its mirror), −∞ out of
    the team's reach."""
    d = x - np.array([b.east_m, b.north_m])
    r = np.hypot(d[:, 0], d[:, 1])
    seen = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
    err = (seen - b.bearing_deg + 180.0) % 360.0 - 180.0
    if b.mirror_deg is not None:
        err = np.minimum(np.abs(err), np.abs((seen - b.mirror_deg + 180.0) % 360.0 - 180.0))
    out = -0.5 * (err / b.std_deg) ** 2
    return np.where((r >= b.range_min_m) & (r <= b.range_max_m), out, -np.inf)


def posterior_samples(
    bearings: Sequence[Bearing], area: SearchArea, n: int, rng: np.random.Generator
) -> NDArray[np.float64]:
    """n equally weighted positions from the posterior (module docstring); the prior alone without a
    bearing. ValueError when no proposal is consistent with every bearing and the search area."""
    if not bearings:
        r = area.radius_m * np.sqrt(rng.random(n))
        t = rng.uniform(0.0, 2.0 * math.pi, n)
        return np.stack([area.east_m + r * np.sin(t), area.north_m + r * np.cos(t)], axis=1)
    proposals = _wedge(bearings[0], 20 * n, rng)
    logw = np.zeros(len(proposals))
    for b in bearings[1:]:
        logw += log_likelihood(b, proposals)
    inside = np.hypot(proposals[:, 0] - area.east_m, proposals[:, 1] - area.north_m) <= area.radius_m
    logw = np.where(inside, logw, -np.inf)
    if not np.isfinite(logw).any():
        raise ValueError("the bearings so far cross nowhere in the search area")
    w = np.exp(logw - logw.max())
    return np.asarray(proposals[rng.choice(len(proposals), n, p=w / w.sum())])


def _information(bearings: Sequence[Bearing], x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Σ_i J_i(x), (N, 2, 2) (an ambiguous bearing informs as one: near its mode the other is far)."""
    J = np.zeros((len(x), 2, 2))
    for b in bearings:
        J += _one(x, np.array([b.east_m, b.north_m]), b.std_deg, b.range_min_m, b.range_max_m)
    return J


def _across(
    d: NDArray[np.float64], std_deg: float, rmin: float, rmax: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """For lines of sight ``d`` (…, 2): the information weight 1/(σ² r²) (zero out of reach) and the unit
    vector across each line, East and North parts: J = k u⊥u⊥ᵀ."""
    r2 = np.maximum(np.sum(d * d, axis=-1), 1e-6)
    k = np.where((r2 >= rmin**2) & (r2 <= rmax**2), 1.0 / (math.radians(std_deg) ** 2 * r2), 0.0)
    r = np.sqrt(r2)
    return k, -d[..., 1] / r, d[..., 0] / r


def _one(
    x: NDArray[np.float64], site: NDArray[np.float64], std_deg: float, rmin: float, rmax: float
) -> NDArray[np.float64]:
    """J of one bearing from ``site`` at each x (zero out of its reach)."""
    k, ue, un = _across(x - site, std_deg, rmin, rmax)
    u = np.stack([ue, un], axis=1)
    return np.asarray(k[:, None, None] * u[:, :, None] * u[:, None, :])


def _area(J: NDArray[np.float64], cap_m2: float) -> NDArray[np.float64]:
    det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
    with np.errstate(divide="ignore"):
        a = math.pi * Q95 / np.sqrt(np.maximum(det, 0.0))
    return np.asarray(np.minimum(a, cap_m2))


def expected_area_m2(
    J: NDArray[np.float64],
    x: NDArray[np.float64],
    sites_en_m: NDArray[np.float64],
    std_deg: float,
    rmin: float,
    rmax: float,
    cap_m2: float,
) -> NDArray[np.float64]:
    """The expected 95 % area (m²) for each candidate site (C, 2), the information so far J (N, 2, 2)
    at the posterior's samples x (N, 2)."""
    sites = np.atleast_2d(np.asarray(sites_en_m, dtype=np.float64))
    out = np.empty(len(sites))
    for i in range(0, len(sites), 128):  # candidates in chunks: (chunk, N) arrays
        k, ue, un = _across(x[None, :, :] - sites[i : i + 128, None, :], std_deg, rmin, rmax)
        Jc = np.stack(
            [np.stack([k * ue * ue, k * ue * un], axis=-1), np.stack([k * ue * un, k * un * un], axis=-1)],
            axis=-2,
        )
        out[i : i + 128] = _area(J[None] + Jc, cap_m2).mean(axis=1)
    return out


def _crossing_deg(first: Bearing | None, mean: NDArray[np.float64], c: NDArray[np.float64]) -> float:
    if first is None:
        return math.nan
    a = mean - np.array([first.east_m, first.north_m])
    b = mean - c
    cosang = abs(float(a @ b)) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-9)
    return math.degrees(math.acos(min(cosang, 1.0)))


def suggest(
    bearings: Sequence[Bearing],
    area: SearchArea,
    std_deg: float,
    rmin: float,
    rmax: float,
    teams: int,
    rng: np.random.Generator,
    samples: int = 2000,
    pending: Sequence[Pending] = (),
) -> list[Site]:
    """The next ``teams`` sites, one after the other (module docstring), each a team measuring with
    ``std_deg`` and reaching ``rmin``–``rmax``, after the ``pending`` teams have measured."""
    x = posterior_samples(bearings, area, samples, rng)
    mean = x.mean(axis=0)
    J = _information(bearings, x)
    for p in pending:
        J = J + _one(x, np.array([p.east_m, p.north_m]), p.std_deg, p.range_min_m, p.range_max_m)
    out: list[Site] = []
    for _ in range(teams):
        c, value = _minimise(J, x, mean, area, std_deg, rmin, rmax)
        first = bearings[0] if bearings else None
        out.append(
            Site(
                float(c[0]),
                float(c[1]),
                value,
                _crossing_deg(first, mean, c),
                float(np.linalg.norm(c - mean)),
            )
        )
        J = J + _one(x, c, std_deg, rmin, rmax)
    return out


def _minimise(
    J: NDArray[np.float64],
    x: NDArray[np.float64],
    mean: NDArray[np.float64],
    area: SearchArea,
    std_deg: float,
    rmin: float,
    rmax: float,
) -> tuple[NDArray[np.float64], float]:
    """A polar search about ``mean`` (24 distances from rmin to rmax, every 7.5°), then a pattern search."""
    cap = area.area_m2

    def cost(c: NDArray[np.float64]) -> NDArray[np.float64]:
        ok = area.allowed(c)
        v = np.full(len(c), math.inf)
        if ok.any():
            v[ok] = expected_area_m2(J, x, c[ok], std_deg, rmin, rmax, cap)
        return v

    d = np.geomspace(max(rmin, 1.0), rmax, 24)
    t = np.radians(np.arange(0.0, 360.0, 7.5))
    grid = np.array([[mean[0] + r * math.sin(a), mean[1] + r * math.cos(a)] for r in d for a in t])
    v = cost(grid)
    if not np.isfinite(v).any():
        raise ValueError("no site in the search area outside the no-go areas")
    best = grid[int(np.argmin(v))]
    value = float(v.min())
    step = max(float(np.linalg.norm(best - mean)) * 0.1, 5.0)
    moves = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=float)
    while step > 0.5:
        trial = best + step * moves
        tv = cost(trial)
        i = int(np.argmin(tv))
        if tv[i] < value:
            best, value = trial[i], float(tv[i])
        else:
            step /= 2.0
    return best, value


def rule_of_thumb(
    bearings: Sequence[Bearing], area: SearchArea, distance_m: float, rng: np.random.Generator
) -> NDArray[np.float64]:
    """The field's rule: the next team across the first bearing, ``distance_m`` from the posterior's
    mean (the side inside the search area; the nearer one to the area's centre if both are)."""
    x = posterior_samples(bearings, area, 2000, rng)
    mean = x.mean(axis=0)
    b = math.radians(bearings[0].bearing_deg)
    across = np.array([math.cos(b), -math.sin(b)])
    sides = np.array([mean + distance_m * across, mean - distance_m * across])
    ok = area.allowed(sides)
    centre = np.array([area.east_m, area.north_m])
    order = np.argsort(np.linalg.norm(sides - centre, axis=1))
    for i in order:
        if ok[i]:
            return np.asarray(sides[i])
    return np.asarray(sides[order[0]])


def current_area_m2(bearings: Sequence[Bearing], x: NDArray[np.float64], area: SearchArea) -> float:
    """The 95 % area the bearings so far leave: a lone bearing's wedge (±1.96 σ over its reach, within
    the search area), else the fix's expected ellipse over the posterior's samples ``x``."""
    if len(bearings) == 1:
        b = bearings[0]
        far = min(b.range_max_m, math.hypot(b.east_m - area.east_m, b.north_m - area.north_m) + area.radius_m)
        half = math.radians(1.959964 * b.std_deg) * (2.0 if b.mirror_deg is not None else 1.0)
        return min(half * max(far**2 - b.range_min_m**2, 0.0), area.area_m2)
    return float(np.mean(_area(_information(bearings, x), area.area_m2)))
