"""Trajectory design: the paper's OP-1 and OP-2, a CRLB designer, the smallest K, and M > 3 robots.

Each designer returns a :class:`DesignResult`: the formation, the design variable, the predicted σ from
the Cramér–Rao bound, a Monte-Carlo check of the exact ML estimator (the judge), and diagnostics.

Why the isotropic design is optimal for an unknown bearing: with S = PᵀC⁻¹P (paper noise: PᵀP/σ²) the
φ0-averaged CRLB is 1/√det S (:func:`.estimators.crlb_uniform`), and by AM–GM √det S ≤ tr S / 2 with
equality iff S is isotropic, i.e. Σ L_k² e^{j2θ_k} = 0. tr S = Σ L_k²/σ², and an ER that starts at L0 and
steps d can be no farther than L0 + k·d at stop k; radial steps reach it. So n ≥ 2 ERs spaced π/n and
stepping outwards (:func:`.formation.isotropic`, the TRF for n = 2) minimise the averaged CRLB; with one
ER isotropy is impossible for radial steps (collinear), which is why the DRF needs ψ.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize, minimize_scalar

from aoa_rescue.science import _checks
from aoa_rescue.science.estimators import crlb, crlb_uniform, fisher_matrix
from aoa_rescue.science.formation import Formation, drf, isotropic, opposed, pair, trf
from aoa_rescue.science.measurement import NoiseModel
from aoa_rescue.science.montecarlo import MonteCarloResult, evaluate

__all__ = [
    "DesignResult",
    "DesignStatus",
    "ProgressCallback",
    "crlb_design",
    "isotropic_design",
    "op1",
    "op1_full",
    "op2",
    "opposed_design",
    "smallest_k",
    "trf_design",
]

_HALF_PI = math.pi / 2.0
ProgressCallback = Callable[[int, float, float], bool]
"""``callback(iteration, x_deg, objective)``; return True to stop the search early."""


class DesignStatus(enum.Enum):
    """Why a design search stopped; one enum for every designer."""

    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    STOPPED_BY_CALLBACK = "stopped_by_callback"
    TARGET_UNREACHABLE = "target_unreachable"
    ANALYTIC = "analytic"  # closed-form optimum, no search


@dataclass(frozen=True)
class DesignResult:
    """A designed trajectory with its predicted and simulated accuracy.

    Attributes:
        formation: the designed stops.
        psi_opt_rad: the constant ψ of a DRF design (None for other formations).
        xi_opt_rad: the ER separation ξ of an OP-2 design (else None).
        crlb_deg2: CRLB on φ0, deg²: at the fixed φ0 of the design, or averaged over a uniform φ0.
        monte_carlo: the Monte-Carlo check of the exact ML estimator at the design.
        status, message: why the search stopped.
        nit: search iterations; nfev: objective evaluations (Monte-Carlo runs or CRLB evaluations).
        psi_se_deg: spread (standard deviation) of ψ_opt over independent seeds, when measured.
        min_snr: √(smallest eigenvalue of S): how well the weakest direction is seen, in noise units;
            small values mean mirror ambiguity that the CRLB does not show.
    """

    formation: Formation
    psi_opt_rad: float | None
    xi_opt_rad: float | None
    crlb_deg2: float
    monte_carlo: MonteCarloResult
    status: DesignStatus
    message: str
    nit: int
    nfev: int
    psi_se_deg: float | None
    min_snr: float

    @property
    def success(self) -> bool:
        """True unless the search ran out of iterations or the target cannot be met."""
        return self.status in (
            DesignStatus.CONVERGED,
            DesignStatus.ANALYTIC,
            DesignStatus.STOPPED_BY_CALLBACK,
        )

    @property
    def predicted_std_deg(self) -> float:
        """√CRLB, degrees."""
        return math.sqrt(self.crlb_deg2)

    @property
    def psi_opt_deg(self) -> float | None:
        """ψ_opt in degrees, or None."""
        return None if self.psi_opt_rad is None else math.degrees(self.psi_opt_rad)


@dataclass(frozen=True)
class _Climb:
    x: float
    fx: float
    nit: int
    nfev: int
    status: DesignStatus


def _hill_climb(
    f: Callable[[float], float],
    x0: float,
    lo: float,
    hi: float,
    step0: float,
    step_min: float,
    max_iter: int = 200,
    callback: ProgressCallback | None = None,
) -> _Climb:
    """Hill climbing (the paper's [17]) on a bounded 1-D objective: move while a neighbour improves,
    halve the step when neither does, stop below ``step_min``. Evaluations are memoised."""
    cache: dict[float, float] = {}

    def ev(x: float) -> float:
        key = round(min(max(x, lo), hi), 9)
        if key not in cache:
            cache[key] = f(key)
        return cache[key]

    x, fx, step = min(max(x0, lo), hi), ev(x0), step0
    for nit in range(1, max_iter + 1):
        cand = [(ev(x + s), x + s) for s in (-step, step) if lo <= x + s <= hi]
        best = min(cand, default=(math.inf, x))
        if best[0] < fx:
            fx, x = best[0], round(best[1], 9)
        else:
            step /= 2.0
        if callback is not None and callback(nit, math.degrees(x), fx):
            return _Climb(x, fx, nit, len(cache), DesignStatus.STOPPED_BY_CALLBACK)
        if step < step_min:
            return _Climb(x, fx, nit, len(cache), DesignStatus.CONVERGED)
    return _Climb(x, fx, max_iter, len(cache), DesignStatus.MAX_ITERATIONS)


def _crlb_deg2(formation: Formation, noise: NoiseModel, phi0_rad: float | None) -> float:
    v = crlb_uniform(formation, noise) if phi0_rad is None else float(crlb(formation, noise, phi0_rad))
    return math.degrees(math.sqrt(v)) ** 2 if math.isfinite(v) else math.inf


def _min_snr(formation: Formation, noise: NoiseModel) -> float:
    return float(math.sqrt(max(np.linalg.eigvalsh(fisher_matrix(formation, noise))[0], 0.0)))


def _result(
    formation: Formation,
    noise: NoiseModel,
    phi0_rad: float | None,
    mc: MonteCarloResult,
    status: DesignStatus,
    message: str,
    *,
    nit: int = 0,
    nfev: int = 0,
    psi_rad: float | None = None,
    xi_rad: float | None = None,
    psi_se_deg: float | None = None,
) -> DesignResult:
    return DesignResult(
        formation=formation,
        psi_opt_rad=psi_rad,
        xi_opt_rad=xi_rad,
        crlb_deg2=_crlb_deg2(formation, noise, phi0_rad),
        monte_carlo=mc,
        status=status,
        message=message,
        nit=nit,
        nfev=nfev,
        psi_se_deg=psi_se_deg,
        min_snr=_min_snr(formation, noise),
    )


def op1(
    radius_m: float,
    step_m: float,
    stops: int,
    noise: NoiseModel,
    *,
    seed: int,
    trials: int = 100_000,
    phi0_rad: float | None = None,
    psi0_rad: float = 0.0,
    repeats: int = 1,
    callback: ProgressCallback | None = None,
) -> DesignResult:
    """OP-1 (eq. 5) as in the paper: hill climbing on one ψ over the Monte-Carlo variance of the ML.

    All ψ of one climb share the same random draws (common random numbers), which makes the variance
    curve smooth in ψ. With ``repeats`` > 1 the climb is repeated with independent seeds and the spread
    of ψ_opt is reported as ``psi_se_deg``; the design is the one of the first seed.
    """
    _checks.count("stops", stops, minimum=2)
    _checks.count("repeats", repeats)

    def climb(s: int, cb: ProgressCallback | None) -> _Climb:
        def objective(psi: float) -> float:
            return evaluate(
                drf(radius_m, step_m, stops, psi), noise, trials=trials, rng=s, phi0_rad=phi0_rad
            ).var_deg2

        return _hill_climb(
            objective, psi0_rad, -_HALF_PI, _HALF_PI, math.radians(8.0), math.radians(0.25), callback=cb
        )

    first = climb(seed, callback)
    psis = [first.x] + [climb(seed + 1000 * r, None).x for r in range(1, repeats)]
    spread = float(np.degrees(np.std(psis, ddof=1))) if repeats > 1 else None
    form = drf(radius_m, step_m, stops, first.x)
    mc = evaluate(
        form, noise, trials=trials, rng=seed + 1, phi0_rad=phi0_rad
    )  # fresh draws: no selection bias
    msg = f"hill climbing on ψ over the Monte-Carlo variance: ψ_opt = {math.degrees(first.x):.2f}°"
    return _result(
        form,
        noise,
        phi0_rad,
        mc,
        first.status,
        msg,
        nit=first.nit,
        nfev=first.nfev,
        psi_rad=first.x,
        psi_se_deg=spread,
    )


def op1_full(
    radius_m: float,
    step_m: float,
    stops: int,
    noise: NoiseModel,
    *,
    seed: int,
    trials: int = 100_000,
    phi0_rad: float | None = None,
    sweeps: int = 3,
) -> DesignResult:
    """OP-1 over the full (K − 1)-dimensional Ψ: coordinate-wise hill climbing from the 1-D optimum."""
    start = op1(radius_m, step_m, stops, noise, seed=seed, trials=trials, phi0_rad=phi0_rad)
    assert start.psi_opt_rad is not None
    psi = np.full(stops - 1, start.psi_opt_rad)
    nit, nfev = start.nit, start.nfev

    def objective_at(i: int) -> Callable[[float], float]:
        def f(x: float) -> float:
            trial = psi.copy()
            trial[i] = x
            form = drf(radius_m, step_m, stops, trial)
            return evaluate(form, noise, trials=trials, rng=seed, phi0_rad=phi0_rad).var_deg2

        return f

    status = DesignStatus.MAX_ITERATIONS
    for _ in range(sweeps):
        before = psi.copy()
        for i in range(stops - 1):
            c = _hill_climb(
                objective_at(i), float(psi[i]), -_HALF_PI, _HALF_PI, math.radians(4.0), math.radians(0.5)
            )
            psi[i] = c.x
            nit += c.nit
            nfev += c.nfev
        if np.max(np.abs(psi - before)) < math.radians(0.5):
            status = DesignStatus.CONVERGED
            break
    form = drf(radius_m, step_m, stops, psi)
    mc = evaluate(form, noise, trials=trials, rng=seed + 1, phi0_rad=phi0_rad)
    msg = (
        "coordinate hill climbing over Ψ from the OP-1 optimum: Ψ = "
        + ", ".join(f"{d:.1f}" for d in np.degrees(psi))
        + "°"
    )
    return _result(form, noise, phi0_rad, mc, status, msg, nit=nit, nfev=nfev)


def op2(
    radius_m: float,
    noise: NoiseModel,
    *,
    seed: int,
    trials: int = 200_000,
    xi0_rad: float = math.radians(30.0),
    callback: ProgressCallback | None = None,
) -> DesignResult:
    """OP-2 (eq. 6): the separation ξ of two ERs on one circle at K = 1 that minimises the ML variance.

    φ0 is drawn uniformly (with a fixed φ0 the optimum ξ depends on it). ξ and −ξ are mirror images, so
    the search runs over ξ ∈ [0, π].
    """

    def objective(xi: float) -> float:
        return evaluate(pair(radius_m, xi), noise, trials=trials, rng=seed).var_deg2

    c = _hill_climb(
        objective, xi0_rad, 0.0, math.pi, math.radians(16.0), math.radians(0.25), callback=callback
    )
    form = pair(radius_m, c.x)
    mc = evaluate(form, noise, trials=trials, rng=seed + 1)
    return _result(
        form,
        noise,
        None,
        mc,
        c.status,
        f"hill climbing on ξ: ξ_opt = {math.degrees(c.x):.2f}°",
        nit=c.nit,
        nfev=c.nfev,
        xi_rad=c.x,
    )


def crlb_design(
    radius_m: float,
    step_m: float,
    stops: int,
    noise: NoiseModel,
    *,
    seed: int,
    trials: int = 100_000,
    phi0_rad: float | None = None,
    full: bool = False,
    guard_snr: float = 5.0,
) -> DesignResult:
    """DRF design without Monte Carlo: minimise the CRLB (averaged over φ0 unless ``phi0_rad`` is given).

    The CRLB is local and blind to the mirror ambiguity of nearly collinear stops, so the search keeps
    √s_min ≥ ``guard_snr`` (a penalty outside): the mirror image of φ0 then lies ≥ 2·guard noise σ away
    in the data, and a flip (an error of up to 180°) has probability ≤ Q(guard). At 5, Q ≈ 3e-7.
    ``full=True`` optimises all K − 1 angles (L-BFGS-B from the best constant ψ). The Monte-Carlo check
    of the result is the judge.
    """
    K = _checks.count("stops", stops, minimum=2)
    _checks.non_negative("guard_snr", guard_snr)
    nfev = 0

    def objective(psi: NDArray[np.float64] | float) -> float:
        nonlocal nfev
        nfev += 1
        form = drf(radius_m, step_m, K, np.clip(psi, -_HALF_PI, _HALF_PI))
        v = _crlb_deg2(form, noise, phi0_rad)
        short = max(guard_snr - _min_snr(form, noise), 0.0)
        return math.log(v) + 10.0 * short**2 if math.isfinite(v) else 1e6 + 10.0 * short**2

    grid = np.radians(np.arange(-90.0, 90.5, 1.0))
    values = [objective(p) for p in grid]
    x0 = float(grid[int(np.argmin(values))])
    res = minimize_scalar(
        objective,
        bounds=(max(x0 - 0.02, -_HALF_PI), min(x0 + 0.02, _HALF_PI)),
        method="bounded",
        options={"xatol": 1e-6},
    )
    psi_scalar = float(res.x)
    nit = int(res.nit) + 1
    if full and K > 2:
        res_full = minimize(
            lambda v: objective(v),
            np.full(K - 1, psi_scalar),
            method="L-BFGS-B",
            bounds=[(-_HALF_PI, _HALF_PI)] * (K - 1),
        )
        psi: NDArray[np.float64] | float = np.asarray(res_full.x)
        nit += int(res_full.nit)
        status = DesignStatus.CONVERGED if res_full.success else DesignStatus.MAX_ITERATIONS
    else:
        psi = psi_scalar
        status = DesignStatus.CONVERGED if res.success else DesignStatus.MAX_ITERATIONS
    form = drf(radius_m, step_m, K, psi)
    mc = evaluate(form, noise, trials=trials, rng=seed, phi0_rad=phi0_rad)
    guard_active = _min_snr(form, noise) < guard_snr + 1e-6
    msg = (
        "CRLB minimised"
        + (" over the full Ψ" if full else f": ψ = {math.degrees(psi_scalar):.2f}°")
        + ("; the mirror guard is active" if guard_active else "")
    )
    return _result(
        form,
        noise,
        phi0_rad,
        mc,
        status,
        msg,
        nit=nit,
        nfev=nfev,
        psi_rad=None if full and K > 2 else psi_scalar,
    )


def trf_design(
    radius_m: float,
    step_m: float,
    stops: int,
    noise: NoiseModel,
    *,
    seed: int,
    trials: int = 100_000,
    phi0_rad: float | None = None,
) -> DesignResult:
    """The paper's quadrature TRF with radial steps (ψ = π/2, which maximises Σ L² in eq. 10)."""
    return _checked_analytic(
        trf(radius_m, step_m, stops), noise, seed, trials, phi0_rad, "quadrature formation, radial steps"
    )


def opposed_design(
    radius_m: float,
    step_m: float,
    stops: int,
    noise: NoiseModel,
    *,
    seed: int,
    trials: int = 100_000,
    phi0_rad: float | None = None,
) -> DesignResult:
    """Two ERs opposite each other, the axis turning 90° a stop (:func:`.formation.opposed`): the design
    whose bearing stays honest near the emitter (the range is orthogonal to it)."""
    if stops < 2:
        raise ValueError("the opposed design needs K ≥ 2: one stop is one line, which has a mirror bearing")
    return _checked_analytic(
        opposed(radius_m, step_m, stops),
        noise,
        seed,
        trials,
        phi0_rad,
        "opposed explorers, axis turning 90° a stop",
    )


def _checked_analytic(
    form: Formation, noise: NoiseModel, seed: int, trials: int, phi0_rad: float | None, message: str
) -> DesignResult:
    """A closed-form design's result with its seeded Monte-Carlo check."""
    mc = evaluate(form, noise, trials=trials, rng=seed, phi0_rad=phi0_rad)
    return _result(form, noise, phi0_rad, mc, DesignStatus.ANALYTIC, message)


def isotropic_design(
    radius_m: float,
    step_m: float,
    stops: int,
    explorers: int,
    noise: NoiseModel,
    *,
    seed: int,
    trials: int = 100_000,
    phi0_rad: float | None = None,
) -> DesignResult:
    """n ≥ 2 ERs spaced π/n with radial steps: optimal for the φ0-averaged CRLB (module docstring)."""
    form = isotropic(radius_m, step_m, stops, explorers)
    mc = evaluate(form, noise, trials=trials, rng=seed, phi0_rad=phi0_rad)
    return _result(
        form,
        noise,
        phi0_rad,
        mc,
        DesignStatus.ANALYTIC,
        f"{explorers} explorers spaced {180.0 / explorers:.1f}°, radial steps",
    )


def smallest_k(
    formation: str,
    radius_m: float,
    step_m: float,
    noise: NoiseModel,
    target_std_deg: float,
    *,
    seed: int,
    trials: int = 100_000,
    phi0_rad: float | None = None,
    k_max: int = 40,
    callback: ProgressCallback | None = None,
) -> DesignResult:
    """The smallest K whose designed trajectory meets ``target_std_deg`` in the Monte-Carlo check.

    ``formation`` is ``"drf"`` (OP-1 at every K) or ``"trf"``. K is accepted when the Monte-Carlo
    variance is at most target² (the point estimate; its standard error is in the result). If no
    K ≤ ``k_max`` meets it, the K = k_max design is returned with status TARGET_UNREACHABLE.
    """
    target = _checks.positive("target_std_deg", target_std_deg)
    if formation not in ("drf", "trf"):
        raise ValueError(f"formation must be 'drf' or 'trf', got {formation!r}")
    k_min = 2 if formation == "drf" else 1
    best: DesignResult | None = None
    for K in range(k_min, _checks.count("k_max", k_max, minimum=k_min) + 1):
        if formation == "trf":
            best = trf_design(radius_m, step_m, K, noise, seed=seed, trials=trials, phi0_rad=phi0_rad)
        else:
            bound = _crlb_deg2(drf(radius_m, step_m, K, math.radians(30.0)), noise, phi0_rad)
            if bound > 4.0 * target**2:  # hopeless even with a good ψ: skip the Monte-Carlo search
                continue
            best = op1(radius_m, step_m, K, noise, seed=seed, trials=trials, phi0_rad=phi0_rad)
        if callback is not None and callback(K, float(K), best.monte_carlo.var_deg2):
            break
        if best.monte_carlo.var_deg2 <= target**2:
            return _with_message(best, f"K = {K} is the smallest K with σ ≤ {target:g}°; {best.message}")
    if best is None:
        best = op1(radius_m, step_m, k_max, noise, seed=seed, trials=trials, phi0_rad=phi0_rad)
    return DesignResult(
        **{
            **best.__dict__,
            "status": DesignStatus.TARGET_UNREACHABLE,
            "message": f"no K ≤ {k_max} reaches σ ≤ {target:g}°",
        }
    )


def _with_message(result: DesignResult, message: str) -> DesignResult:
    return DesignResult(**{**result.__dict__, "message": message})
