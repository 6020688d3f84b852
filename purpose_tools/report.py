"""One HTML page for a recorded run: the summary table of ``analyze_bag`` and its figures.

``write_report(path, metrics, figures)`` writes a self-contained page (inline CSS, no script, no
external resource): a headline, the metrics table and every figure as ``<img>`` linked by a path
relative to the page (so the folder can be moved or copied as a whole). Every number of the table
is one element ``<td class="num" data-key=KEY data-value=REPR>`` where KEY is the metric's path in
the JSON (``torque_measured.rms_nm[2]``), REPR the exact value (``repr(float)``) and the text the
value to 6 significant digits; ``n/a`` where the JSON has ``null``.
"""

from __future__ import annotations

import html
import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import quote

REPORT_NAME = "report.html"

# Labels of the metrics analyze_bag writes (purpose_tools.bag_analysis.compute_metrics); a key not
# listed here is shown by its name.
LABELS = {
    "task": "task",
    "start_source": "execution start taken from",
    "planned_duration_s": "planned duration",
    "settling_time_s": "measured settling time",
    "settle_tol_rad": "settling tolerance (per joint)",
    "executing_s": "tracker executing",
    "recorded_after_start_s": "recorded after the start",
    "n_measured_in_plan": "measured joint states in the plan window",
    "n_plans_in_bag": "plans in the bag",
    "torque_feedforward.peak_abs_nm": "feedforward torque (plan), peak |tau|",
    "torque_feedforward.rms_nm": "feedforward torque (plan), RMS",
    "torque_feedforward.rms_all_nm": "feedforward torque (plan), RMS over all joints",
    "torque_command.peak_abs_nm": "commanded torque, peak |tau|",
    "torque_command.rms_nm": "commanded torque, RMS",
    "torque_command.rms_all_nm": "commanded torque, RMS over all joints",
    "torque_measured.peak_abs_nm": "measured (spring) torque, peak |tau|",
    "torque_measured.rms_nm": "measured (spring) torque, RMS",
    "torque_measured.rms_all_nm": "measured (spring) torque, RMS over all joints",
    "tracking_rms_rad": "tracking error, RMS",
    "tracking_max_abs_rad": "tracking error, max |e|",
    "speed_tracking_rms_rad_s": "speed tracking error, RMS",
    "ee_error_at_plan_end_m": "EE position error at the plan's end",
    "ee_error_final_m": "EE position error at the last analysed sample",
    "ee_planned_final_m": "EE planned final position (x, y)",
    "ee_measured_final_m": "EE measured final position (x, y)",
    "ee_speed_max_measured_m_s": "EE speed, max measured",
    "ee_speed_max_measured_direction_deg": "direction of the max measured EE speed",
    "ee_speed_max_planned_m_s": "EE speed, max planned",
    "ee_speed_planned_at_end_m_s": "EE speed at the plan's end, planned",
    "ee_speed_planned_at_end_direction_deg": "direction of the planned EE speed at the end",
    "ee_speed_measured_at_end_m_s": "EE speed at the plan's end, measured",
    "ee_speed_measured_at_end_direction_deg": "direction of the measured EE speed at the end",
}
# Unit from the key's suffix, first match wins (the metrics' naming convention).
_UNITS = (("_rad_s", "rad/s"), ("_m_s", "m/s"), ("_nm", "Nm"), ("_rad", "rad"), ("_deg", "deg"),
          ("_m", "m"), ("_s", "s"))

_CSS = """
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1400px; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.15em; margin-top: 1.6em; }
p.headline { font-size: 1.05em; background: #f3f6fa; padding: 0.6em 0.9em; border-left: 4px solid #3a6ea5; }
table { border-collapse: collapse; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; }
th { background: #eef1f5; text-align: left; }
td.num { text-align: right; font-family: monospace; }
td.na { color: #888; text-align: center; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption, caption { font-size: 0.9em; color: #555; text-align: left; }
pre { background: #f7f7f7; padding: 0.8em; overflow-x: auto; font-size: 0.85em; }
"""


def unit_of(key: str) -> str:
    """The unit of a metric from its key's suffix (``''`` for counts and names)."""
    base = key.rsplit(".", 1)[-1]
    for suffix, unit in _UNITS:
        if base.endswith(suffix):
            return unit
    return ""


