"""Benchmark: the DRF MLE Monte Carlo against two references measured in the same process.

The fair reference is the vectorised brute force (``montecarlo.evaluate_direct``: every trial's full
measurement vector through the exact estimator, numpy throughout), against which ``evaluate``'s sufficient-
statistic shortcut is measured: vectorised against vectorised. The naive per-trial scipy loop (per trial:
draw the K DToAs, eq. 3 on a coarse 10° grid, refined with a bounded scalar minimiser) is printed too, as
what an obvious implementation costs; that ratio mostly measures Python against numpy. Also the wall time
of the whole Fig. 2 sweep (K = 2..12, ψ = −90..90° in 1° steps, 1e5 trials a point) and how far ψ_opt
moves between two seeds. The last line is machine-readable:

    trials_per_s=<N> direct_trials_per_s=<N> fair_ratio=<R> naive_trials_per_s=<N> naive_ratio=<R> sweep_s=<T>
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from scipy.optimize import minimize_scalar

from aoa_rescue.science.angles import wrap_pi
from aoa_rescue.science.formation import Formation, drf
from aoa_rescue.science.measurement import DtoaNoise, noisy_delays_m
from aoa_rescue.science.montecarlo import evaluate, evaluate_direct
from aoa_rescue.studies.figures import PAPER, sweep


def naive_variance_deg2(form: Formation, noise: DtoaNoise, trials: int, seed: int) -> float:
    """Per-trial eq. 3 minimisation from a coarse grid: the obvious implementation."""
    rng = np.random.default_rng(seed)
    P = form.design_matrix()
    grid = np.radians(np.arange(-180.0, 180.0, 10.0))
    errors = np.empty(trials)
    for i in range(trials):
        phi0 = rng.uniform(-math.pi, math.pi)
        y = noisy_delays_m(form, phi0, noise, rng).reshape(-1)

        def cost(phi: float, y: np.ndarray = y) -> float:
            r = y - P @ np.array([math.cos(phi), math.sin(phi)])
            return float(r @ r)

        g0 = grid[int(np.argmin([cost(g) for g in grid]))]
        res = minimize_scalar(
            cost, bounds=(g0 - 0.1745, g0 + 0.1745), method="bounded", options={"xatol": 1e-9}
        )
        errors[i] = float(wrap_pi(res.x - phi0))
    return float(np.mean(np.degrees(errors) ** 2))


def rate(fn: object, trials: int, repeats: int = 3) -> float:
    """Best-of-``repeats`` trials per second of ``fn()``."""
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()  # type: ignore[operator]
        best = min(best, time.perf_counter() - t)
    return trials / best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=4_000_000)
    ap.add_argument("--naive-trials", type=int, default=2_000)
    ap.add_argument("--sweep-trials", type=int, default=100_000)
    args = ap.parse_args()

    noise = DtoaNoise(PAPER.sigma_m)
    form = drf(PAPER.radius_m, PAPER.step_m, 7, math.radians(36.0))
    fast = rate(lambda: evaluate(form, noise, trials=args.trials, rng=1), args.trials)
    fast_fixed = rate(lambda: evaluate(form, noise, trials=args.trials, rng=1, phi0_rad=0.0), args.trials)
    direct_trials = max(args.trials // 8, 10_000)  # the brute force holds every trial's vector in memory
    direct = rate(lambda: evaluate_direct(form, noise, trials=direct_trials, rng=1), direct_trials)
    naive = rate(lambda: naive_variance_deg2(form, noise, args.naive_trials, 1), args.naive_trials, repeats=1)
    v_fast = evaluate(form, noise, trials=args.trials, rng=1)
    v_naive = naive_variance_deg2(form, noise, 20_000, 3)
    print(f"K=7 ψ=36°: fast {fast:,.0f} trials/s (φ0 uniform), {fast_fixed:,.0f} trials/s (φ0 fixed)")
    v_direct = evaluate_direct(form, noise, trials=direct_trials, rng=1)
    print(
        f"           vectorised brute force {direct:,.0f} trials/s: fair ratio {fast / direct:.2f}; variance"
        f" {v_direct.var_deg2:.4f} ± {v_direct.var_se_deg2:.4f} deg² ({direct_trials:,} trials)"
    )
    print(
        f"           naive per-trial loop {naive:,.0f} trials/s (ratio {fast / naive:.0f}, Python against numpy);"
        f" variance fast {v_fast.var_deg2:.4f} ± {v_fast.var_se_deg2:.4f}, naive (2e4 trials) {v_naive:.4f} deg²"
    )

    t = time.perf_counter()
    s1 = sweep(PAPER.sigma_m, trials=args.sweep_trials, seed=2)
    sweep_s = time.perf_counter() - t
    s2 = sweep(PAPER.sigma_m, trials=args.sweep_trials, seed=3)
    print("ψ_opt per K, seeds 2 and 3 (φ0 uniform):")
    for K, a, b in zip(s1.ks, s1.psi_opt_deg(), s2.psi_opt_deg(), strict=True):
        print(f"  K={K:2d}  {a:6.1f}°  {b:6.1f}°  Δ={abs(a - b):.1f}°")
    print(
        f"Fig. 2 sweep: {len(s1.ks)} K × {s1.psi_deg.size} ψ × {args.sweep_trials:,} trials in {sweep_s:.1f} s"
    )
    print(
        f"trials_per_s={fast:.0f} direct_trials_per_s={direct:.0f} fair_ratio={fast / direct:.2f} "
        f"naive_trials_per_s={naive:.0f} naive_ratio={fast / naive:.0f} sweep_s={sweep_s:.1f}"
    )


if __name__ == "__main__":
    main()
