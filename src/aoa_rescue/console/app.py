"""The operator console (textual): vehicles, estimates, the fix on a map, events; keys drive the operation.

It drives a :class:`~aoa_rescue.ground.service.Ground`, the same service ``aoa-rescue run`` uses, and only
renders its state. Laid out for 80×24 and the keyboard alone: u upload, s start, h hold, r return to
launch (the last three with a confirmation), m toggles the right panel between the estimates (bearing ± σ, the
95 % interval, σ after each stop against the plan's) and the map, x exports the fix, n accepts the next
team's suggested site (its files written) and d dismisses it, q quits.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import Counter
from collections.abc import Callable
from typing import ClassVar

from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.css.query import NoMatches
from textual.screen import ModalScreen
from textual.widgets import DataTable, Footer, Header, RichLog, Static

from aoa_rescue.console.canvas import compass, fix_map, rose_with_geometry
from aoa_rescue.console.panels import fix_lines, next_site_lines, team_lines
from aoa_rescue.errors import AoaRescueError
from aoa_rescue.ground.actions import ACTIONS, airborne, export_map, perform, question_for
from aoa_rescue.ground.service import Ground
from aoa_rescue.plan.scenario import LatLon, Role
from aoa_rescue.web.server import MapServer, WebConfig

__all__ = ["Confirm", "ConsoleApp"]


class Confirm(ModalScreen[bool]):
    """A yes/no question; y or Enter confirms, n or Escape cancels."""

    BINDINGS: ClassVar[list[Binding | tuple[str, str] | tuple[str, str, str]]] = [
        Binding("y", "answer(True)", "yes"),
        Binding("enter", "answer(True)", "yes", show=False),
        Binding("n", "answer(False)", "no"),
        Binding("escape", "answer(False)", "no", show=False),
    ]

    def __init__(self, question: str) -> None:
        super().__init__()
        self.question = question

    def compose(self) -> ComposeResult:
        yield Static(f"{self.question}\n\n[b]y[/b] yes    [b]n[/b] no", id="question")

    def action_answer(self, yes: bool) -> None:
        self.dismiss(yes)


COLUMNS = ("vehicle", "link", "mode", "arm", "alt", "bat", "stop", "rep", "agent")
# the agent's reason, in at most five characters (the event log has it whole when start waits for it)
_AGENT_SHORT = (
    ("no agent", "none"),
    ("agent offline", "off"),
    ("its mission (", "plan≠"),
    ("its mission has no stops", "nomis"),
    ("no mission", "nomis"),
    ("no GNSS", "nogps"),
    ("no position", "nopos"),
    ("receiver", "rx!"),
    ("outbox", "disk!"),
    ("not in an operation", "join?"),
)


def agent_cell(said: str) -> Text:
    """The vehicle's onboard agent as the console's ``agent`` column shows it: ``ok`` or a short red word."""
    if said == "ok":
        return Text("ok", style="green")
    short = next((word for start, word in _AGENT_SHORT if said.startswith(start)), said[:5])
    return Text(short, style="bold red")


class ConsoleApp(App[None]):
    """See the module docstring. ``make_ground`` builds the service once the app's event loop runs."""

    CSS = """
    #vehicles { width: 52; height: 1fr; }
    #right { width: 1fr; }
    #estimate { height: 1fr; }
    #events { height: 6; }
    #question { width: 50; height: 7; border: thick $warning; padding: 1 2; background: $surface; }
    Confirm { align: center middle; }
    """
    BINDINGS: ClassVar[list[Binding | tuple[str, str] | tuple[str, str, str]]] = [
        Binding("u", "upload", "Upload"),
        Binding("s", "start", "Start"),
        Binding("h", "hold", "Hold"),
        Binding("r", "rtl", "RTL all"),
        Binding("m", "toggle_map", "Map"),
        Binding("x", "export", "Export fix"),
        Binding("n", "accept_site", "Next site", show=False),
        Binding("d", "dismiss_site", "Dismiss site", show=False),
        Binding("q", "quit", "Quit"),
    ]

    def __init__(
        self,
        make_ground: Callable[[], Ground],
        operator: LatLon | None = None,
        web: WebConfig | None = None,
    ) -> None:
        super().__init__()
        self.make_ground = make_ground
        self.operator = operator
        self.web = web  # also serve the map page from the same ground service
        self.page: MapServer | None = None
        self.ground: Ground | None = None
        self.busy = False
        self.show_map = False
        self._seen_events = 0
        self._ground_ready = asyncio.Event()

    def compose(self) -> ComposeResult:
        yield Header(show_clock=True)
        with Horizontal():
            yield DataTable(id="vehicles", cursor_type="none", zebra_stripes=True)
            with Vertical(id="right"):
                yield Static("starting…", id="estimate")
        yield RichLog(id="events", wrap=True, markup=False)
        yield Footer()

    async def on_mount(self) -> None:
        self.title = "aoa-rescue"
        table = self.query_one("#vehicles", DataTable)
        for col in COLUMNS:
            table.add_column(col, key=col)
        self.run_worker(self._serve(), exclusive=True, name="ground")
        self.set_interval(0.25, self.refresh_panels)

    async def _serve(self) -> None:
        try:
            async with contextlib.AsyncExitStack() as stack:
                g = await stack.enter_async_context(self.make_ground())
                if self.web is not None:
                    self.page = await stack.enter_async_context(MapServer(g, self.web))
                self.ground = g
                self.sub_title = f"{g.scenario.name}: {len(g.jobs)} vehicles"
                self.refresh_panels()
                self._ground_ready.set()
                await asyncio.Event().wait()
        except AoaRescueError as exc:  # a safety refusal or a user error: every line in the log
            for line in exc.lines():
                self.query_one("#events", RichLog).write(Text(f"cannot start: {line}", style="bold red"))
            self._ground_ready.set()
        except Exception as exc:  # anything else at start-up: one line, never a traceback
            self.query_one("#events", RichLog).write(Text(f"cannot start: {exc}", style="bold red"))
            self._ground_ready.set()
        finally:  # cancelled before it was up: whoever waits must not wait forever
            self._ground_ready.set()

    async def wait_ready(self, timeout_s: float = 60.0) -> None:
        """For tests: until the ground station is up (or failed); TimeoutError after ``timeout_s``."""
        await asyncio.wait_for(self._ground_ready.wait(), timeout_s)

    # --- rendering -----------------------------------------------------------------------------------

    def _reports(self) -> Counter[tuple[str, str, int]]:
        g = self.ground
        if g is None or g.collector is None:
            return Counter()
        return Counter((r.team, r.vehicle, r.stop) for r in g.collector.reports)

    def refresh_panels(self) -> None:
        """Redraw every panel from the ground station's state."""
        g = self.ground
        if g is None:
            return
        try:
            self._vehicles(g)
            self._estimate(g)
            self._events(g)
        except NoMatches:  # the app is closing: its panels are already gone
            return

    def _vehicles(self, g: Ground) -> None:
        table = self.query_one("#vehicles", DataTable)
        now = time.monotonic()
        reports = self._reports()
        roles = {(t.name, v.name): v.role for t, v in g.scenario.all_vehicles()}
        # reports a vehicle made (its sequence numbers say so) that the ground has not got
        missing = {(x.team, x.vehicle): x.missing for x in g.gaps()} if g.collector is not None else {}
        for label, v in g.vehicles.items():
            silent = v.silent_s(now)
            if silent is None:
                link = Text("none", style="bold red")
            elif silent > v.lost_after_s():
                link = Text(f"LOST{silent:.0f}", style="bold white on red")
            else:
                link = Text(f"{silent:.1f}s", style="green")
            m = v.mission
            K = len(m.stop_items) if roles[(m.team, m.vehicle)] is Role.EXPLORER else g.planned[m.team]
            reached = v.stop()
            if roles[(m.team, m.vehicle)] is Role.EXPLORER:
                # one digit per stop (9 = nine or more); a stop reached with no report is red
                rep = Text()
                for k in range(K):
                    c = reports[(m.team, m.vehicle, k)]
                    rep.append(
                        str(min(c, 9)) if c or k < reached else "·",
                        style="bold white on red" if k < reached and c == 0 else "",
                    )
                stop = f"{reached}/{K}"
            else:
                rep = Text(str(reports[(m.team, m.vehicle, 0)]))
                stop = "hov" if reached else "–"
            if missing.get((m.team, m.vehicle)):
                rep.append(f"-{missing[(m.team, m.vehicle)]}", style="bold white on red")
            row = [
                f"{m.team}/{m.vehicle}",
                link,
                v.mode[:6],
                "yes" if v.armed else "no",
                "–" if v.alt_m is None else f"{v.alt_m:.0f}",
                "–" if v.battery_pct is None else f"{v.battery_pct}",
                stop,
                rep,
                agent_cell(g.commands.agent_says(v)),
            ]
            if label not in table.rows:
                table.add_row(*row, key=label)
            else:
                for col, value in zip(COLUMNS, row, strict=True):
                    table.update_cell(label, col, value)

    def _estimate(self, g: Ground) -> None:
        est = g.estimate
        lines = Text()
        plan = {
            tp.team.name: tp.std_by_stop_deg(g.pulses_heard(tp.team.name)) for tp in g.missions.plan.teams
        }
        next_site_lines(g.next_site, lines)
        if est is None:
            lines.append("no reports yet\n")
        for t in est.teams if est else ():
            team_lines(t, g.planned[t.team], lines)
            if t.status.value != "estimate":
                continue
            got = " ".join(
                f"{x:.2f}" if x is not None and math.isfinite(x) else "  – " for x in g.sigma_by_stop(t.team)
            )
            want = " ".join(f"{x:.2f}" if math.isfinite(x) else "  ∞ " for x in plan[t.team])
            lines.append(f" σ    {got}\n plan {want}\n", style="dim")
        fix = est.fix if est else None
        if fix is not None:
            fix_lines(fix, self.operator or g.scenario.teams[0].center, lines)
        first = est.teams[0] if est and est.teams and est.teams[0].status.value == "estimate" else None
        rose = compass(first.bearing_deg if first else None, first.std_deg if first else None)
        if self.show_map:
            geometry = rose_with_geometry(
                g.missions.plan.teams[0], first.bearing_deg if first else None, size=5
            )
            self.query_one("#estimate", Static).update(
                fix_map(g.scenario, est, width=29, height=5) + "\n" + geometry + "\n" + rose
            )
        else:
            self.query_one("#estimate", Static).update(lines)

    def action_toggle_map(self) -> None:
        """Switch the right panel between the estimates and the map."""
        self.show_map = not self.show_map
        self.refresh_panels()

    def _events(self, g: Ground) -> None:
        log = self.query_one("#events", RichLog)
        events = list(g.events)
        for e in events[
            self._seen_events :
        ]:  # three words: act now · may change the answer · for information
            word, style = {"error": ("error", "bold red"), "warning": ("warning", "yellow")}.get(
                e.level, ("note", "cyan" if e.text.startswith("withdrawn: ") else "")
            )
            log.write(Text(f"{word}: {e.text}", style=style))
        self._seen_events = len(events)

    # --- actions -------------------------------------------------------------------------------------

    def _run(self, what: str, job: Callable[[Ground], object]) -> None:
        g = self.ground
        if g is None or self.busy:
            self.notify(f"{what}: busy or not connected", severity="warning")
            return

        async def go() -> None:
            self.busy = True
            try:
                await job(g)  # type: ignore[misc]
            finally:
                self.busy = False
                self.refresh_panels()

        self.run_worker(go(), group="actions", name=what)

    def _confirmed(self, name: str) -> None:
        """Run action ``name`` after its question (``actions.question_for``), or at once when it has none."""
        question = question_for(self.ground, name) if self.ground is not None else ACTIONS[name].question

        def job(g: Ground) -> object:
            return perform(g, name, self.operator)

        if question is None:
            self._run(name, job)
        else:
            self.push_screen(Confirm(question), lambda yes: self._run(name, job) if yes else None)

    async def action_quit(self) -> None:
        """Quit; while vehicles fly, only after saying what quitting leaves flying (the collector stops
        with the console: their reports then wait in the outboxes until a ground collects them)."""
        flying = airborne(self.ground) if self.ground is not None else []
        if not flying:
            self.exit()
            return
        question = (
            f"{len(flying)} vehicle(s) airborne: they fly on, and their reports wait onboard until a ground "
            "station collects them. Quit?"
        )
        self.push_screen(Confirm(question), lambda yes: self.exit() if yes else None)

    def action_upload(self) -> None:
        """Upload and verify every mission."""
        self._confirmed("upload")

    def action_start(self) -> None:
        """Arm and start every vehicle's mission, after a confirmation (it launches every drone)."""
        self._confirmed("start")

    def action_hold(self) -> None:
        """Hold every vehicle, after a confirmation."""
        self._confirmed("hold")

    def action_rtl(self) -> None:
        """Return every vehicle to launch, after a confirmation."""
        self._confirmed("rtl")

    def action_export(self) -> None:
        """Write the operation map (plan, flown tracks, wedges, the fix and its ellipse) as GeoJSON and KML."""
        g = self.ground
        if g is None:
            self.notify("not connected", severity="warning")
            return
        export_map(g, self.operator)

    def action_accept_site(self) -> None:
        """Accept the next team's suggested site: its GeoJSON, KML and [[team]] fragment are written."""
        self._confirmed("accept_site")

    def action_dismiss_site(self) -> None:
        """Dismiss the next team's suggested site until the bearings change."""
        self._confirmed("dismiss_site")
