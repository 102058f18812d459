"""Reproduce the paper's Section 5: the sweeps behind Fig. 2 and Fig. 3, the claims, and their files.

The computations are pure functions over the science core; :func:`write_figures` is the only I/O here
(CSV, PNG, JSON). Every run is seeded; each ψ of a sweep shares one set of draws (common random numbers).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aoa_rescue.science import design
from aoa_rescue.science.formation import drf
from aoa_rescue.science.measurement import DtoaNoise, ToaNoise
from aoa_rescue.science.montecarlo import Estimator, evaluate, evaluate_many

__all__ = [
    "PAPER",
    "Sweep",
    "claims",
    "claims_table",
    "sweep",
    "sweeps_parallel",
    "trf_vs_drf",
    "write_figures",
]


@dataclass(frozen=True)
class PaperSetup:
    """Section 5: L1(0) = d = 10.7 m, c·σn = 53.8 cm (Fig. 2, 3a) and 107.6 cm (Fig. 3b)."""

    radius_m: float = 10.7
    step_m: float = 10.7
    sigma_m: float = 0.538
    sigma_high_m: float = 1.076


PAPER = PaperSetup()
Progress = Callable[[int], None]


@dataclass(frozen=True)
class Sweep:
    """Monte-Carlo variance of the DRF MLE over K and ψ (the curves of Fig. 2)."""

    sigma_m: float
    phi0_deg: float | None
    ks: tuple[int, ...]
    psi_deg: NDArray[np.float64]
    var_deg2: NDArray[np.float64]  # (len(ks), len(psi_deg))
    se_deg2: NDArray[np.float64]
    trials: int
    seed: int

    def psi_opt_deg(self) -> NDArray[np.float64]:
        """ψ at the minimum of each K's curve."""
        return np.asarray(self.psi_deg[np.argmin(self.var_deg2, axis=1)])

    def min_var_deg2(self) -> NDArray[np.float64]:
        """The minimum variance of each K's curve (slightly optimistic: a minimum over noisy values)."""
        return np.asarray(self.var_deg2.min(axis=1))

    def at_psi(self, psi_deg: float) -> NDArray[np.float64]:
        """Each K's variance at the grid ψ nearest ``psi_deg``."""
        return np.asarray(self.var_deg2[:, int(np.argmin(np.abs(self.psi_deg - psi_deg)))])

    def smallest_k(self, var_deg2: float) -> int | None:
        """The smallest K whose minimum variance is below ``var_deg2``, or None."""
        ok = [k for k, v in zip(self.ks, self.min_var_deg2(), strict=True) if v < var_deg2]
        return min(ok) if ok else None


def sweep(
    sigma_m: float,
    *,
    ks: Iterable[int] = range(2, 13),
    psi_deg: Sequence[float] | NDArray[np.float64] | None = None,
    trials: int = 100_000,
    seed: int = 2,
    phi0_deg: float | None = None,
    progress: Progress | None = None,
) -> Sweep:
    """Variance of the DRF MLE for each K and ψ (default ψ = −90°…90° in 1° steps)."""
    psi = np.arange(-90.0, 90.5, 1.0) if psi_deg is None else np.asarray(psi_deg, dtype=np.float64)
    k_list = tuple(ks)
    noise = DtoaNoise(sigma_m)
    phi0 = None if phi0_deg is None else math.radians(phi0_deg)
    var = np.empty((len(k_list), psi.size))
    se = np.empty_like(var)
    for i, K in enumerate(k_list):
        forms = [drf(PAPER.radius_m, PAPER.step_m, K, math.radians(p)) for p in psi]
        res = evaluate_many(forms, noise, trials=trials, rng=seed, phi0_rad=phi0)
        var[i] = [r.var_deg2 for r in res]
        se[i] = [r.var_se_deg2 for r in res]
        if progress is not None:
            progress(1)
    return Sweep(sigma_m, phi0_deg, k_list, psi, var, se, trials, seed)


