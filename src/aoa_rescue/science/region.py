"""The search area for the people on foot: the regions that hold 50 % and 95 % of where the person is.

The posterior is the one ``science.dispatch`` samples: the teams' bearing likelihoods (each Gaussian in
angle with its own honest σ, the nearer of a bearing and its mirror when ambiguous, zero out of the
team's reach) times the search area's uniform prior. It is evaluated on a polar grid about the site of
the sharpest bearing (its wedge is a rectangle there: every other bearing only cuts it), the cell areas
r·dr·dθ; a first pass finds where the mass is, a second resolves it (so a fix a few metres across is as
sharp as a wedge two kilometres long). The α region is the highest-density one: the cells whose density
is at least t_α, the density above which a share α of the mass lies (the smallest region holding α).
A lone team's region is its wedge truncated by the range span; two teams crossing at a shallow angle
give a lens, not an ellipse. ``contains`` says whether a point lies in a region (density at the point
≥ t_α), the check of the regions' coverage.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import contourpy
import numpy as np
from numpy.typing import NDArray

from aoa_rescue.science.dispatch import Bearing, SearchArea, log_likelihood

__all__ = ["LEVELS", "Posterior", "Region", "posterior"]

LEVELS = (0.5, 0.95)
N_R, N_THETA = 300, 160  # the grid of each pass (≈ 50 ms for three teams: once per new estimate)
SPAN_SIGMAS = 6.0  # the first pass spans the sharpest bearing ± this many σ


@dataclass(frozen=True)
class Region:
    """The highest-density region holding ``level`` of the posterior: its area and its outlines (closed
    rings, East/North m; more than one when it splits, an ambiguous bearing's two wedges)."""

    level: float
    area_m2: float
    rings: tuple[NDArray[np.float64], ...]


@dataclass(frozen=True)
class Posterior:
    """The posterior on its grid: densities (per m², normalised), cell areas, and what the regions need."""

    bearings: tuple[Bearing, ...]
    area: SearchArea
    site: NDArray[np.float64]  # the grid's centre (the sharpest bearing's site)
    patches: tuple[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]], ...]  # (r, θ, p)
    log_norm: float  # log of the unnormalised mass

    def log_density(self, en_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """log p(x) per m² at points (N, 2), normalised as the grid is."""
        return _log_unnormalised(self.bearings, self.area, np.atleast_2d(en_m)) - self.log_norm

    def threshold(self, level: float) -> float:
        """t_α: the density above which a share ``level`` of the mass lies."""
        dens = np.concatenate([p.ravel() for _, _, p in self.patches])
        cells = np.concatenate([_cell_areas(r, t).ravel() for r, t, _ in self.patches])
        order = np.argsort(dens)[::-1]
        mass = np.cumsum(dens[order] * cells[order])
        i = int(np.searchsorted(mass, level * mass[-1]))
        return float(dens[order][min(i, len(order) - 1)])

    def contains(self, en_m: NDArray[np.float64], level: float) -> NDArray[np.bool_]:
        """Which points lie in the ``level`` region."""
        return np.asarray(self.log_density(en_m) >= math.log(max(self.threshold(level), 1e-300)))

    def region(self, level: float) -> Region:
        """The ``level`` region: its area and outlines."""
        t = self.threshold(level)
        area = sum(float(np.sum(_cell_areas(r, th)[p >= t])) for r, th, p in self.patches)
        rings = []
        for r, th, p in self.patches:
            z = np.pad(p, 1)  # zeros all round: every outline closes
            rr = np.concatenate([[r[0] - (r[1] - r[0])], r, [r[-1] + (r[-1] - r[-2])]])
            tt = np.concatenate([[th[0] - (th[1] - th[0])], th, [th[-1] + (th[-1] - th[-2])]])
            for line in contourpy.contour_generator(x=tt, y=rr, z=z).lines(t):
                ln = np.asarray(line)
                rings.append(
                    np.stack(
                        [
                            self.site[0] + ln[:, 1] * np.sin(ln[:, 0]),
                            self.site[1] + ln[:, 1] * np.cos(ln[:, 0]),
                        ],
                        axis=1,
                    )
                )
        return Region(level, area, tuple(rings))


def _cell_areas(r: NDArray[np.float64], theta: NDArray[np.float64]) -> NDArray[np.float64]:
    dr = np.gradient(r) if len(r) > 1 else np.ones(1)
    dt = np.gradient(theta) if len(theta) > 1 else np.ones(1)
    return np.asarray(np.abs(r[:, None] * dr[:, None] * dt[None, :]))


def _log_unnormalised(
    bearings: Sequence[Bearing], area: SearchArea, x: NDArray[np.float64]
) -> NDArray[np.float64]:
    out = np.zeros(len(x))
    for b in bearings:
        out += log_likelihood(b, x)
    inside = np.hypot(x[:, 0] - area.east_m, x[:, 1] - area.north_m) <= area.radius_m
    return np.where(inside, out, -np.inf)


def _grid(
    bearings: Sequence[Bearing],
    area: SearchArea,
    site: NDArray[np.float64],
    r: NDArray[np.float64],
    th: NDArray[np.float64],
) -> NDArray[np.float64]:
    R, T = np.meshgrid(r, th, indexing="ij")
    x = np.stack([site[0] + (R * np.sin(T)).ravel(), site[1] + (R * np.cos(T)).ravel()], axis=1)
    return _log_unnormalised(bearings, area, x).reshape(R.shape)


def posterior(bearings: Sequence[Bearing], area: SearchArea) -> Posterior:
    """The posterior of the bearings on the search area (module docstring); ValueError if they leave
    nowhere in it."""
    if not bearings:
        raise ValueError("no bearing yet: the search area is the whole area")
    sharp = min(bearings, key=lambda b: b.std_deg)
    site = np.array([sharp.east_m, sharp.north_m])
    far = min(sharp.range_max_m, math.hypot(*(site - [area.east_m, area.north_m])) + area.radius_m)
    centres = [sharp.bearing_deg] + ([] if sharp.mirror_deg is None else [sharp.mirror_deg])
    half = math.radians(SPAN_SIGMAS * sharp.std_deg)
    coarse = []
    for c in centres:
        th = math.radians(c) + np.linspace(-half, half, N_THETA)
        r = np.linspace(sharp.range_min_m, far, N_R)
        coarse.append((r, th, _grid(bearings, area, site, r, th)))
    top = max(float(np.max(lp)) for _, _, lp in coarse)
    if not math.isfinite(top):
        raise ValueError("the bearings so far cross nowhere in the search area")
    patches = []
    for r, th, lp in coarse:
        w = np.exp(lp - top) * _cell_areas(r, th)
        if not w.sum() > 1e-12 * sum(
            float(np.sum(np.exp(q - top) * _cell_areas(a, b))) for a, b, q in coarse
        ):
            continue
        ri, ti = np.nonzero(w > 1e-9 * w.max())  # where the mass is: refine there
        r2 = np.linspace(r[max(ri.min() - 2, 0)], r[min(ri.max() + 2, len(r) - 1)], N_R)
        t2 = np.linspace(th[max(ti.min() - 2, 0)], th[min(ti.max() + 2, len(th) - 1)], N_THETA)
        patches.append((r2, t2, _grid(bearings, area, site, r2, t2)))
    top = max(float(np.max(lp)) for _, _, lp in patches)
    mass = sum(float(np.sum(np.exp(lp - top) * _cell_areas(r, t))) for r, t, lp in patches)
    log_norm = top + math.log(mass)
    dens = tuple((r, t, np.exp(lp - log_norm)) for r, t, lp in patches)
    return Posterior(tuple(bearings), area, site, dens, log_norm)
