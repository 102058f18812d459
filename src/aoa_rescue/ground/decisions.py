"""The ground's in-flight decisions as pure functions of what they rest on, so that a store replays them.

Termination (``fusion.termination.check_target``) and re-planning (``science.adaptive``) after stop k
depend only on the team's reports held when the decision was made, the scenario and, for a re-plan, the
explorers' stops as flown and as still planned. The collector holds its reports in the order the store
wrote them, so "the store's first n reports" is exactly what the ground held. :class:`Decision` keeps n,
those stops and the outcome (store meta ``decision/<team>/<stop>/<kind>``); :func:`replay` recomputes the
outcome from them and says whether it is the same.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aoa_rescue.fusion.team import StopData, estimate_stops, stop_data
from aoa_rescue.fusion.termination import Termination, check_target
from aoa_rescue.plan.missions.kinematics import Kinematics, leg_time_table
from aoa_rescue.plan.scenario import TeamConfig
from aoa_rescue.report import ToaReport
from aoa_rescue.science.adaptive import replan_stops, stops_to_target

__all__ = ["Decision", "Design", "design", "replay", "team_stops", "terminate"]

META_PREFIX = "decision/"


def team_stops(cfg: TeamConfig, reports: Sequence[ToaReport], last: int) -> list[StopData]:
    """The team's averaged stops up to stop ``last`` (0-based) from ``reports``."""
    return [d for d in stop_data(cfg, [r for r in reports if r.team == cfg.name]) if d.stop <= last]


def terminate(cfg: TeamConfig, reports: Sequence[ToaReport], k: int, target_deg: float) -> Termination:
    """The termination rule's verdict after stop ``k`` (0-based) on ``reports``."""
    return check_target(cfg, team_stops(cfg, reports, k), target_deg)


@dataclass(frozen=True)
class Design:
    """A re-plan: the estimate it rests on, the noise the data show, and the remaining stops (R, M, 2)
    in the team's frame. ``extended`` stops beyond the plan were added because, at the measured noise,
    the planned ones would not meet the target; ``short`` says even the most allowed would not."""

    bearing_deg: float
    std_deg: float
    ambiguous: bool
    sigma_hat_m: float
    stops_en_m: NDArray[np.float64]
    extended: int = 0
    short: bool = False


def design(
    cfg: TeamConfig,
    reports: Sequence[ToaReport],
    k: int,
    here_en_m: NDArray[np.float64],
    planned_en_m: NDArray[np.float64],
    target_deg: float | None,
    max_stops: int,
    fixed_en_m: NDArray[np.float64] | None = None,
) -> Design | None:
    """The stops to design after the data of stops 0…k (None while there is no bearing yet).

        ``fixed_en_m`` (F, M, 2): stops after k already committed (the one being flown stays as planned);
        the design starts after them. ``here_en_m`` (M, 2): where the explorers are when the first designed
        stop begins (the last fixed stop, or stop k); ``planned_en_m`` (R, M, 2): the stops still planned
        after the fixed ones (flown as they are while the bearing is ambiguous, except the first, which is
    placed to tell the bearing from its mirror). Each designed stop keeps
        its radius on the plan's schedule and gets the direction of most information per second
        (``science.adaptive.replan_stops``). With a target, and a one-pulse noise in the pulses' scatter
        larger than the team's ``dtoa_sigma_m``, the plan is extended (up to ``max_stops`` stops in all) to
        as many stops as the target needs at that noise (``science.adaptive.stops_to_target``), rather than
        ending short of it."""
    M = here_en_m.shape[0]
    fixed = np.zeros((0, M, 2)) if fixed_en_m is None else np.asarray(fixed_en_m, dtype=np.float64)
    data = team_stops(cfg, reports, k)
    est = estimate_stops(cfg, data)
    if est.status.value != "estimate":
        return None
    dof = sum(d.scatter_dof for d in data)
    sigma_hat = math.sqrt(sum(d.scatter_m2 for d in data) / dof) if dof else math.nan
    start = k + 1 + len(fixed)  # the first designed stop
    R = len(planned_en_m)
    total = R
    if target_deg is not None and not est.ambiguous and dof and sigma_hat > cfg.dtoa_sigma_m:
        total = max(R, max_stops - start)
    radii = np.array([cfg.radius_m + j * cfg.step_m for j in range(start, start + total)])
    static = np.zeros((total, M, 2))
    static[:R] = planned_en_m
    legs = leg_time_table(Kinematics.of(cfg))
    new = replan_stops(
        est.phi_rad, est.std_deg, est.ambiguous, here_en_m, radii, static, cfg.hover_s, legs,
        est.mirror_phi_rad if est.ambiguous else math.nan,
    )  # fmt: skip
    extended, short = 0, False
    if total > R:
        full = [d for d in data if len(d.explorers) == M]  # a stop some explorer missed adds nothing here
        heard = [min(len(p) for p in d.pulses) for d in full] or [1]
        typical = int(np.median(heard))
        flown = np.concatenate([np.array([d.positions_m for d in full]).reshape(-1, M, 2), fixed])
        need = stops_to_target(
            flown, heard[: len(full)] + [typical] * len(fixed), new, typical, est.phi_rad, sigma_hat,
            target_deg or math.inf, dof + len(fixed) * M * max(typical - 1, 0),
            cfg.gnss_sigma_m, cfg.clock_offset_sigma_m, cfg.timing_sigma_ns, cfg.pulse_period_s,
        )  # fmt: skip
        short = need is None
        extended = max((total if need is None else need) - R, 0)
        new = new[: R + extended]
    return Design(est.bearing_deg, est.std_deg, est.ambiguous, sigma_hat, new, extended, short)


