"""Small server-side SVG charts: line charts and bar charts, for the operator's dashboard
and the benchmark reports' figures (a contract both sides import; no numpy, no torch).

Why not a JavaScript plotting library: the pages load nothing from a CDN, their Content
Security Policy forbids inline scripts and styles, and an operator on a slow link should
see the plots as soon as the HTML arrives. So the charts are plain SVG built here, styled
only with presentation attributes (``fill``, ``stroke``), which the policy allows.

Every piece of text (titles, legend entries, category names) goes through
``markupsafe.escape``: labeller names and metric labels are written by people.

Each plotted value is a ``<circle class="point">`` (line charts) or ``<rect class="bar">``
(bar charts) with a ``<title>`` tooltip, so a person can hover for the exact number and a
test can count what was drawn.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from markupsafe import Markup, escape

# Okabe-Ito: distinguishable with the common colour-vision deficiencies.
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000")
INK = "#1c2330"
MUTED = "#5b6577"
GRID = "#e3e7ee"
FONT = "system-ui, -apple-system, 'Segoe UI', Roboto, 'DejaVu Sans', sans-serif"


@dataclass
class Series:
    """One line: ``points`` are (x, y); ``spread`` (same length, optional) draws a ±band."""

    label: str
    points: Sequence[tuple[float, float]]
    spread: Sequence[float] | None = None
    color: str | None = None


@dataclass
class RefLine:
    """A horizontal reference line across the plot (e.g. the expert's return)."""

    label: str
    value: float
    color: str = MUTED
    dash: str = "6 4"


@dataclass
class _Frame:
    """Maps data coordinates to pixels inside the plot area."""

    x0: float
    x1: float
    y0: float
    y1: float
    left: float
    right: float
    top: float
    bottom: float

    def px(self, x: float) -> float:
        span = self.x1 - self.x0 or 1.0
        return self.left + (x - self.x0) / span * (self.right - self.left)

    def py(self, y: float) -> float:
        span = self.y1 - self.y0 or 1.0
        return self.bottom - (y - self.y0) / span * (self.bottom - self.top)


def nice_ticks(lo: float, hi: float, target: int = 5) -> list[float]:
    """Round tick values (1, 2, 2.5 or 5 × 10^k apart) covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return [0.0]
    if hi < lo:
        lo, hi = hi, lo
    if hi == lo:
        pad = abs(lo) * 0.1 or 1.0
        lo, hi = lo - pad, hi + pad
    raw = (hi - lo) / max(target, 1)
    magnitude = 10 ** math.floor(math.log10(raw))
    step = next(m * magnitude for m in (1, 2, 2.5, 5, 10) if m * magnitude >= raw)
    start = math.floor(lo / step + 1e-9) * step
    ticks = []
    value = start
    while value <= hi + step * 1e-6:
        ticks.append(0.0 if abs(value) < step * 1e-9 else round(value, 12))
        value += step
    if ticks[-1] < hi - step * 1e-6:
        ticks.append(ticks[-1] + step)
    return ticks


def integer_ticks(lo: float, hi: float, target: int = 8) -> list[int]:
    """Whole-number ticks (rounds are whole numbers) covering [lo, hi]."""
    lo_i, hi_i = math.floor(lo), math.ceil(hi)
    span = max(hi_i - lo_i, 1)
    step = 1
    for candidate in (1, 2, 5, 10, 20, 25, 50, 100, 200, 250, 500, 1000):
        step = candidate
        if span / candidate <= target:
            break
    start = math.ceil(lo_i / step) * step
    return list(range(start, hi_i + 1, step)) or [lo_i]


def format_number(value: float) -> str:
    """Short, readable tick and tooltip text: 0.85, 12.5, 1,234, 12.3k, 1.2M."""
    if not math.isfinite(value):
        return str(value)
    magnitude = abs(value)
    if magnitude >= 1e6:
        return f"{value / 1e6:.3g}M"
    if magnitude >= 1e4:
        return f"{value / 1e3:.3g}k"
    if magnitude >= 100 or value == int(value):
        return f"{value:,.0f}"
    if magnitude >= 1:
        return f"{value:.3g}"
    return f"{value:.2g}"


def _text(
    x: float,
    y: float,
    content: str,
    *,
    size: int = 12,
    anchor: str = "middle",
    color: str = INK,
    weight: str = "normal",
    cls: str = "",
    rotate: float | None = None,
) -> str:
    transform = f' transform="rotate({rotate:.0f} {x:.1f} {y:.1f})"' if rotate is not None else ""
    klass = f' class="{cls}"' if cls else ""
    return (
        f'<text x="{x:.1f}" y="{y:.1f}" font-size="{size}" text-anchor="{anchor}" fill="{color}" '
        f'font-weight="{weight}"{klass}{transform}>{escape(content)}</text>'
    )


def _open_svg(width: int, height: int, title: str, kind: str, chart_id: str) -> list[str]:
    return [
        f'<svg xmlns="http://www.w3.org/2000/svg" class="chart chart-{kind}" data-chart="{escape(chart_id)}" '
        f'viewBox="0 0 {width} {height}" width="{width}" height="{height}" role="img" '
        f'aria-label="{escape(title)}" font-family="{FONT}">',
        f"<title>{escape(title)}</title>",
        f'<rect x="0" y="0" width="{width}" height="{height}" fill="#ffffff"/>',
        _text(width / 2, 22, title, size=15, weight="600"),
    ]


def _truncate(label: str, limit: int) -> str:
    return label if len(label) <= limit else label[: limit - 1] + "…"


def _legend(items: list[tuple[str, str, str | None]], x: float, y: float, max_x: float) -> list[str]:
    """One row (wrapping) of legend entries: (label, colour, dash or None for a solid line)."""
    parts = ['<g class="legend">']
    cx, cy = x, y
    for label, color, dash in items:
        shown = _truncate(label, 40)
        width = 30 + 6.6 * len(shown)
        if cx + width > max_x and cx > x:
            cx, cy = x, cy + 18
        dash_attr = f' stroke-dasharray="{dash}"' if dash else ""
        parts.append(
            f'<line x1="{cx:.1f}" y1="{cy - 4:.1f}" x2="{cx + 22:.1f}" y2="{cy - 4:.1f}" stroke="{color}" '
            f'stroke-width="2.5"{dash_attr}/>'
        )
        parts.append(_text(cx + 27, cy, shown, size=12, anchor="start", cls="legend-label"))
        cx += width + 14
    parts.append("</g>")
    return parts


def _empty(parts: list[str], frame: _Frame, message: str) -> None:
    parts.append(
        f'<rect x="{frame.left:.1f}" y="{frame.top:.1f}" width="{frame.right - frame.left:.1f}" '
        f'height="{frame.bottom - frame.top:.1f}" fill="#f6f7f9" stroke="{GRID}"/>'
    )
    parts.append(
        _text(
            (frame.left + frame.right) / 2,
            (frame.top + frame.bottom) / 2,
            message,
            size=13,
            color=MUTED,
            cls="chart-empty",
        )
    )


def _y_axis(parts: list[str], frame: _Frame, ticks: Sequence[float], y_label: str) -> None:
    for tick in ticks:
        y = frame.py(tick)
        parts.append(
            f'<line x1="{frame.left:.1f}" y1="{y:.1f}" x2="{frame.right:.1f}" y2="{y:.1f}" stroke="{GRID}" stroke-width="1"/>'
        )
        parts.append(
            _text(frame.left - 8, y + 4, format_number(tick), size=11, anchor="end", color=MUTED, cls="tick-label")
        )
    mid = (frame.top + frame.bottom) / 2
    parts.append(_text(16, mid, y_label, size=12, color=INK, rotate=-90, cls="axis-label"))
    parts.append(
        f'<line x1="{frame.left:.1f}" y1="{frame.top:.1f}" x2="{frame.left:.1f}" y2="{frame.bottom:.1f}" stroke="{MUTED}"/>'
    )


def line_chart(
    series: Sequence[Series],
    *,
    title: str,
    x_label: str,
    y_label: str,
    chart_id: str = "line",
    ref_lines: Sequence[RefLine] = (),
    y_range: tuple[float, float] | None = None,
    integer_x: bool = True,
    width: int = 640,
    height: int = 320,
    empty_message: str = "No data yet",
) -> Markup:
    """A line chart with markers, optional ±spread bands, reference lines and a legend.

    ``y_range`` fixes the y axis (e.g. (0, 1) for an accuracy); otherwise it fits the
    data, the bands and the reference lines.
    """
    series = [s for s in series if s.points]
    legend_items: list[tuple[str, str, str | None]] = []
    colors: list[str] = []
    for i, s in enumerate(series):
        colors.append(s.color or PALETTE[i % len(PALETTE)])
        legend_items.append((s.label + (" (± std)" if s.spread else ""), colors[-1], None))
    for ref in ref_lines:
        legend_items.append((f"{ref.label}: {format_number(ref.value)}", ref.color, ref.dash))

    legend_rows = 1 if legend_items else 0
    if legend_items:
        # Rough wrap estimate, so the plot area leaves room for every legend row.
        widths = [30 + 6.6 * len(_truncate(label, 40)) + 14 for label, _, _ in legend_items]
        row, rows = 0.0, 1
        for w in widths:
            if row + w > width - 80 and row > 0:
                rows, row = rows + 1, 0.0
            row += w
        legend_rows = rows
    top = 40 + 18 * legend_rows + 8
    frame = _Frame(0, 1, 0, 1, left=64, right=width - 18, top=top, bottom=height - 46)
    parts = _open_svg(width, height, title, "line", chart_id)
    if legend_items:
        parts += _legend(legend_items, frame.left, 46, width - 10)

    if not series and not ref_lines:
        _empty(parts, frame, empty_message)
        parts.append(_text((frame.left + frame.right) / 2, height - 10, x_label, size=12, cls="axis-label"))
        parts.append("</svg>")
        return Markup("\n".join(parts))

    # Before the first round there may be only the reference lines (BC, expert): draw those.
    xs = [x for s in series for x, _ in s.points] or [0.0, 1.0]
    ys: list[float] = [y for s in series for _, y in s.points]
    for s in series:
        if s.spread:
            for (_, y), dy in zip(s.points, s.spread):
                ys += [y - dy, y + dy]
    ys += [r.value for r in ref_lines]
    finite = [y for y in ys if math.isfinite(y)] or [0.0]
    y_ticks = nice_ticks(*(y_range or (min(finite), max(finite))))
    frame.y0, frame.y1 = y_range or (y_ticks[0], y_ticks[-1])

    x_lo, x_hi = min(xs), max(xs)
    if x_hi == x_lo:  # one round so far: centre it, with no ticks for rounds that do not exist
        x_lo, x_hi = x_lo - 0.5, x_hi + 0.5
    pad = (x_hi - x_lo) * 0.04
    frame.x0, frame.x1 = x_lo - pad, x_hi + pad

    _y_axis(parts, frame, y_ticks, y_label)
    x_ticks: Sequence[float] = []
    if series:  # with only reference lines there are no rounds to label
        x_ticks = integer_ticks(x_lo, x_hi) if integer_x else nice_ticks(x_lo, x_hi, 6)
    parts.append(
        f'<line x1="{frame.left:.1f}" y1="{frame.bottom:.1f}" x2="{frame.right:.1f}" y2="{frame.bottom:.1f}" stroke="{MUTED}"/>'
    )
    for tick in x_ticks:
        if not (frame.x0 <= tick <= frame.x1):
            continue
        x = frame.px(tick)
        parts.append(
            f'<line x1="{x:.1f}" y1="{frame.bottom:.1f}" x2="{x:.1f}" y2="{frame.bottom + 5:.1f}" stroke="{MUTED}"/>'
        )
        parts.append(_text(x, frame.bottom + 18, format_number(tick), size=11, color=MUTED, cls="tick-label"))
    parts.append(_text((frame.left + frame.right) / 2, height - 10, x_label, size=12, cls="axis-label"))

    for ref in ref_lines:
        if not math.isfinite(ref.value):
            continue
        y = frame.py(min(max(ref.value, frame.y0), frame.y1))
        parts.append(
            f'<line class="ref-line" x1="{frame.left:.1f}" y1="{y:.1f}" x2="{frame.right:.1f}" y2="{y:.1f}" '
            f'stroke="{ref.color}" stroke-width="2" stroke-dasharray="{ref.dash}">'
            f"<title>{escape(ref.label)}: {escape(format_number(ref.value))}</title></line>"
        )

    if not series:
        parts.append(
            _text(
                (frame.left + frame.right) / 2,
                (frame.top + frame.bottom) / 2 - 8,
                empty_message,
                size=13,
                color=MUTED,
                cls="chart-empty",
            )
        )
    for s, color in zip(series, colors):
        spread: Sequence[float | None] = s.spread or [None] * len(s.points)
        points = sorted(zip(s.points, spread), key=lambda p: p[0][0])
        parts.append(f'<g class="series" data-series="{escape(s.label)}">')
        if s.spread:
            upper = [(frame.px(x), frame.py(min(y + (d or 0), frame.y1))) for (x, y), d in points]
            lower = [(frame.px(x), frame.py(max(y - (d or 0), frame.y0))) for (x, y), d in reversed(points)]
            poly = " ".join(f"{px:.1f},{py:.1f}" for px, py in upper + lower)
            parts.append(f'<polygon class="band" points="{poly}" fill="{color}" fill-opacity="0.15" stroke="none"/>')
        if len(points) > 1:
            path = " ".join(f"{frame.px(x):.1f},{frame.py(y):.1f}" for (x, y), _ in points)
            parts.append(
                f'<polyline points="{path}" fill="none" stroke="{color}" stroke-width="2.5" stroke-linejoin="round"/>'
            )
        if s.spread and len(points) == 1:  # a band needs two points: draw the lone point's ± as a bar
            (x, y), d = points[0]
            px, hi_y, lo_y = frame.px(x), frame.py(min(y + (d or 0), frame.y1)), frame.py(max(y - (d or 0), frame.y0))
            parts.append(
                f'<path class="error-bar" d="M{px - 5:.1f},{hi_y:.1f}H{px + 5:.1f}M{px:.1f},{hi_y:.1f}V{lo_y:.1f}'
                f'M{px - 5:.1f},{lo_y:.1f}H{px + 5:.1f}" stroke="{color}" stroke-width="1.5" fill="none"/>'
            )
        radius = 3.5 if len(points) <= 30 else 2.2
        for (x, y), d in points:
            tip = f"{s.label} — {x_label.split(' (')[0]} {format_number(x)}: {format_number(y)}"
            if d is not None:
                tip += f" ± {format_number(d)}"
            parts.append(
                f'<circle class="point" cx="{frame.px(x):.1f}" cy="{frame.py(y):.1f}" r="{radius}" fill="{color}" '
                f'stroke="#ffffff" stroke-width="1"><title>{escape(tip)}</title></circle>'
            )
        parts.append("</g>")
    parts.append("</svg>")
    return Markup("\n".join(parts))


def bar_chart(
    bars: Sequence[tuple[str, float]],
    *,
    title: str,
    x_label: str,
    y_label: str,
    chart_id: str = "bar",
    color: str = PALETTE[0],
    width: int = 640,
    height: int = 320,
    empty_message: str = "No data yet",
) -> Markup:
    """Vertical bars, one per (category, value), values written above the bars."""
    n = len(bars)
    slot_estimate = (width - 82) / max(n, 1)
    longest = max((len(label) for label, _ in bars), default=0)
    # Names that do not fit under their bar are written at a slant (up to 18 characters).
    slanted = longest * 6.6 > slot_estimate
    bottom_room = 56 + (min(longest, 18) * 4.2 if slanted else 0)
    frame = _Frame(0, 1, 0, 1, left=84 if slanted else 64, right=width - 18, top=44, bottom=height - bottom_room)
    parts = _open_svg(width, height, title, "bar", chart_id)
    if not bars:
        _empty(parts, frame, empty_message)
        parts.append(_text((frame.left + frame.right) / 2, height - 10, x_label, size=12, cls="axis-label"))
        parts.append("</svg>")
        return Markup("\n".join(parts))

    top_value = max(max(v for _, v in bars), 0.0)
    ticks = nice_ticks(0.0, top_value or 1.0)
    frame.y0, frame.y1 = 0.0, ticks[-1]
    _y_axis(parts, frame, ticks, y_label)
    parts.append(
        f'<line x1="{frame.left:.1f}" y1="{frame.bottom:.1f}" x2="{frame.right:.1f}" y2="{frame.bottom:.1f}" stroke="{MUTED}"/>'
    )
    slot = (frame.right - frame.left) / n
    bar_w = max(min(slot * 0.7, 60), 1.5)
    # Slanted labels need ~14 px of width each; flat ones share the slot.
    label_every = max(1, math.ceil(n / ((frame.right - frame.left) / 14))) if slanted else max(1, math.ceil(n / 14))
    max_chars = 18 if slanted else max(4, int(slot * label_every / 7))
    show_values = n <= 24
    parts.append('<g class="bars">')
    for i, (label, value) in enumerate(bars):
        cx = frame.left + slot * (i + 0.5)
        y = frame.py(max(value, 0.0))
        parts.append(
            f'<rect class="bar" x="{cx - bar_w / 2:.1f}" y="{y:.1f}" width="{bar_w:.1f}" '
            f'height="{frame.bottom - y:.1f}" fill="{color}"><title>{escape(label)}: {escape(format_number(value))}</title></rect>'
        )
        if show_values:
            parts.append(_text(cx, y - 5, format_number(value), size=11, cls="bar-value"))
        if i % label_every == 0 and slanted:
            parts.append(
                _text(
                    cx + 3,
                    frame.bottom + 12,
                    _truncate(label, max_chars),
                    size=11,
                    anchor="end",
                    color=MUTED,
                    cls="tick-label",
                    rotate=-40,
                )
            )
        elif i % label_every == 0:
            parts.append(
                _text(cx, frame.bottom + 17, _truncate(label, max_chars), size=11, color=MUTED, cls="tick-label")
            )
    parts.append("</g>")
    parts.append(_text((frame.left + frame.right) / 2, height - 12, x_label, size=12, cls="axis-label"))
    parts.append("</svg>")
    return Markup("\n".join(parts))
