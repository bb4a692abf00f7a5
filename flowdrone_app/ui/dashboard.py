"""The operator's terminal dashboard: ``render(snapshot)`` is a pure function, ``run_dashboard`` drives it.

``render`` turns one :class:`TelemetrySnapshot` (or None: nothing received yet) into a rich renderable;
it never raises on missing data: no wind estimate, an invalid one, no DAQ or NaN values show as "—"
or "n/a" with the reason. ``run_dashboard`` redraws it at most ``refresh_hz`` times a second inside
a ``rich.live.Live`` with explicit refreshes (no refresh thread), right after a snapshot is published
(in the control loop's idle time), until the hub closes or the task is cancelled; a rendering error
shows on screen, never in the flight.

A frame costs a few milliseconds of rich (about 7 ms on the development machine at 120 columns), so
the panels' bodies are plain ``Text`` and rows are laid out without rich's measuring tables.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
from collections.abc import Sequence

from rich.cells import cell_len
from rich.console import Console, ConsoleOptions, Group, RenderableType, RenderResult
from rich.live import Live
from rich.segment import Segment
from rich.style import Style
from rich.text import Text

from flowdrone_app.core.telemetry_snapshot import LinkCounters, TelemetrySnapshot
from flowdrone_app.runtime.telemetry_hub import TelemetryHub

DASH = "—"
SPARK_BLOCKS = "▁▂▃▄▅▆▇█"
COMPASS_ARROWS = ("→", "↗", "↑", "↖", "←", "↙", "↓", "↘")  # toward E, NE, N, ... (from +X, CCW)
COMPASS_NAMES = ("E", "NE", "N", "NW", "W", "SW", "S", "SE")
HOTWIRE_FULL_SCALE_V = 10.0  # the bridges' supply (paper Sec. III-A); the MCC118 reads +-10 V
BAR_WIDTH = 10
WIND_SPARK_MIN_SPAN_M_S = 2.0
ERR_SPARK_MIN_SPAN_M = 0.1

# health thresholds: (green up to, yellow up to); beyond is red
RATE_TOLERANCE = (0.05, 0.20)  # |measured / nominal - 1|
JITTER_P99_MS = (2.0, 5.0)
STATE_STYLES = {
    "ok": "bold green",
    "stale": "bold yellow",
    "degraded": "bold yellow",
    "lost": "bold red",
    "down": "bold red",
    "n/a": "dim",
}


# --- formatting helpers -------------------------------------------------------------------------
def finite(v: float | None) -> bool:
    return v is not None and isinstance(v, int | float) and math.isfinite(v)


def fmt(v: float | None, spec: str = ".2f", unit: str = "") -> str:
    """``v`` formatted, or "—" when it is missing or not finite."""
    if not finite(v):
        return DASH
    return f"{v:{spec}}{unit}"


def _grade(value: float, limits: tuple[float, float]) -> str:
    if not math.isfinite(value):
        return "dim"
    return "green" if value <= limits[0] else "yellow" if value <= limits[1] else "red"


def sparkline(values: Sequence[float], lo: float | None = 0.0, min_span: float = 0.0) -> str:
    """Block characters for ``values`` scaled from ``lo`` (their minimum if None) to their maximum, the
    scale spanning at least ``min_span`` (so that noise in calm air stays low); NaN is a space."""
    good = [v for v in values if finite(v)]
    if not good:
        return DASH
    lo = min(good) if lo is None else lo
    hi = max(max(good), lo + min_span)
    span = hi - lo if hi > lo else 1.0
    top = len(SPARK_BLOCKS) - 1
    out = []
    for v in values:
        if not finite(v):
            out.append(" ")
        else:
            out.append(SPARK_BLOCKS[max(0, min(top, round((v - lo) / span * top)))])
    return "".join(out)


def compass_point(dir_deg: float) -> tuple[str, str]:
    """(arrow, name) of the 8-point compass direction nearest ``dir_deg`` (toward, from +X CCW)."""
    i = round(dir_deg / 45.0) % 8
    return COMPASS_ARROWS[i], COMPASS_NAMES[i]


def compass(dir_deg: float) -> Text:
    """A 3 x 3 compass rose with the wind's direction lit; all dim when there is no direction."""
    lit = round(dir_deg / 45.0) % 8 if finite(dir_deg) else -1
    grid = ((3, 2, 1), (4, -1, 0), (5, 6, 7))  # indices into COMPASS_ARROWS
    t = Text()
    for r, row in enumerate(grid):
        for i in row:
            ch = "·" if i < 0 else COMPASS_ARROWS[i]
            t.append(f"{ch} ", style="bold yellow" if i == lit and i >= 0 else "dim")
        if r < 2:
            t.append("\n")
    return t