@dataclass(frozen=True)
class Decision:
    """One decision as the store keeps it: what it rested on and what it gave."""

    kind: str  # "termination" | "replan"
    team: str
    stop: int  # after this stop, 0-based
    reports: int  # the store's first n reports
    target_deg: float | None = None
    here_en_m: list[list[float]] = field(default_factory=list)
    planned_en_m: list[list[list[float]]] = field(default_factory=list)
    max_stops: int = 0
    outcome: dict[str, Any] = field(default_factory=dict)
    fixed_en_m: list[list[list[float]]] = field(default_factory=list)  # committed stops before the design

    @property
    def key(self) -> str:
        """Its store meta key."""
        return f"{META_PREFIX}{self.team}/{self.stop + 1}/{self.kind}"

    def to_json(self) -> str:
        """As stored."""
        return json.dumps(self.__dict__, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Decision:
        """From the store (``ValueError`` when it is not one)."""
        try:
            return cls(**json.loads(text))
        except TypeError as exc:
            raise ValueError(f"not a decision record: {exc}") from None


def termination_outcome(t: Termination) -> dict[str, Any]:
    """What a termination verdict stores (rounded as replay compares it)."""
    return {"met": t.met, "half_deg": _r(t.half_deg), "dof": _r(t.dof)}


def design_outcome(d: Design | None) -> dict[str, Any]:
    """What a re-plan design stores."""
    if d is None:
        return {"bearing_deg": None}
    return {
        "bearing_deg": _r(d.bearing_deg),
        "std_deg": _r(d.std_deg),
        "ambiguous": d.ambiguous,
        "stops_en_m": np.round(d.stops_en_m, 3).tolist(),
        "extended": d.extended,
        "short": d.short,
    }


def _r(x: float) -> float | None:
    return round(x, 6) if math.isfinite(x) else None


def replay(cfg: TeamConfig, dec: Decision, reports: Sequence[ToaReport]) -> dict[str, Any]:
    """The outcome ``dec`` gives when recomputed from the store's ``reports`` (all of them, in order)."""
    held = reports[: dec.reports]
    if dec.kind == "termination":
        assert dec.target_deg is not None
        return termination_outcome(terminate(cfg, held, dec.stop, dec.target_deg))
    d = design(
        cfg,
        held,
        dec.stop,
        np.array(dec.here_en_m, dtype=np.float64),
        np.array(dec.planned_en_m, dtype=np.float64).reshape(-1, len(dec.here_en_m), 2),
        dec.target_deg,
        dec.max_stops,
        np.array(dec.fixed_en_m, dtype=np.float64).reshape(-1, len(dec.here_en_m), 2),
    )
    return design_outcome(d)


def same(recorded: dict[str, Any], replayed: dict[str, Any]) -> bool:
    """The replayed outcome is the recorded one (the keys both carry; what came of the upload is not
    recomputed)."""
    return all(replayed[k] == recorded.get(k) for k in replayed)