def _sweep_row(
    sigma_m: float, K: int, psi: NDArray[np.float64], trials: int, seed: int, phi0_deg: float | None
) -> tuple[list[float], list[float]]:
    """One K of a sweep (one process's job): the variance and its standard error at each ψ."""
    noise = DtoaNoise(sigma_m)
    phi0 = None if phi0_deg is None else math.radians(phi0_deg)
    forms = [drf(PAPER.radius_m, PAPER.step_m, K, math.radians(p)) for p in psi]
    res = evaluate_many(forms, noise, trials=trials, rng=seed, phi0_rad=phi0)
    return [r.var_deg2 for r in res], [r.var_se_deg2 for r in res]


def sweeps_parallel(
    specs: dict[str, tuple[float, float | None]],
    *,
    ks: Iterable[int] = range(2, 13),
    trials: int = 100_000,
    seed: int = 2,
    progress: Progress | None = None,
    workers: int | None = None,
) -> dict[str, Sweep]:
    """Several sweeps (name → (σ, φ0 or None)), one (sweep, K) per job, in this process or on ``workers``
    processes. Each job draws from its own seed exactly as :func:`sweep` does, so the result is the same,
    bit for bit, whatever the number of workers. The default is one: numpy's own threads already keep
    every core busy (measured on the 2-core machine: 283 s in-process at 192 % CPU, 341 s on two
    processes, which then fight over the cores)."""
    psi = np.arange(-90.0, 90.5, 1.0)
    k_list = tuple(ks)
    var = {name: np.empty((len(k_list), psi.size)) for name in specs}
    se = {name: np.empty((len(k_list), psi.size)) for name in specs}
    n = workers or 1
    if n == 1:
        for name, (sigma, phi0) in specs.items():
            for i, K in enumerate(k_list):
                var[name][i], se[name][i] = _sweep_row(sigma, K, psi, trials, seed, phi0)
                if progress is not None:
                    progress(1)
        return {
            name: Sweep(sigma, phi0, k_list, psi, var[name], se[name], trials, seed)
            for name, (sigma, phi0) in specs.items()
        }
    with ProcessPoolExecutor(max_workers=min(n, os.cpu_count() or n)) as pool:
        jobs = {
            pool.submit(_sweep_row, sigma, K, psi, trials, seed, phi0): (name, i)
            for name, (sigma, phi0) in specs.items()
            for i, K in enumerate(k_list)
        }
        for done in as_completed(jobs):
            name, i = jobs[done]
            var[name][i], se[name][i] = done.result()
            if progress is not None:
                progress(1)
    return {
        name: Sweep(sigma, phi0, k_list, psi, var[name], se[name], trials, seed)
        for name, (sigma, phi0) in specs.items()
    }


@dataclass(frozen=True)
class TrfVsDrf:
    """One row of Fig. 3(a): TRF with p stops against DRF with 2p stops."""

    p: int
    trf_var_deg2: float
    trf_se_deg2: float
    trf_analytic_deg2: float
    drf_opt_var_deg2: float
    drf_psi_opt_deg: float
    drf_psi0_var_deg2: float


def trf_vs_drf(drf_sweep: Sweep, ps: Iterable[int] = range(1, 7)) -> list[TrfVsDrf]:
    """Fig. 3(a): the TRF (radial, quadrature) with p stops vs the DRF with 2p stops from ``drf_sweep``."""
    rows = []
    noise = DtoaNoise(drf_sweep.sigma_m)
    phi0 = None if drf_sweep.phi0_deg is None else math.radians(drf_sweep.phi0_deg)
    for p in ps:
        t = design.trf_design(
            PAPER.radius_m,
            PAPER.step_m,
            p,
            noise,
            seed=drf_sweep.seed + 7,
            trials=drf_sweep.trials,
            phi0_rad=phi0,
        )
        i = drf_sweep.ks.index(2 * p)
        j = int(np.argmin(drf_sweep.var_deg2[i]))
        rows.append(
            TrfVsDrf(
                p=p,
                trf_var_deg2=t.monte_carlo.var_deg2,
                trf_se_deg2=t.monte_carlo.var_se_deg2,
                trf_analytic_deg2=t.crlb_deg2,
                drf_opt_var_deg2=float(drf_sweep.var_deg2[i, j]),
                drf_psi_opt_deg=float(drf_sweep.psi_deg[j]),
                drf_psi0_var_deg2=float(drf_sweep.at_psi(0.0)[i]),
            )
        )
    return rows