def bar(value: float, full_scale: float, width: int = BAR_WIDTH) -> str:
    if not finite(value):
        return " " * width
    n = max(0, min(width, round(value / full_scale * width)))
    return "█" * n + "░" * (width - n)


def _vec_line(t: Text, label: str, v: Sequence[float] | None, spec: str = "+.3f") -> None:
    t.append(f"{label:<9}", style="dim")
    t.append("".join(f"{fmt(c, spec):>8}" for c in (v if v is not None else (math.nan,) * 3)) + "\n")


def _label(t: Text, label: str, width: int = 11) -> None:
    t.append(f"{label:<{width}}", style="dim")


# --- layout: a box and a row of boxes, without rich's measuring (Panel and Table cost ~40 % more) --
Line = list[Segment]


class Box:
    """A rounded box with a title around a renderable (a lean ``rich.panel.Panel``)."""

    def __init__(
        self, body: RenderableType, title: str = "", border_style: str = "", style: str = ""
    ) -> None:
        self.body = body
        self.title = title
        self.border_style = border_style
        self.style = style

    def body_lines(self, console: Console, options: ConsoleOptions) -> list[Line]:
        base = console.get_style(self.style) if self.style else None
        inner = options.update(width=max(1, options.max_width - 4), height=None)
        return console.render_lines(self.body, inner, style=base, pad=True)

    def framed(self, console: Console, width: int, body: list[Line], height: int | None = None) -> list[Line]:
        """``body`` framed to ``width`` cells, padded with blank lines to ``height`` body lines."""
        border = console.get_style(self.border_style) if self.border_style else Style()
        base = console.get_style(self.style) if self.style else None
        if base is not None:
            border = base + border
        title = f" {self.title} " if self.title else ""
        if cell_len(title) > width - 4:
            title = ""
        top = [Segment("╭─" + title + "─" * (width - 3 - cell_len(title)) + "╮", border)]
        left, right = Segment("│ ", border), Segment(" │", border)
        blank = [Segment(" " * (width - 4), base)]
        lines = [top]
        lines.extend([left, *line, right] for line in body)
        lines.extend([left, *blank, right] for _ in range((height or 0) - len(body)))
        lines.append([Segment("╰" + "─" * (width - 2) + "╯", border)])
        return lines

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        new_line = Segment.line()
        for line in self.framed(console, options.max_width, self.body_lines(console, options)):
            yield from line
            yield new_line


class _Row:
    """Boxes side by side in fixed shares of the width, of equal height."""

    def __init__(self, *cells: Box, ratios: Sequence[int] | None = None) -> None:
        self.cells = cells
        self.ratios = tuple(ratios) if ratios else (1,) * len(cells)

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        total, n = options.max_width, len(self.cells)
        cuts = [round(total * sum(self.ratios[:i]) / sum(self.ratios)) for i in range(n + 1)]
        widths = [b - a for a, b in itertools.pairwise(cuts)]
        bodies = [
            box.body_lines(console, options.update(width=w))
            for box, w in zip(self.cells, widths, strict=True)
        ]
        height = max(len(b) for b in bodies)
        columns = [
            box.framed(console, w, body, height)
            for box, w, body in zip(self.cells, widths, bodies, strict=True)
        ]
        new_line = Segment.line()
        for i in range(height + 2):
            for col in columns:
                yield from col[i]
            yield new_line


