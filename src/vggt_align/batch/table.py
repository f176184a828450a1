"""The batch's results as one table: CSV and markdown, one row per (sequence, method)."""

from __future__ import annotations

import csv
import io
from typing import Sequence

__all__ = ["COLUMNS", "to_csv", "to_markdown"]

#: (column, record key, format) of the table.
COLUMNS = (("sequence", "sequence", "{}"), ("method", "method", "{}"), ("status", "status", "{}"),
           ("ATE RMSE [m]", "ate_rmse", "{:.3f}"), ("RPE [%]", "rpe_trans_pct", "{:.2f}"),
           ("RPE [deg/100 m]", "rpe_rot_deg_per_100m", "{:.3f}"), ("sigma", "scale_ratio_std", "{:.4f}"),
           ("chamfer [m]", "chamfer", "{:.3f}"), ("time [s]", "seconds", "{:.1f}"), ("error", "error", "{}"))


def _cell(rec: dict, key: str, fmt: str) -> str:
    v = rec.get(key)
    if v is None:
        return ""
    try:
        return fmt.format(v)
    except (TypeError, ValueError):
        return str(v)


def to_csv(records: Sequence[dict]) -> str:
    """CSV text with a header row (:data:`COLUMNS`; raw values, full precision)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow([c for c, _, _ in COLUMNS])
    for r in records:
        w.writerow(["" if r.get(k) is None else r.get(k) for _, k, _ in COLUMNS])
    return buf.getvalue()


def to_markdown(records: Sequence[dict]) -> str:
    """A markdown table (rounded values; a failed row shows its error)."""
    lines = ["| " + " | ".join(c for c, _, _ in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in records:
        cells = [_cell(r, k, f).replace("|", "/").replace("\n", " ") for _, k, f in COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
