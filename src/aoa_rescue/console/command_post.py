"""The command post's console (textual): every team at once, read-only but for the next team's site.

Over a :class:`~aoa_rescue.ground.command_post.CommandPost`: per vehicle, what its agent last said on the
bus (online or offline) and the reports stored, with those it made that have not arrived; per team, its
operation, bearing ± σ and 95 % interval; the fix crossing them; the next team's site (n accepts it,
d dismisses it); the event log; q quits. No fleet command: each team's ground station flies its vehicles.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from typing import ClassVar

from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal
from textual.css.query import NoMatches
from textual.widgets import DataTable, Footer, Header, RichLog, Static

from aoa_rescue.console.canvas import fix_map
from aoa_rescue.console.panels import fix_lines, next_site_lines, team_lines
from aoa_rescue.errors import AoaRescueError
from aoa_rescue.ground.actions import perform_site
from aoa_rescue.ground.command_post import CommandPost
from aoa_rescue.web.server import MapServer, WebConfig

__all__ = ["CommandPostApp"]

COLUMNS = ("vehicle", "bus", "rep", "miss")


class CommandPostApp(App[None]):
    """See the module docstring. ``make_post`` builds the command post once the app's event loop runs."""

    CSS = """
    #vehicles { width: 40; height: 1fr; }
    #estimate { width: 1fr; height: 1fr; }
    #events { height: 6; }
    """
    BINDINGS: ClassVar[list[Binding | tuple[str, str] | tuple[str, str, str]]] = [
        Binding("n", "site('accept_site')", "Accept site"),
        Binding("d", "site('dismiss_site')", "Dismiss site"),
        Binding("q", "quit", "Quit"),
    ]

    def __init__(self, make_post: Callable[[], CommandPost], web: WebConfig | None = None) -> None:
        super().__init__()
        self.make_post, self.web = make_post, web
        self.post: CommandPost | None = None
        self.page: MapServer | None = None
        self._seen_events = 0
        self._post_ready = asyncio.Event()

    def compose(self) -> ComposeResult:
        yield Header(show_clock=True)
        with Horizontal():
            yield DataTable(id="vehicles", cursor_type="none", zebra_stripes=True)
            yield Static("starting…", id="estimate")
        yield RichLog(id="events", wrap=True, markup=False)
        yield Footer()

    async def on_mount(self) -> None:
        self.title = "aoa-rescue command post"
        table = self.query_one("#vehicles", DataTable)
        for col in COLUMNS:
            table.add_column(col, key=col)
        self.run_worker(self._serve(), exclusive=True, name="command post")
        self.set_interval(0.5, self.refresh_panels)

    async def _serve(self) -> None:
        try:
            async with contextlib.AsyncExitStack() as stack:
                post = await stack.enter_async_context(self.make_post())
                if self.web is not None:
                    self.page = await stack.enter_async_context(MapServer(post, self.web))
                self.post = post
                self.sub_title = f"{post.scenario.name}: {len(post.scenario.teams)} teams"
                self._post_ready.set()
                await asyncio.Event().wait()
        except AoaRescueError as exc:  # a busy port, a bad key: every line in the log, never a traceback
            for line in exc.lines():
                self.query_one("#events", RichLog).write(Text(f"cannot start: {line}", style="bold red"))
        finally:
            self._post_ready.set()

    async def wait_ready(self, timeout_s: float = 30.0) -> None:
        """For tests: until the command post is up (or failed); TimeoutError after ``timeout_s``."""
        await asyncio.wait_for(self._post_ready.wait(), timeout_s)

    def refresh_panels(self) -> None:
        """Redraw every panel from the command post's state."""
        cp = self.post
        if cp is None:
            return
        try:
            self._vehicles(cp)
            self._estimate(cp)
            self._events(cp)
        except NoMatches:  # closing: the panels are gone
            return

    def _vehicles(self, cp: CommandPost) -> None:
        table = self.query_one("#vehicles", DataTable)
        gaps = {  # once per team and redraw: one pass over its stored sequence numbers
            (g.team, g.vehicle): g for w in cp.watches.values() for g in w.collector.gaps()
        }
        for t, v in cp.scenario.all_vehicles():
            w = cp.watches.get(t.name)
            label = f"{t.name}/{v.name}"
            gap = gaps.get((t.name, v.name))
            if w is None or gap is None:
                row: list[str | Text] = [label, Text("no op", style="yellow"), "–", "–"]
            else:
                said = w.collector.vehicle_status.get((t.name, v.name))
                bus = Text(said or "none", style="green" if said == "online" else "bold red")
                miss = gap.missing
                row = [
                    label,
                    bus,
                    str(gap.received),
                    Text(str(miss), style="bold white on red" if miss else ""),
                ]
            if label not in table.rows:
                table.add_row(*row, key=label)
            else:
                for key, value in zip(COLUMNS, row, strict=True):
                    table.update_cell(label, key, value)

    def _estimate(self, cp: CommandPost) -> None:
        lines = Text()
        next_site_lines(cp.next_site, lines)
        est = cp.estimate
        for t in cp.scenario.teams:
            w = cp.watches.get(t.name)
            if w is None:
                lines.append(f"{t.name[:7]:7} no claim from its ground yet\n", style="yellow")
                continue
            mine = next((e for e in est.teams if e.team == t.name), None) if est else None
            if mine is None:
                lines.append(f"{t.name[:7]:7} waiting for reports\n")
                continue
            team_lines(mine, cp.planned[t.name], lines)
        if est is not None and est.fix is not None:
            fix_lines(est.fix, cp.scenario.teams[0].center, lines)
            lines.append("\n" + fix_map(cp.scenario, est, width=29, height=5))
        self.query_one("#estimate", Static).update(lines)

    def _events(self, cp: CommandPost) -> None:
        log = self.query_one("#events", RichLog)
        new = cp.log_.count - self._seen_events
        for e in list(cp.events)[-new:] if new > 0 else ():
            word, style = {"error": ("error", "bold red"), "warning": ("warning", "yellow")}.get(
                e.level, ("note", "")
            )
            log.write(Text(f"{word}: {e.text}", style=style))
        self._seen_events = cp.log_.count

    async def action_site(self, name: str) -> None:
        """Accept or dismiss the next team's suggested site."""
        if self.post is None:
            self.notify("not connected", severity="warning")
            return
        await perform_site(self.post.next_site, name)
        self.refresh_panels()