def leaves(metrics: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(key, value) of every row of the table: nested dicts become dotted keys; a list stays one
    row (its entries are the row's cells, keyed ``key[i]``)."""
    for name, value in metrics.items():
        key = f"{prefix}{name}"
        if isinstance(value, dict):
            yield from leaves(value, key + ".")
        else:
            yield key, value


def fmt_number(value: float | int) -> str:
    """The text of a number in the table: an int as it is, a float to 6 significant digits."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int):
        return str(value)
    if not math.isfinite(value):
        return str(value)
    return f"{value:.6g}"


def _cell(key: str, value: Any, colspan: int = 1) -> str:
    span = f' colspan="{colspan}"' if colspan > 1 else ""
    if value is None:
        return f'<td class="na"{span} data-key="{html.escape(key)}" data-value="null">n/a</td>'
    if isinstance(value, bool | int | float):
        exact = repr(value) if isinstance(value, float) else str(value).lower()
        return (f'<td class="num"{span} data-key="{html.escape(key)}" data-value="{html.escape(exact)}">'
                f"{html.escape(fmt_number(value))}</td>")
    return f'<td class="text"{span} data-key="{html.escape(key)}">{html.escape(str(value))}</td>'


def metrics_table(metrics: dict[str, Any]) -> str:
    """The summary table: one row per metric, its cells the values (a list: one cell per entry)."""
    rows = list(leaves(metrics))
    width = max([len(v) for _, v in rows if isinstance(v, list)], default=1)
    head = "".join(f"<th>{i + 1}</th>" for i in range(width)) if width > 1 else "<th>value</th>"
    out = ['<table id="summary">',
           "<caption>columns: joints 1-3 (x, y for the EE positions); the JSON's values to 6 digits</caption>",
           f"<thead><tr><th>quantity</th><th>unit</th>{head}</tr></thead>", "<tbody>"]
    for key, value in rows:
        label = LABELS.get(key, key)
        if isinstance(value, list):
            cells = [_cell(f"{key}[{i}]", v) for i, v in enumerate(value)]
            cells += ["<td></td>"] * (width - len(value))
        else:
            cells = [_cell(key, value, colspan=width)]
        out.append(f'<tr><th title="{html.escape(key)}">{html.escape(label)}</th>'
                   f"<td>{html.escape(unit_of(key))}</td>{''.join(cells)}</tr>")
    out += ["</tbody>", "</table>"]
    return "\n".join(out)


def headline(metrics: dict[str, Any]) -> str:
    """One sentence: the task, the planned duration, the worst joint's tracking RMS, the final EE error."""

    def get(key: str) -> Any:
        return metrics.get(key)

    parts = [f"task {get('task') or 'unknown'}"]
    if isinstance(get("planned_duration_s"), int | float):
        parts.append(f"planned {get('planned_duration_s'):.2f} s")
    rms = get("tracking_rms_rad")
    if isinstance(rms, list) and rms and all(isinstance(x, int | float) for x in rms):
        parts.append(f"tracking RMS {max(rms):.4f} rad (worst joint)")
    if isinstance(get("ee_error_final_m"), int | float):
        parts.append(f"final EE error {1000 * get('ee_error_final_m'):.1f} mm")
    return ", ".join(parts)


def write_report(path: Path, metrics: dict[str, Any], figures: Sequence[Path], *, title: str = "",
                 source: str = "", text_summary: str = "") -> Path:
    """Write the page to ``path`` (folders created); ``figures`` are linked relative to it.

    ``source`` names what was analysed (the bag), ``text_summary`` is shown as printed (the
    command's table). Returns ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not title:
        title = f"Run report: task {metrics.get('task') or 'unknown'}" + (f", {Path(source).name}" if source else "")
    body = [f"<h1>{html.escape(title)}</h1>"]
    if source:
        body.append(f"<p>Analysed: <code>{html.escape(source)}</code></p>")
    body.append(f'<p class="headline">{html.escape(headline(metrics))}</p>')
    body += ["<h2>Summary</h2>", metrics_table(metrics)]
    if figures:
        body.append("<h2>Figures</h2>")
        for fig in figures:
            rel = os.path.relpath(Path(fig).resolve(), path.parent.resolve())
            href = html.escape(quote(Path(rel).as_posix()))
            body.append(f'<figure><a href="{href}"><img src="{href}" alt="{html.escape(Path(fig).name)}"></a>'
                        f"<figcaption>{html.escape(Path(fig).name)}</figcaption></figure>")
    if text_summary:
        body += ["<h2>As printed</h2>", f"<pre>{html.escape(text_summary)}</pre>"]
    page = ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
            + "\n".join(body) + "\n</body>\n</html>\n")
    path.write_text(page, encoding="utf-8")
    return path