def claims(sweeps: dict[str, Sweep], seed: int = 11, trials: int = 400_000) -> dict[str, object]:
    """The paper's checkable claims beside our numbers (see docs/reproduction.md for the reading)."""
    low, high = sweeps["uniform-53.8"], sweeps["uniform-107.6"]
    noise = DtoaNoise(PAPER.sigma_m)
    op2 = design.op2(PAPER.radius_m, noise, seed=seed, trials=trials)
    scaled = {}
    for label, (L0, d, s) in {
        "L0=d=10.7 m, 53.8 cm": (10.7, 10.7, 0.538),
        "L0=d=21.4 m, 53.8 cm": (21.4, 21.4, 0.538),
        "L0=d=21.4 m, 107.6 cm": (21.4, 21.4, 1.076),
        "L0=d=42.8 m, 53.8 cm": (42.8, 42.8, 0.538),
    }.items():
        r = design.op1(L0, d, 7, DtoaNoise(s), seed=seed, trials=trials // 4, repeats=3)
        scaled[label] = {
            "psi_opt_deg": r.psi_opt_deg,
            "psi_spread_deg": r.psi_se_deg,
            "var_deg2": r.monte_carlo.var_deg2,
        }
    for label, (L0, d, s) in {
        "K=3, L0=d=10.7 m, 53.8 cm": (10.7, 10.7, 0.538),
        "K=3, L0=d=42.8 m, 53.8 cm": (42.8, 42.8, 0.538),
    }.items():
        r = design.op1(L0, d, 3, DtoaNoise(s), seed=seed, trials=trials // 4, repeats=3)
        scaled[label] = {
            "psi_opt_deg": r.psi_opt_deg,
            "psi_spread_deg": r.psi_se_deg,
            "var_deg2": r.monte_carlo.var_deg2,
        }
    gain = (low.at_psi(0.0) / low.min_var_deg2()).tolist()
    physical = {}
    for K in (2, 4, 6):
        form = design.trf_design(PAPER.radius_m, PAPER.step_m, K, noise, seed=seed, trials=2).formation
        phys = ToaNoise.matching(PAPER.sigma_m)
        physical[f"K={K}"] = {
            "paper_noise_var_deg2": evaluate(form, noise, trials=trials, rng=seed).var_deg2,
            "physical_ml_var_deg2": evaluate(form, phys, trials=trials, rng=seed).var_deg2,
            "physical_eq10_var_deg2": evaluate(
                form, phys, trials=trials, rng=seed, estimator=Estimator.EQ10
            ).var_deg2,
        }
    return {
        "k_for_var_below_1": {
            name: {"sigma_m": s.sigma_m, "phi0_deg": s.phi0_deg, "k": s.smallest_k(1.0)}
            for name, s in sweeps.items()
        },
        "k_for_var_below_1_paper": {"53.8 cm": 7, "107.6 cm": 9},
        "xi_opt_deg": math.degrees(op2.xi_opt_rad or math.nan),
        "xi_opt_var_deg2": op2.monte_carlo.var_deg2,
        "op1_scaling_k7": scaled,
        "gain_psi_opt_over_psi0_uniform_53.8": dict(zip(map(str, low.ks), gain, strict=True)),
        "high_noise_psi_opt_deg": dict(zip(map(str, high.ks), high.psi_opt_deg().tolist(), strict=True)),
        "physical_noise_trf": physical,
    }


def _write_sweep_csv(path: Path, s: Sweep) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["K", "psi_deg", "var_deg2", "var_se_deg2"])
        for i, K in enumerate(s.ks):
            for j, p in enumerate(s.psi_deg):
                w.writerow([K, f"{p:g}", f"{s.var_deg2[i, j]:.6g}", f"{s.se_deg2[i, j]:.3g}"])


def _plot_sweep(path: Path, s: Sweep, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5))
    cmap = plt.get_cmap("viridis")
    for i, K in enumerate(s.ks):
        ax.semilogy(s.psi_deg, s.var_deg2[i], color=cmap(i / max(len(s.ks) - 1, 1)), label=f"K = {K}")
        j = int(np.argmin(s.var_deg2[i]))
        ax.plot(s.psi_deg[j], s.var_deg2[i, j], "o", color=cmap(i / max(len(s.ks) - 1, 1)), ms=4)
    ax.axhline(1.0, color="grey", ls=":", lw=1)
    ax.set_xlabel("ψ (degrees)")
    ax.set_ylabel("var[φ̂0] (deg²)")
    phi = "φ0 uniform" if s.phi0_deg is None else f"φ0 = {s.phi0_deg:g}°"
    ax.set_title(f"{title}: c·σn = {100 * s.sigma_m:.1f} cm, {phi}, {s.trials:,} trials per point")
    ax.set_ylim(max(float(s.var_deg2.min()) / 2, 1e-3), 1e4)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(ncol=2, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_trf_vs_drf(path: Path, rows: list[TrfVsDrf], sigma_m: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = [r.p for r in rows]
    fig, ax = plt.subplots(figsize=(7, 5))
    ax.semilogy(p, [r.trf_var_deg2 for r in rows], "o-", label="TRF, p stops (radial, quadrature)")
    ax.semilogy(p, [r.trf_analytic_deg2 for r in rows], "k:", label="TRF analytic σ²/ΣL²")
    ax.semilogy(p, [r.drf_opt_var_deg2 for r in rows], "s-", label="DRF, 2p stops, ψ_opt")
    ax.semilogy(p, [r.drf_psi0_var_deg2 for r in rows], "^--", label="DRF, 2p stops, ψ = 0")
    ax.set_xlabel("p")
    ax.set_ylabel("var[φ̂0] (deg²)")
    ax.set_title(f"Fig. 3(a): c·σn = {100 * sigma_m:.1f} cm, φ0 uniform")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_figures(
    out_dir: Path,
    *,
    trials: int = 100_000,
    seed: int = 2,
    progress: Progress | None = None,
    with_claims: bool = True,
    workers: int | None = None,
) -> dict[str, object]:
    """Write Fig. 2, Fig. 3(a), Fig. 3(b) (PNG + CSV), the fixed-φ0 variants, and summary.json (with the
    claims table when ``with_claims``). The 44 sweep rows run in-process unless ``workers`` says more."""
    out_dir.mkdir(parents=True, exist_ok=True)
    sweeps = sweeps_parallel(
        {
            "uniform-53.8": (PAPER.sigma_m, None),
            "uniform-107.6": (PAPER.sigma_high_m, None),
            "phi0=0-53.8": (PAPER.sigma_m, 0.0),
            "phi0=0-107.6": (PAPER.sigma_high_m, 0.0),
        },
        trials=trials,
        seed=seed,
        progress=progress,
        workers=workers,
    )
    files = {
        "fig2": ("uniform-53.8", "Fig. 2"),
        "fig3b": ("uniform-107.6", "Fig. 3(b)"),
        "fig2-phi0-0": ("phi0=0-53.8", "Fig. 2"),
        "fig3b-phi0-0": ("phi0=0-107.6", "Fig. 3(b)"),
    }
    for stem, (key, title) in files.items():
        _write_sweep_csv(out_dir / f"{stem}.csv", sweeps[key])
        _plot_sweep(out_dir / f"{stem}.png", sweeps[key], title)
    rows = trf_vs_drf(sweeps["uniform-53.8"])
    with (out_dir / "fig3a.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(asdict(rows[0])))
        w.writeheader()
        for r in rows:
            w.writerow(asdict(r))
    _plot_trf_vs_drf(out_dir / "fig3a.png", rows, PAPER.sigma_m)
    summary: dict[str, object] = {
        "trials_per_point": trials,
        "seed": seed,
        "per_k": {
            name: {
                "K": list(s.ks),
                "psi_opt_deg": s.psi_opt_deg().tolist(),
                "min_var_deg2": s.min_var_deg2().tolist(),
                "var_psi0_deg2": s.at_psi(0.0).tolist(),
            }
            for name, s in sweeps.items()
        },
        "fig3a": [asdict(r) for r in rows],
    }
    if with_claims:
        summary["claims"] = claims(sweeps)
        summary["claims_table"] = [list(r) for r in claims_table(summary)]
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def claims_table(summary: dict[str, object]) -> list[tuple[str, str, str, str]]:
    """(claim, paper, ours, verdict) rows from a :func:`write_figures` summary, as docs/reproduction.md
    reads them; a verdict is "agrees" or "differs", never softened."""
    c: Any = summary["claims"]
    rows: list[tuple[str, str, str, str]] = []
    k = c["k_for_var_below_1"]
    for sigma, paper in (("53.8", 7), ("107.6", 9)):
        ours, fixed = k[f"uniform-{sigma}"]["k"], k[f"phi0=0-{sigma}"]["k"]
        verdict = "agrees" if ours == paper else "differs"
        rows.append(
            (
                f"K for var < 1 deg², c·σn = {sigma} cm",
                str(paper),
                f"{ours} (uniform φ0); {fixed} (φ0 = 0°)",
                verdict,
            )
        )
    xi = float(c["xi_opt_deg"])
    rows.append(
        ("OP-2: ξ_opt = ±90°", "90°", f"{xi:.1f}°", "agrees" if abs(abs(xi) - 90.0) <= 2.0 else "differs")
    )
    fig3a: Any = summary["fig3a"]
    better = [r["p"] for r in fig3a if r["p"] >= 2 and r["trf_var_deg2"] < r["drf_opt_var_deg2"]]
    p3 = next(r for r in fig3a if r["p"] == 3)
    rows.append(
        (
            "TRF better than DRF at equal measurements (Fig. 3a)",
            "significantly better",
            f"p = 3: TRF {p3['trf_var_deg2']:.3f} vs DRF(ψ_opt) {p3['drf_opt_var_deg2']:.3f} deg²; "
            + (
                f"the TRF wins at p = {', '.join(map(str, better))}" if better else "the TRF wins at no p ≥ 2"
            ),
            "agrees" if len(better) == len([r for r in fig3a if r["p"] >= 2]) else "differs",
        )
    )
    gain = c["gain_psi_opt_over_psi0_uniform_53.8"]
    rows.append(
        (
            "ψ_opt has significantly lower variance than ψ = 0",
            "yes",
            f"var(ψ=0)/var(ψ_opt): ×{gain['4']:.2f} (K=4), ×{gain['7']:.2f} (K=7), ×{gain['12']:.2f} (K=12)",
            "agrees" if all(gain[str(K)] > 1.1 for K in range(4, 13)) else "differs",
        )
    )
    k7 = [v["psi_opt_deg"] for name, v in c["op1_scaling_k7"].items() if not name.startswith("K=3")]
    spread = max(k7) - min(k7)
    rows.append(
        (
            "OP-1 depends only on d/L0 (σ fixed)",
            "yes",
            f"ψ_opt at K = 7 over L0 = d = 10.7…42.8 m: spread {spread:.1f}°",
            "agrees" if spread <= 1.0 else "differs",
        )
    )
    rel = [abs(r["trf_var_deg2"] / r["trf_analytic_deg2"] - 1.0) for r in fig3a if r["p"] >= 2]
    rows.append(
        (
            "var[Â0] = 2c²σn²/ΣL²(k) for the TRF (eq. 10)",
            "yes",
            f"MC vs analytic within {100 * max(rel):.1f} % for p ≥ 2",
            "agrees" if max(rel) <= 0.02 else "differs",
        )
    )
    return rows
