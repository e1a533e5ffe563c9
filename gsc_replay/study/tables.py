"""Text tables in the layout of the paper's Table "Overall performance comparison"."""

from __future__ import annotations

import math

COLUMNS = (
    ("cumulative_load_bytes", "Cumulative load (B)", "{:.0f}"),
    ("load_reduction_pct", "Load reduction (%)", "{:.2f}"),
    ("mean_angle_error", "Avg angle error", "{:.3e}"),
    ("angle_error_increase_pct", "Angle err. incr. (%)", "{:.5f}"),
    ("mean_velocity_error", "Avg velocity error", "{:.3e}"),
    ("velocity_error_increase_pct", "Vel. err. incr. (%)", "{:.5f}"),
    ("packets_sent", "Packets sent", "{:.0f}"),
    ("packets_delivered", "Delivered", "{:.0f}"),
)
LABELS = {"wired": "Wired", "wireless": "Wireless", "fs": "FS"}


def _cell(summary: dict, key: str, fmt: str) -> str:
    if key not in summary or summary[key] is None or (isinstance(summary[key], float) and math.isnan(summary[key])):
        return "N/A"
    mean = fmt.format(summary[key])
    ci = summary.get(f"{key}_ci95")
    if ci is None or ci == 0 or math.isnan(ci):
        return mean
    return f"{mean} ± {fmt.format(ci)}"


def replay_table(variants: dict[str, dict]) -> str:
    """One row per variant, each cell the mean over seeds ± the 95 % interval half-width."""
    header = ["Method"] + [c[1] for c in COLUMNS]
    rows = [[LABELS.get(v, v)] + [_cell(s, k, f) for k, _, f in COLUMNS] for v, s in variants.items()]
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]
    line = "  ".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(header, widths)))
    out = [line, "-" * len(line)]
    for r in rows:
        out.append("  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))))
    return "\n".join(out)