# --- the panels (bodies are plain Text: nested tables cost rich milliseconds to measure) ---------
def _header(s: TelemetrySnapshot) -> Box:
    t = Text()
    t.append(
        f" {s.phase.upper()} ", style="bold black on yellow" if s.phase == "gust" else "bold black on cyan"
    )
    t.append(f"  t {fmt(s.t_s, '.1f')} / {fmt(s.duration_s, '.1f')} s", style="bold")
    t.append(f"   T-{fmt(s.remaining_s, '.1f')} s", style="bold magenta")
    t.append("\ncontroller in charge: ")
    fell_back = bool(s.fallback_reason) or s.controller_in_charge != s.controller_requested
    t.append(s.controller_in_charge or DASH, style="bold red" if fell_back else "bold green")
    t.append(f"  (requested {s.controller_requested})", style="dim")
    title = f"FlowDrone · {s.mission} · {s.backend}"
    return Box(t, title=title, border_style="red" if fell_back else "blue")


def _fallback_banner(s: TelemetrySnapshot) -> Box | None:
    if not s.fallback_reason and s.controller_in_charge == s.controller_requested:
        return None
    reason = s.fallback_reason or "controller in charge differs from the one requested"
    text = Text(f"FALLBACK: {s.controller_in_charge} in charge instead of {s.controller_requested}")
    text.append(f"\nreason: {reason}")
    return Box(text, style="bold white on red", border_style="red")


def _envelope_banner(s: TelemetrySnapshot) -> Box | None:
    if not s.envelope_state:
        return None
    ended = s.envelope_state.startswith("ENDED")
    text = Text(f"FLIGHT ENVELOPE: {s.envelope_state}")
    if ended:
        text.append("\nthe app stopped commanding: Hold, then Land")
    return Box(
        text,
        style="bold white on red" if ended or "OUTSIDE" in s.envelope_state else "bold yellow",
        border_style="red",
    )


def _position(s: TelemetrySnapshot) -> Box:
    t = Text()
    t.append(f"{'ENU m':<9}{'x':>8}{'y':>8}{'z':>8}\n", style="dim")
    _vec_line(t, "pos", s.pos_enu_m)
    _vec_line(t, "setpoint", s.setpoint_enu_m)
    _vec_line(t, "error", s.pos_err_enu_m)
    _vec_line(t, "vel m/s", s.vel_enu_m_s)
    _vec_line(t, "att deg", (s.roll_deg, s.pitch_deg, s.yaw_deg), "+.1f")
    t.append("|error|  ", style="dim")
    t.append(fmt(s.pos_err_m, ".3f", " m"), style="bold")
    t.append("\n")
    t.append(sparkline(s.hist_pos_err_m, min_span=ERR_SPARK_MIN_SPAN_M), style="cyan")
    return Box(t, title="Position vs setpoint")


def _wind_where(speed: float, direction: float) -> str:
    if not finite(direction):
        return DASH if not finite(speed) else "calm"
    arrow, name = compass_point(direction)
    return f"{arrow} toward {name} {direction:.0f}°"


def _wind_status(s: TelemetrySnapshot) -> Text:
    if s.wind_source == "none" and not s.wind_valid:
        return Text(f"n/a: {s.wind_reason or 'no wind estimate'}", style="yellow")
    if not s.wind_valid:
        return Text(f"INVALID ({s.wind_source}): {s.wind_reason or 'no reason given'}", style="bold red")
    return Text(f"valid · source {s.wind_source}", style="green")


