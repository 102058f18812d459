"""One rooted exception hierarchy: the CLI turns any :class:`AoaRescueError` into one line per problem."""

from __future__ import annotations

__all__ = ["AoaRescueError", "EndpointError", "PlanError", "SafetyError", "SafetyViolation", "ScenarioError"]

from dataclasses import dataclass


class AoaRescueError(Exception):
    """Base of every error this package raises on purpose. ``lines()`` is what a user is shown."""

    def lines(self) -> list[str]:
        """One line per problem."""
        return [str(self)]


class ScenarioError(AoaRescueError):
    """A scenario file with bad values: every problem with its key path (``team[1].vehicles[2].sysid``)."""

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = list(problems)
        super().__init__(f"{source}: " + "; ".join(self.problems))

    def lines(self) -> list[str]:
        """``source: key.path: reason`` for each problem."""
        return [f"{self.source}: {p}" for p in self.problems]


class ArgumentError(AoaRescueError):
    """A command-line argument that names something the scenario does not have."""


class EndpointError(AoaRescueError):
    """A link address (scenario, command line) that is none of the forms ``endpoints`` parses."""


class PlanError(AoaRescueError):
    """A plan that cannot be built (for example, no K ≤ k_max meets the target accuracy)."""


@dataclass(frozen=True)
class SafetyViolation:
    """One broken safety rule: which vehicle, which mission item (None: the whole flight), which limit."""

    vehicle: str
    item: int | None
    limit: str
    message: str

    def __str__(self) -> str:
        where = f"{self.vehicle}" + ("" if self.item is None else f" item {self.item}")
        return f"{where}: {self.message} ({self.limit})"


class SafetyError(AoaRescueError):
    """Missions refused before anything is written or uploaded; carries every violation."""

    def __init__(self, violations: list[SafetyViolation]) -> None:
        self.violations = list(violations)
        super().__init__("; ".join(str(v) for v in self.violations))

    def lines(self) -> list[str]:
        """``safety: <violation>`` for each violation."""
        return [f"safety: {v}" for v in self.violations]
