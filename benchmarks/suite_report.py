"""Aggregation of the suite's runs (mean and spread over seeds) and the markdown tables."""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any, Iterable, Sequence

import numpy as np
from suite_cases import CASE_LABELS
from suite_dense import dense_lines
from suite_runners import HOST_ALIGNER, LOOP_LABELS, METHOD_LABELS, METHOD_SHORT, METHODS

__all__ = ["aggregate", "format_markdown", "stat", "ERROR_MODEL"]

#: What every simulated figure of the suite assumes about the host's error (README, suite.md).
ERROR_MODEL = (
    "Error model (the simulator's, `chunk_adapters.sim.model.SimConfig`): each chunk has an unknown scale "
    "(log-normal, sd 0.1) and a scale that grows across the chunk by b_k ~ N(+4 %, 1 %), so every overlap "
    "scale the host measures comes out too large by a few percent (1-5 % against the true ratio of the "
    "chunks' centre scales, about b_k / 2 and more), always in the same direction; plus per-pixel depth "
    "noise 1 %, pose noise (0.05°, 1 cm per frame), a 0.2° yaw bend per chunk, 2 % outliers and "
    "low-confidence sky. A constant per-step bias is exactly what the global solve's model estimates, so "
    "the *global* column is at its best here; the rows *zero-mean host error* and *slowly varying host "
    "bias* show it where that model does not hold. Pitch and roll drift (`SimConfig.attitude_drift`) is off "
    "except in the row *pitch/roll drift*: bends of N(0.3, 0.1)° of pitch and N(-0.2, 0.1)° of roll across "
    "every chunk and N(0, 0.1)° of each at every seam (`benchmarks/suite_cases.py`, ATTITUDE_DRIFT)."
)

_METRICS = ("ate_rmse", "scale_ratio_std", "scale_ratio_std_displacement", "rpe_trans_pct", "metric_scale_error",
            "sgia_pairs_used", "vertical_rmse", "final_height_error_pct")


def stat(values: Iterable[Any]) -> dict | None:
    """mean, sd (n - 1 in the denominator; 0 for one value), min, max, n of the finite values."""
    v = np.array([float(x) for x in values if x is not None and math.isfinite(float(x))])
    if v.size == 0:
        return None
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max()), "n": int(v.size)}


def aggregate(runs: Sequence[dict]) -> list[dict]:
    """One entry per (sequence, case, loop, method) with the stats over seeds of each metric."""
    groups: "OrderedDict[tuple, list[dict]]" = OrderedDict()
    for r in runs:
        groups.setdefault((r["sequence"], r["case"], r["loop"], r["method"]), []).append(r)
    out = []
    for (seq, case, loop, method), rs in groups.items():
        entry = {"sequence": seq, "case": case, "loop": loop, "method": method,
                 "n_frames": rs[0]["n_frames"], "seeds": [r["seed"] for r in rs]}
        for m in _METRICS:
            entry[m] = stat(r.get(m) for r in rs if "error" not in r)
        entry["failed"] = [{"seed": r["seed"], "error": r["error"]} for r in rs if "error" in r]
        out.append(entry)
    return out


# --------------------------------------------------------------------------- markdown
def _pm(s: dict | None, digits: int) -> str:
    if s is None:
        return "n/a"
    if s["n"] > 1:
        return f"{s['mean']:.{digits}f} ± {s['sd']:.{digits}f}"
    return f"{s['mean']:.{digits}f}"


def _cell(e: dict | None, key: str, digits: int) -> str:
    if e is None:
        return "n/a"
    failed = len(e.get("failed") or [])
    if failed == len(e["seeds"]):
        return "failed"
    text = _pm(e[key], digits)
    return text + (f" ({failed}/{len(e['seeds'])} failed)" if failed else "")


def _med(s: dict | None, digits: int) -> str:
    """``median [q1-q3]`` of a spread dict, or n/a."""
    if s is None:
        return "n/a"
    return f"{s['median']:.{digits}f} [{s['q1']:.{digits}f}-{s['q3']:.{digits}f}]"