def _wind(s: TelemetrySnapshot) -> Box:
    rose = compass(s.wind_dir_deg).split("\n")
    rows = [
        ("filtered", fmt(s.wind_speed_m_s, ".2f", " m/s"), _wind_where(s.wind_speed_m_s, s.wind_dir_deg)),
        (
            "raw",
            fmt(s.wind_raw_speed_m_s, ".2f", " m/s"),
            _wind_where(s.wind_raw_speed_m_s, s.wind_raw_dir_deg),
        ),
        ("true", fmt(s.wind_true_speed_m_s, ".2f", " m/s"), "(simulator)")
        if s.wind_true_enu_m_s is not None
        else ("true", DASH, "(not known)"),
    ]
    t = Text()
    for (label, speed, where), rose_line in zip(rows, rose, strict=True):
        _label(t, label, 9)
        t.append(f"{speed:>9}  {where:<20}")
        t.append_text(rose_line)
        t.append("\n")
    _label(t, "filt", 5)
    t.append(sparkline(s.hist_wind_speed_m_s, min_span=WIND_SPARK_MIN_SPAN_M_S) + "\n", style="cyan")
    _label(t, "raw", 5)
    t.append(sparkline(s.hist_wind_raw_speed_m_s, min_span=WIND_SPARK_MIN_SPAN_M_S) + "\n", style="magenta")
    t.append_text(_wind_status(s))
    return Box(t, title="Wind (world, horizontal)")


def _hotwires(s: TelemetrySnapshot) -> Box:
    if s.hotwire_v is None:
        return Box(Text("n/a: no DAQ", style="dim"), title="MAST hot-wires")
    t = Text()
    for i, v in enumerate(s.hotwire_v):
        if i:
            t.append("\n")
        _label(t, f"v{i + 1}", 3)
        t.append(bar(v, HOTWIRE_FULL_SCALE_V), style="cyan")
        t.append(f" {fmt(v, '.3f', ' V'):>8}")
    return Box(t, title="MAST hot-wires")


def _state(t: Text, state: str, detail: str) -> None:
    t.append(f"{state:<9}", style=STATE_STYLES.get(state, "bold red"))
    t.append(detail + "\n")


def _health(s: TelemetrySnapshot) -> Box:
    t = Text()
    rate_dev = abs(s.loop_rate_hz / s.loop_nominal_hz - 1.0) if finite(s.loop_rate_hz) else math.nan
    _label(t, "loop")
    t.append(fmt(s.loop_rate_hz, ".1f", " Hz"), style=_grade(rate_dev, RATE_TOLERANCE))
    t.append(f" / {fmt(s.loop_nominal_hz, '.0f')}\n", style="dim")
    _label(t, "jitter p99")
    t.append(
        fmt(s.loop_jitter_p99_ms, ".2f", " ms") + "\n", style=_grade(s.loop_jitter_p99_ms, JITTER_P99_MS)
    )
    _label(t, "overruns")
    t.append(f"{s.loop_overruns}\n", style="green" if s.loop_overruns == 0 else "yellow")
    _label(t, "compute")
    t.append(fmt(s.loop_compute_us, ".0f", " µs") + "\n")
    _label(t, "link")
    never = isinstance(s.link_age_s, float) and math.isinf(s.link_age_s)
    _state(t, s.link_state, "no telemetry received" if never else f"age {fmt(s.link_age_s, '.3f', ' s')}")
    _label(t, "DAQ")
    if not s.daq_present:
        _state(t, "n/a", "no DAQ")
    else:
        detail = f"{fmt(s.daq_samples_per_s, '.0f', '/s')} · inv {s.daq_invalid_ticks} · err {s.daq_errors}"
        _state(t, s.daq_state, detail)
        if s.daq_link is not None:
            _mast_link(t, s.daq_link)
        if s.daq_last_reason:
            _label(t, "last")
            t.append(f"{s.daq_last_reason} (t {fmt(s.daq_last_reason_t_s, '.1f')} s)", style="yellow")
    t.rstrip()
    return Box(t, title="Health")


def _mast_link(t: Text, c: LinkCounters) -> None:
    """The DAQ's network link: packets taken, then what was not the stream (yellow when any; red when
    two senders claimed one sequence number: a forgery)."""
    _label(t, "MAST link")
    t.append(f"rx {c.received} · lost {c.lost} · late {c.late} · bad {c.bad}\n")
    _label(t, "")
    style = "bold red" if c.conflicts else ("yellow" if c.rejected_jumps or c.foreign or c.resyncs else "")
    t.append(
        f"jump {c.rejected_jumps} · resync {c.resyncs} · foreign {c.foreign}"
        + (f" · conflict {c.conflicts}" if c.conflicts else "")
        + "\n",
        style=style,
    )


def _metrics(s: TelemetrySnapshot) -> Box:
    t = Text()
    for label, value in (
        ("max error", fmt(s.metrics_max_error_m, ".3f", " m")),
        ("MSE", fmt(s.metrics_mse_m2, ".4f", " m²")),
        ("range", fmt(s.metrics_range_m, ".3f", " m")),
        ("ticks", str(s.metrics_ticks)),
    ):
        _label(t, label, 10)
        t.append(f"{value:>10}\n")
    t.rstrip()
    return Box(t, title=f"Metrics so far ({s.metrics_axis})")


def render(snapshot: TelemetrySnapshot | None) -> RenderableType:
    """The whole dashboard for ``snapshot``; None (nothing received yet) gives a waiting screen."""
    if snapshot is None:
        return Box(
            Text("n/a: waiting for telemetry (no snapshot yet)", style="yellow"),
            title="FlowDrone",
        )
    s = snapshot
    parts: list[RenderableType] = [_header(s)]
    for banner in (_envelope_banner(s), _fallback_banner(s)):
        if banner is not None:
            parts.append(banner)
    parts.append(_Row(_position(s), _wind(s)))
    parts.append(_Row(_hotwires(s), _health(s), _metrics(s), ratios=(3, 4, 3)))
    return Group(*parts)


def safe_render(snapshot: TelemetrySnapshot | None) -> RenderableType:
    """:func:`render`, or the error on screen: a dashboard bug must not stop the flight."""
    try:
        return render(snapshot)
    except Exception as exc:
        return _error_box(exc)


def _error_box(exc: Exception) -> Box:
    return Box(Text(f"dashboard error: {type(exc).__name__}: {exc}", style="bold red"), title="FlowDrone")


def should_show(console: Console, no_dashboard_flag: bool) -> bool:
    """Show the dashboard unless asked not to or the output is not an interactive terminal."""
    return not no_dashboard_flag and console.is_terminal and not console.is_dumb_terminal


async def run_dashboard(hub: TelemetryHub, console: Console, refresh_hz: float = 10.0) -> None:
    """Redraw the dashboard at most ``refresh_hz`` times a second until the hub closes or cancelled.

    It draws right after a snapshot is published, that is right after the control loop's tick, so a
    frame (a few ms of rich) is drawn in the loop's idle time rather than delaying its next tick. On
    the hub's close it draws the last snapshot once more and returns.
    """
    if refresh_hz <= 0.0:
        raise ValueError(f"refresh_hz must be > 0, got {refresh_hz}")
    period = 1.0 / refresh_hz
    loop = asyncio.get_running_loop()
    next_draw = 0.0
    live = Live(
        safe_render(hub.latest),
        console=console,
        auto_refresh=False,
        redirect_stdout=True,
        redirect_stderr=True,
    )

    def draw(snap: TelemetrySnapshot | None) -> None:
        try:
            live.update(safe_render(snap), refresh=True)
        except Exception as exc:  # neither a rendering bug nor a failing terminal may stop the flight
            with contextlib.suppress(Exception):
                live.update(_error_box(exc), refresh=True)

    with live:
        async with hub.subscribe(maxsize=1, conflate=True) as sub:
            async for snap in sub:
                now = loop.time()
                if now >= next_draw:
                    draw(snap)
                    # keep the cadence when on time; start it again after a gap
                    next_draw = next_draw + period if now - next_draw < period else now + period
        draw(hub.latest)