def _accuracy_table(entries: Sequence[dict], key_cols: Sequence[str], row_keys: Sequence[tuple],
                    unavailable: dict[str, str]) -> list[str]:
    methods = list(METHODS)
    head = list(key_cols) + ["loop", "seeds"] + [f"ATE {METHOD_SHORT[m]}" for m in methods] \
        + [f"σ {METHOD_SHORT[m]}" for m in methods]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    index = {(e["sequence"], e["case"], e["loop"], e["method"]): e for e in entries}
    for key_values, seq, case in row_keys:
        for loop in LOOP_LABELS:
            cells = list(key_values) + [LOOP_LABELS[loop]]
            if loop in unavailable:
                lines.append("| " + " | ".join(cells + [f"TODO: not available ({unavailable[loop]})"]
                                               + [""] * (len(head) - len(cells) - 1)) + " |")
                continue
            es = [index.get((seq, case, loop, m)) for m in methods]
            if all(e is None for e in es):
                continue
            n_seeds = max(len(e["seeds"]) for e in es if e is not None)
            cells.append(str(n_seeds))
            cells += [_cell(e, "ate_rmse", 3) for e in es]
            cells += [_cell(e, "scale_ratio_std", 4) for e in es]
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def format_markdown(result: dict) -> str:
    """The suite's markdown: settings, accuracy per sequence, robustness, speed."""
    s = result["settings"]
    entries = result["summary"]["accuracy"]
    unavailable = {} if result["swiftvggt"]["available"] else {"swiftvggt": result["swiftvggt"]["reason"]}
    lines = [
        "<!-- generated by benchmarks/run_suite.py from suite.json; do not edit by hand -->",
        "",
        f"Generated by `{result['command']}` ({result['mode']} mode, {result['seconds']:.0f} s on "
        f"{result['machine']['cpus']} CPU cores). Simulated VGGT chunk predictions "
        f"({s['height']}x{s['width']} px, chunks of {s['chunk_size']} frames with {s['overlap']} overlap) along "
        "real KITTI odometry trajectories; ATE RMSE after Sim(3) Umeyama alignment, σ = standard deviation "
        "of the per-chunk scale ratio (the paper's drift measure); mean ± sd over seeds where there are several. "
        "Columns: *host* = the loop's own alignment alone (VGGT-Long: IRLS; SwiftVGGT: plain Umeyama Sim(3), it "
        "has no IRLS), *ground* = + SGIA from the ground height only, *g+w* = + SGIA ground + road width, "
        "*adaptive* = g+w with confidence-adaptive blending (these three: the paper's pairwise rule), "
        "*global* = SGIA's default, one robust solve of all chunk scales from the ground heights and the "
        "host's relative scales, with the attitude 'auto' (the chunks' systematic pitch turn, measured from "
        "their cameras' path over their own road, taken out where the run shows one: docs/sgia.md), *+att* = "
        "global with the attitude forced on (`SGIAConfig(attitude=True)`). \"failed\": the run raised an "
        "exception (the message is in suite.json).",
        "",
        ERROR_MODEL,
        "",
    ]
    seqs = []
    for e in entries:
        if e["case"] == "baseline" and e["sequence"] not in [x[0] for x in seqs]:
            seqs.append((e["sequence"], e["n_frames"]))
    lines.append("**Per sequence**")
    lines.append("")
    lines += _accuracy_table(entries, ["sequence", "frames"],
                             [((seq, str(n)), seq, "baseline") for seq, n in seqs], unavailable)
    rob = []
    for e in entries:
        if e["case"] != "baseline" and (e["sequence"], e["case"]) not in [(x[1], x[2]) for x in rob]:
            rob.append(((f"{e['sequence']}: {CASE_LABELS.get(e['case'], e['case'])}", str(e["n_frames"])),
                        e["sequence"], e["case"]))
    if rob:
        lines += ["", "**Robustness**", ""]
        lines += _accuracy_table(entries, ["case", "frames"], rob, unavailable)
    speed = result["summary"]["speed"]
    if speed:
        sp = result["speed_runs"]["plan"]
        lines += ["", f"**Speed** ({sp['repeats']} runs of each row on the first {sp['frames']} frames of "
                  f"{sp['sequence']}, all rows' runs in one seeded random order; median [interquartile range]; "
                  "wall time on this machine, shared with other work: load average "
                  f"{result['machine']['loadavg_start']} at the start)", "",
                  "| loop | method | host aligner [ms/pair] | SGIA [ms/chunk] | alignment [frames/s] |",
                  "|---|---|---|---|---|"]
        for r in speed:
            label = (f"{HOST_ALIGNER[r['loop']]} only" if r["method"] == "host" else METHOD_LABELS[r["method"]])
            lines.append(f"| {LOOP_LABELS[r['loop']]} | {label} | {_med(r['host_ms_per_pair'], 1)} | "
                         f"{_med(r['sgia_ms_per_chunk'], 1)} | {_med(r['fps'], 0)} |")
        if unavailable:
            lines.append(f"| SwiftVGGT | TODO: not available ({unavailable['swiftvggt']}) | | | |")
    lines += dense_lines(result["runs"])
    if result.get("plots"):
        lines += ["", "Plots (07, seed 0, VGGT-Long-style loop): " + ", ".join(
            f"`{name}`" for name in result["plots"].values()) + "."]
    if result.get("skipped"):
        lines += ["", "Notes: " + "; ".join(result["skipped"])]
    return "\n".join(lines) + "\n"
