"""Tables (markdown, also printed) and matplotlib plots from one benchmark run's results."""

from __future__ import annotations

import math
import os
import platform
import subprocess
import time
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

ANCHORS = ("highspy", "pyvrp", "ortools", "ompl")


def machine() -> dict[str, Any]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    vers = {}
    for p in (*ANCHORS, "numpy", "shapely", "ecops-companion"):
        try:
            vers[p] = version(p)
        except PackageNotFoundError:
            vers[p] = "not installed"
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, check=False,
                                cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    except OSError:
        commit = ""
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "platform": platform.platform(), "load": os.getloadavg(), "versions": vers,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "commit": commit,
            "nice": os.nice(0)}


def _md(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    def cell(x: object) -> str:
        if isinstance(x, float):
            if math.isnan(x):
                return "-"
            if math.isinf(x):
                return "inf"
            return f"{x:.3f}" if abs(x) < 10 else f"{x:.1f}"
        return str(x)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


# ------------------------------------------------------------------------------ allocation
def _solvers(row: dict[str, Any]) -> list[str]:
    return list(row["instances"][0]["results"]) if row["instances"] else []


def _vals(row: dict[str, Any], solver: str, key: str) -> np.ndarray:
    out = []
    for inst in row["instances"]:
        v = inst["results"][solver].get(key)
        out.append(np.nan if v is None else float(v))
    return np.array(out, float)


def alloc_table(row: dict[str, Any]) -> str:
    r = row["row"]
    head = f"**{r['name']}** — {r['vehicles']} vehicles, {r['targets']} targets" + (
        ", time windows" if r["windows"] else "") + f", {len(row['instances'])} instances"
    if row["missing"]:
        head += f" (not installed, skipped: {', '.join(row['missing'])})"
    rows = []
    for s in _solvers(row):
        ratio = _vals(row, s, "ratio")
        cpu = _vals(row, s, "cpu_s")
        feas = _vals(row, s, "feasible")
        rounds = _vals(row, s, "rounds")
        msgs = _vals(row, s, "messages")
        gain = _vals(row, s, "gain_ratio")
        rows.append([s, float(_med(ratio)) if np.isfinite(ratio).any() else math.nan,
                     float(_min(ratio)) if np.isfinite(ratio).any() else math.nan,
                     float(np.median(gain)), f"{feas.mean():.0%}",
                     float(np.median(cpu)), float(cpu.max()),
                     float(np.median(rounds)) if np.isfinite(rounds).any() else math.nan,
                     float(np.median(msgs)) if np.isfinite(msgs).any() else math.nan])
    return head + "\n\n" + _md(["solver", "J/best median", "J/best worst",
                                "gain ratio median", "feasible",
                                "CPU s median", "CPU s worst", "rounds median",
                                "messages median"], rows)


def _paired(row: dict[str, Any], a: str, b: str) -> np.ndarray:
    return np.array([i["results"][a]["J"] / i["results"][b]["J"]
                     if i["results"][b]["J"] > 0 else np.nan for i in row["instances"]])


def _med(x: np.ndarray) -> float:
    return float(np.nanmedian(x)) if np.isfinite(x).any() else math.nan


def _min(x: np.ndarray) -> float:
    return float(np.nanmin(x)) if np.isfinite(x).any() else math.nan


# ------------------------------------------------------------------------------ paths
def _path_stats(data: dict[str, Any], planner: str) -> list[tuple[float, float, float, float]]:
    """Per budget: (median ratio, worst ratio, feasible share, median cpu) over instances
    (an infeasible or missing path counts as ratio inf)."""
    out = []
    budgets = data["budgets_s"]
    for j in range(len(budgets)):
        r = np.array([row[planner][j][0] if row[planner][j][1] else np.inf
                      for row in data["rows"]])
        cpu = np.array([row[planner][j][2] for row in data["rows"]])
        out.append((float(np.median(r)), float(r.max()), float(np.isfinite(r).mean()),
                    float(np.median(cpu))))
    return out


PLANNERS = {"ours": "ours (evolutionary)", "BITstar": "OMPL BIT*", "RRTstar": "OMPL RRT*"}


def paths_table(data: dict[str, Any]) -> str:
    rows = []
    for p, label in PLANNERS.items():
        if p not in data["rows"][0]:
            continue
        for b, (med, worst, feas, cpu) in zip(data["budgets_s"], _path_stats(data, p),
                                              strict=True):
            rows.append([label, f"{b:g} s", med, worst, f"{feas:.0%}", cpu])
    return (f"{len(data['rows'])} crossings, turn radius {data['radius_m']:.0f} m; length / "
            "visibility-graph bound (infeasible counts as inf)\n\n"
            + _md(["planner", "budget (CPU)", "ratio median", "ratio worst", "feasible",
                   "CPU s used median"], rows))


# ------------------------------------------------------------------------------ real time
def preview_line(r: dict[str, Any]) -> str:
    """One line of `live.plan_preview` figures."""
    head = (f"plan preview {r['vehicles']} x {r['targets']}, --budget-s {r['budget_s']}: "
            f"wall {r['wall_s']:.1f} s, peak RSS {r['peak_rss_mb']:.0f} MB")
    if r["exit"] != 0:
        return head + f", exit {r['exit']}"
    return head + (f", planning {r['planning_s']:.1f} s, market "
                   f"{'converged' if r['converged'] else 'not converged'} after {r['rounds']} "
                   f"rounds, {r['unassigned']} targets unallocated")


def live_table(data: dict[str, Any]) -> str:
    rows = [[c["vehicles"], c["tasks"], c["plan_ms"], c["market_ms"], c["total_ms"],
             c["worst_ms"]] for c in data["cycles"]]
    pc = data["paper_cycle"]
    mem = data["memory"]
    mem_line = (f"`ecops-companion` RSS {mem['rss_mb']:.0f} MB, {mem['cpu_pct']:.1f} % CPU "
                f"over {mem.get('measured_s', 5.0):.0f} s ({mem['state']}, speed-up 1); its "
                f"`ecops-sitl run` {mem['sitl_rss_mb']:.0f} MB"
                if mem.get("ok") else f"daemon memory not measured: {mem.get('why')}")
    return ("CPU ms per vehicle per 1 Hz cycle (reroot + 10 generations + best(), plus its "
            "share of a trading round)\n\n"
            + _md(["vehicles", "targets", "plan ms", "market ms", "total ms median",
                   "total ms worst"], rows)
            + f"\n\nPaper's case (paper-fig11, one vehicle, 3 targets, 2 no-fly + 1 threat): "
            f"planning median {pc.get('plan_median_ms', math.nan):.1f} ms, worst "
            f"{pc.get('plan_worst_ms', math.nan):.1f} ms ("
            f"{pc.get('ms_per_generation', math.nan):.1f} ms per generation); with the "
            f"market part ({pc.get('market_median_ms', math.nan):.1f} ms) median "
            f"{pc['median_ms']:.1f} ms, worst {pc['worst_ms']:.1f} ms per cycle"
            + "".join(f"; {r['when']} (load average {r['load']:.1f}): planning median "
                      f"{r['plan_median_ms']:.1f} ms, with the market part "
                      f"{r['median_ms']:.1f} ms" for r in data.get("paper_cycle_runs", []))
            + ".\n\n"
            + mem_line
            + "".join(f"\n\n{preview_line(r)}" for r in data.get("preview", [])))


def _sitl_load(s: dict[str, Any], load: float | None) -> str:
    return "" if load is None else f"load average when the SITL rows started: {load:.1f}; "


def sitl_table(s: dict[str, Any]) -> str:
    if "external" in s:
        return f"from `{s['external']}` (exit {s['rc']}):\n\n```\n{s['stdout']}\n```"
    rows = [["max" if math.isinf(r["speedup"]) else f"{r['speedup']:g}", r["instances"],
             r["sim_s"], r["wall_s"], r["rtf"],
             r.get("rtf_steady", math.nan), r["cpu_pct_each"], int(r["rc"])]
            for r in s["rows"]]
    return (f"start-up of one instance: {s['startup_s']:.2f} s wall\n\n"
            + _md(["speed-up", "instances", "sim s", "wall s", "real-time factor",
                   "RTF without start-up", "CPU % each", "exit"], rows))


# ------------------------------------------------------------------------------ plots
def _plots(data: dict[str, Any], img: Path) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out: dict[str, str] = {}
    if data.get("alloc"):
        rows = data["alloc"]
        fig, axes = plt.subplots(len(rows), 1, figsize=(9, 2.6 * len(rows)), squeeze=False)
        for ax, row in zip(axes[:, 0], rows, strict=True):
            solvers = _solvers(row)
            vals = [_vals(row, s, "gain_ratio") for s in solvers]
            ax.boxplot(vals, orientation="horizontal", tick_labels=solvers, whis=(0, 100))
            r = row["row"]
            ax.set_title(f"{r['name']}: {r['vehicles']} vehicles, {r['targets']} targets",
                         fontsize=9)
            ax.tick_params(labelsize=7)
            ax.set_xlabel("gain ratio: (J - J_home) / (J_best - J_home)", fontsize=8)
        fig.tight_layout()
        fig.savefig(img / "alloc_ratio.png", dpi=110)
        plt.close(fig)
        out["alloc_ratio"] = "alloc_ratio.png"
        fig, ax = plt.subplots(figsize=(8, 4.5))
        for row in rows:
            for s in _solvers(row):
                cpu = float(np.median(_vals(row, s, "cpu_s")))
                ratio = float(np.median(_vals(row, s, "ratio")))
                ax.scatter(cpu, ratio, s=18)
                ax.annotate(f"{s.split(' (')[0]} [{row['row']['vehicles']}v{row['row']['targets']}t"
                            f"{' tw' if row['row']['windows'] else ''}]", (cpu, ratio),
                            fontsize=6)
        ax.set_xscale("log")
        ax.set_xlabel("median CPU s per instance")
        ax.set_ylabel("median J / best")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(img / "alloc_time_quality.png", dpi=110)
        plt.close(fig)
        out["alloc_time_quality"] = "alloc_time_quality.png"
    if data.get("paths"):
        p = data["paths"]
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.6))
        for key, label in PLANNERS.items():
            if key not in p["rows"][0]:
                continue
            st = _path_stats(p, key)
            b = p["budgets_s"]
            med = [x[0] if math.isfinite(x[0]) else np.nan for x in st]
            a1.plot(b, med, "o-", label=label)
            a2.plot(b, [100 * x[2] for x in st], "o-", label=label)
        a1.set_xscale("log")
        a2.set_xscale("log")
        a1.set_xlabel("CPU budget s")
        a2.set_xlabel("CPU budget s")
        a1.set_ylabel("median length / visibility bound")
        a2.set_ylabel("feasible %")
        a1.legend(fontsize=7)
        a1.grid(alpha=0.3)
        a2.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(img / "paths.png", dpi=110)
        plt.close(fig)
        out["paths"] = "paths.png"
    if data.get("cycles"):
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for nv in sorted({c["vehicles"] for c in data["cycles"]}):
            cs = [c for c in data["cycles"] if c["vehicles"] == nv]
            ax.plot([c["tasks"] for c in cs], [c["total_ms"] for c in cs], "o-",
                    label=f"{nv} vehicles")
        ax.axhline(50, color="grey", ls="--", lw=0.8)
        ax.set_yscale("log")
        ax.set_xlabel("targets in the mission")
        ax.set_ylabel("CPU ms per vehicle per cycle (median)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(img / "cycle_ms.png", dpi=110)
        plt.close(fig)
        out["cycle_ms"] = "cycle_ms.png"
    sitl: dict[str, Any] | None = data.get("sitl")
    if sitl and "rows" in sitl and sitl["rows"]:
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for n in sorted({r["instances"] for r in sitl["rows"]}):
            rs = [r for r in sitl["rows"] if r["instances"] == n and math.isfinite(r["speedup"])]
            ax.plot([float(r["speedup"]) for r in rs], [float(r["rtf"]) for r in rs], "o-",
                    label=f"{n} instance(s)")
        lim = max(r["speedup"] for r in sitl["rows"] if math.isfinite(r["speedup"]))
        ax.plot([1, lim], [1, lim], color="grey", ls="--", lw=0.8, label="keeps pace")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("requested speed-up")
        ax.set_ylabel("achieved real-time factor")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(img / "sitl_rtf.png", dpi=110)
        plt.close(fig)
        out["sitl_rtf"] = "sitl_rtf.png"
    return out


# ------------------------------------------------------------------------------ document
def _row(data: dict[str, Any], name: str) -> dict[str, Any] | None:
    return next((r for r in data.get("alloc", []) if r["row"]["name"] == name), None)


def headlines(data: dict[str, Any]) -> list[str]:
    """The closing note: each bar of issue 9 against what this run measured."""
    out: list[str] = []
    ours = "market + planner"
    for name in ("small, exact", "small, windows, exact"):
        row = _row(data, name)
        if row and ours in _solvers(row) and "exhaustive DP" in _solvers(row):
            r = _paired(row, ours, "exhaustive DP")
            hit = np.mean(r >= 0.98 - 1e-9)
            agree = "MILP (HiGHS)" in _solvers(row) and all(
                abs(i["results"]["MILP (HiGHS)"]["J"] - i["results"]["exhaustive DP"]["J"]) < 1e-6
                for i in row["instances"])
            out.append(f"- Bar ≥ 98 % of the optimum ({name}; exhaustive DP"
                       + (", equal to the HiGHS MILP on every instance" if agree else "")
                       + f"): ours median "
                       f"{_med(r):.1%}, worst {_min(r):.1%}; {hit:.0%} of "
                       f"instances at or above 98 % — "
                       f"{'met' if _min(r) >= 0.98 else 'not met on every instance'}.")
    for name in ("medium", "large", "medium, windows"):
        row = _row(data, name)
        if not row:
            continue
        sols = _solvers(row)
        mine = ours if ours in sols else "market + tour valuer"
        if mine not in sols:
            continue
        bits = []
        for anchor in [s for s in sols if s.startswith("PyVRP")]:
            r = _paired(row, mine, anchor)
            bits.append(f"{_med(r):.1%} of {anchor} (worst {_min(r):.1%})")
        verdict = []
        beaten: list[str] = []
        behind: list[str] = []
        for other in [s for s in sols if s.startswith("OR-Tools")] + ["greedy auction", "CBBA"]:
            if other in sols:
                r = _paired(row, mine, other)
                ahead, tied = np.mean(r > 1 + 1e-9), np.mean(abs(r - 1) <= 1e-9)
                verdict.append(f"{other} {_med(r):.1%} (ahead on {ahead:.0%}, tied {tied:.0%})")
                (beaten if _med(r) > 1.0 else behind).append(other)
        out.append(f"- {name} ({row['row']['vehicles']} vehicles, {row['row']['targets']} "
                   f"targets), {mine}: " + "; ".join(bits)
                   + ". Against " + "; ".join(verdict) + ". Bar ≥ 97 % of PyVRP: "
                   + ("met" if all(_med(_paired(row, mine, a)) >= 0.97
                                   for a in sols if a.startswith("PyVRP")) else "not met")
                   + " (median). Bar ahead of OR-Tools, greedy auction and CBBA (median): "
                   + (f"ahead of {', '.join(beaten)}" if beaten else "ahead of none")
                   + (f"; not ahead of {', '.join(behind)}" if behind else "") + ".")
    p = data.get("paths")
    if p and "BITstar" in p["rows"][0]:
        ours_st, bit_st = _path_stats(p, "ours"), _path_stats(p, "BITstar")
        cmp = []
        for b, o, t in zip(p["budgets_s"], ours_st, bit_st, strict=True):
            cmp.append(f"{b:g} s: ours {o[0]:.3f} ({o[2]:.0%} feasible) vs BIT* {t[0]:.3f} "
                       f"({t[2]:.0%})")
        met = all(o[0] <= t[0] for o, t in zip(ours_st, bit_st, strict=True))
        out.append("- Bar path length ≤ OMPL BIT*'s at equal budget (median length / bound): "
                   + "; ".join(cmp) + f" — {'met' if met else 'not met at every budget'}.")
    if data.get("paper_cycle"):
        pc = data["paper_cycle"]
        gen = pc.get("ms_per_generation", math.nan)
        load = data.get("paper_cycle_load")
        plan = pc.get("plan_median_ms", pc["median_ms"])
        out.append(f"- Bar planning cycle for the paper's case ≤ 50 ms CPU: planning "
                   f"(reroot + 10 generations + best()) median {plan:.1f} ms, worst "
                   f"{pc.get('plan_worst_ms', pc['worst_ms']):.1f} ms — "
                   f"{'met' if plan <= 50 else 'not met'} (median); the 10 generations are "
                   f"{10 * gen:.0f} ms of it ({gen:.1f} ms each). With the market's share of "
                   f"a trading round (pricing its sell bid: one value query per owned task, "
                   f"{pc.get('market_median_ms', math.nan):.0f} ms) median "
                   f"{pc['median_ms']:.1f} ms, worst {pc['worst_ms']:.1f} ms"
                   + (f"; the quieter of two measurements (before and after the pool), at a "
                      f"load average of {load:.1f} on the 2 cores (CPU time per cycle roughly "
                      "doubles when the other core's hyperthread sibling is busy)"
                      if load is not None else "") + ".")
    s = data.get("sitl")
    if s and s.get("rows"):
        best = max(s["rows"], key=lambda r: r["rtf"])
        paced = [r for r in s["rows"] if math.isfinite(r["speedup"])]
        worst50 = min((r["rtf"] for r in paced if r["speedup"] == max(x["speedup"]
                                                                       for x in paced)),
                      default=math.nan)
        out.append(f"- SITL: maximum real-time factor {best['rtf']:.0f} (`--max-speed`, "
                   f"{best['instances']} instance(s), start-up included); at speed-up "
                   f"{max(r['speedup'] for r in paced):g} the slowest of 1-4 instances "
                   f"reaches {worst50:.0f}.")
    return out


def _timing_note(data: dict[str, Any]) -> str:
    if "elapsed_parts_s" in data:  # an older run merged from two results files
        return (f"Run as two processes side by side: {data['elapsed_parts_s'][0] / 60:.1f} and "
                f"{data['elapsed_parts_s'][1] / 60:.1f} min.")
    note = f"Whole run: {data['elapsed_s'] / 60:.1f} min wall"
    if "pool_s" in data:
        note += (f" ({data['pool_s'] / 60:.1f} min of them the CPU-timed jobs, one per "
                 f"instance, on {data.get('jobs', 1)} worker processes; then the paper's "
                 "planning cycle and the SITL rows alone)")
    work = _work_s(data)
    if work > 0:
        note += (f". The solvers' own CPU (the VRP anchors: their wall-clock budgets) and "
                 f"the path planners' CPU add up to {work / 60:.1f} min, i.e. "
                 f"{work / 60 / max(data.get('jobs', 1), 1):.1f} min per worker had the "
                 "machine's two cores been ours; the rest of the pool's time is the "
                 "planning-cycle jobs, set-up, and the share other users' work took")
    return note + "."


def _work_s(data: dict[str, Any]) -> float:
    total = 0.0
    for row in data.get("alloc", []):
        for inst in row["instances"]:
            # CPU for our solvers and the exact ones; the VRP anchors stop on wall time
            total += sum(float(r.get("wall_s" if k.startswith(("PyVRP", "OR-Tools"))
                                     else "cpu_s", 0.0))
                         for k, r in inst["results"].items())
    p = data.get("paths")
    if p:
        for row in p["rows"]:
            total += float(row["ours"][-1][2])
            for k in ("RRTstar", "BITstar"):
                total += sum(float(x[2]) for x in row.get(k, []))
    return total


def write(data: dict[str, Any], out_dir: Path) -> Path:
    img = out_dir / "benchmarks"
    img.mkdir(parents=True, exist_ok=True)
    plots = _plots(data, img)
    m = data["machine"]
    vers = ", ".join(f"{k} {v}" for k, v in m["versions"].items())
    missing = [k for k in ANCHORS if m["versions"].get(k) == "not installed"]
    parts = [
        "# Benchmarks against the best",
        "",
        "Generated by `python -m bench" + (" --quick" if data["quick"] else "") + "` "
        "(see [How to run](#how-to-run)); every figure below comes from that one run. "
        "Do not edit by hand: the prose is in `bench/report.py`.",
        "",
        f"**Machine**: {m['cpu']}, {m['cores']} cores (shared), Python {m['python']}, "
        f"{m['platform']}; load average at start {m['load'][0]:.2f}; niceness {m['nice']}; "
        f"{m['date']}; commit {m['commit']}. "
        + _timing_note(data),
        "",
        f"**Versions**: {vers}."
        + (f" **Not installed** (their rows are skipped): {', '.join(missing)}."
           if missing else ""),
        "",
        "## Where we stand",
        "",
        *headlines(data),
        "",
        INTRO_FAIRNESS,
        "",
    ]
    if data.get("alloc"):
        parts += ["## Allocation + sequencing", "", ALLOC_TEXT, ""]
        for row in data["alloc"]:
            parts += [alloc_table(row), ""]
        if "alloc_ratio" in plots:
            parts += ["![J / best per solver](benchmarks/alloc_ratio.png)", "",
                      "![time vs quality](benchmarks/alloc_time_quality.png)", ""]
        parts += [ALLOC_DISCUSSION, ""]
    if data.get("paths"):
        parts += ["## Paths", "", PATHS_TEXT, "", paths_table(data["paths"]), ""]
        if "paths" in plots:
            parts += ["![paths](benchmarks/paths.png)", ""]
        parts += [PATHS_DISCUSSION, ""]
    if data.get("cycles"):
        parts += ["## Real time", "", live_table(data), ""]
        if "cycle_ms" in plots:
            parts += ["![cycle](benchmarks/cycle_ms.png)", ""]
        parts += [LIVE_DISCUSSION, ""]
    if data.get("sitl"):
        parts += ["## SITL", "", SITL_TEXT, "",
                  _sitl_load(data["sitl"], data.get("sitl_load")) + sitl_table(data["sitl"]),
                  ""]
        if "sitl_rtf" in plots:
            parts += ["![sitl](benchmarks/sitl_rtf.png)", ""]
    parts += [ISSUE14_REMEASURED, "", HOW_TO_RUN, ""]
    md = out_dir / "benchmarks.md"
    md.write_text("\n".join(parts))
    return md


INTRO_FAIRNESS = """\
**Repeatability.** Instances, solver seeds and the simulated network are fixed, and
`python -m bench` re-executes itself with `PYTHONHASHSEED=0`: the vehicle agent passes the
planner a `frozenset` of task ids whose iteration order (string hashes) decides the
planner's gene order and random-number use, so market + planner rows repeat exactly only with
the hash seed pinned. Each instance is one job in a pool of worker processes; results do not
depend on which worker ran it or when. What does vary with the machine's load is the
wall-clock-budgeted anchors (PyVRP, OR-Tools: how much CPU they got in their budget) and every
CPU-time figure (a busy hyperthread sibling slows a core).

**Fair by construction.** Same instances for every solver (fixed seeds); one objective
function, `bench.routing.evaluate`, scores every solver from its routes alone (no solver's own
objective value is used); CPU actually used is measured with `time.process_time` for
everyone. Budgets: ours and OMPL are stopped on CPU time; PyVRP's `MaxRuntime` and
OR-Tools' `time_limit` are wall-clock limits, so on this shared, loaded 2-core machine they
received less CPU than their nominal budget (the "CPU s" columns say how much): the
comparison is, if anything, tilted against them. Medians and
worst cases over ≥ 10 instances per row in full mode. J / best divides by the best J any
solver reached on that instance (the exact optimum where there is one). The gain ratio
(J − J_home) / (J_best − J_home), with J_home the value of every vehicle flying straight
home, is the share of the achievable improvement, defined even where the best J is not
positive; the bars use J / best (the stricter of the two here, as J_home < 0), the box
plots show the gain ratio."""

ALLOC_TEXT = """\
Prize-collecting multi-vehicle routing: vehicles airborne at random starts in a 4 km square
at t = 0, all end at home (the centre); 18 m/s, 900 s endurance (16.2 km), fuel value 300;
rewards 10-60, so far targets are not worth their fuel and choosing what to skip matters.
J = Σ rewards visited − fuel value × Σ flight time / endurance. Time-window variants:
Solomon-style windows opening in the first third of the endurance, 200-500 s wide; a vehicle
early at a target loiters (and burns fuel) until it opens; a late visit earns nothing.

Solvers: **market + planner** is ours: the market protocol (`ecops.fleet.Fleet`, the real
agents and codec over a simulated network) with each vehicle's evolutionary planner as its
valuer, then 30 generations of polishing; its routes are each plan's visiting order.
**market + tour valuer** is the same protocol with the exact straight-line tour valuer
(`TourValuer`, no windows, visits everything it owns). **Exhaustive DP** is the exact
optimum (Held-Karp per vehicle over every target subset, earliest on-time arrival with
loiters, then the best disjoint union over vehicles). **MILP (HiGHS)** is the exact arc
formulation with arrival-time precedence constraints; it agrees with the DP to the cent on
the no-window row; with windows its big-M relaxation is weak (30-60 s per 2-vehicle,
8-target instance on this machine, and once stopped short of the optimum), so the windows
row uses the DP alone.
**PyVRP** (prize-collecting, `required=False`) and **OR-Tools** (drop penalties, guided local
search) get the stated time budget; both see integer-scaled costs equal to ours. **Greedy
auction** (sequential single-item, Koenig et al. 2006) and **CBBA** (Choi, Brunet, How 2009,
with Johnson et al. 2012 bid warping for our non-submodular insertion scores) are ours, from
the papers, in `bench/auctions.py`. Rounds and messages: for the market, coordinator rounds
and every message delivered by the fleet harness; for the auction and CBBA, rounds and
point-to-point messages of a fully connected team."""

ALLOC_DISCUSSION = """\
**Why ours falls short where it does.** (1) The market allocates every task (the protocol
has no "nobody" owner); the planner may then skip an owned task, but nobody else picks it up,
so a task worth doing for another vehicle can end up skipped. The tour valuer cannot skip at
all, which is why market + tour valuer trails market + planner in prize-collecting rows and
collapses with windows (it does not know them). (2) Trades move at most
`max_bundle` = 2 tasks at once between two vehicles; the centralised solvers relocate and
exchange freely. (3) The planner prices a bundle with a short evolutionary run
(`value_query_generations` = 3) rather than an exact tour, so some bids are off. (4) With
windows the planner must find loiter loops by mutation; the VRP solvers wait for free in
their model. (5) The market's cost is its CPU: every bid is a planner query (a batch of
insertions, 8 heuristic seeds and 3 generations), and the sequential single-item allocation
needs one round per target, with every vehicle pricing every open target; the "CPU s" column
of market + planner is the whole team's CPU, for the whole allocation and trading.

**Why the large row has no market + planner.** It does not fit a 20-minute run. Measured on
this machine on 2026-12-16 (large instance 0, this planner): after 140 s of CPU the team
had answered 12,346 value queries and the market had not converged, the latest queries
taking about 2 s each. A query for a vehicle owning n tasks scores up to 8 × 2 × (n + 2)
insertion candidates, each sampled every 10 m over up to 16 km and tested against all n
tasks, then evolves 3 generations: the work grows with n², and once trading starts every
vehicle answers about 20 such queries a round. The large row therefore shows the same
protocol with the exact tour valuer, which is what the market costs without the planner."""

PATHS_TEXT = """\
Crossings from `bench.planner.instances.crossing` (3-6 convex no-fly polygons of 200-700 m
between a start with a heading and home in a 4 km field; turn radius 60 m), the same ones
`python -m bench.planner paths` uses. Lower bound: the visibility graph (turns on the spot, so
no flyable path is shorter). OMPL: Dubins state space, path-length objective, start with the
vehicle's heading, goal at home with the heading of the bound's last leg (ours may end with
any heading: a small advantage to ours), validity checked every 2 m with a 1.5 m margin;
given CPU budgets 0.1 / 1 / 5 s from a fresh start each. Ours is anytime: one run read at
each budget. Feasibility is decided for all by one check in `bench/pathplan.py` (densified
every 2 m from the path's own geometry; inside the field, no polygon touched, ends at home)."""

PATHS_DISCUSSION = """\
Ours seeds its population with visibility-graph detours (Dubins-completed), so it starts near
the bound and refines; RRT* and BIT* sample the whole 3-D state space and need time to find
the narrow passages. Where BIT* is shorter at the longest budget it is because it keeps
converging toward the Dubins optimum, while our genome (a few free segments per leg + a
turn-then-straight completion) cannot represent every Dubins shortest path exactly."""

LIVE_DISCUSSION = """\
A cycle's planning part is almost flat in team size (each vehicle plans only its own tasks)
and grows with the tasks a vehicle owns; the market part (value queries for sell and buy
bids) is what grows with the number of tasks per vehicle, and it dominates when a few vehicles
share many targets. The daemon bounds each tick by a CPU budget rather than a generation
count (`companion/planning.py`), so a slower cycle means fewer generations per second, not
a missed deadline."""

SITL_TEXT = """\
`ecops-sitl run --speedup S --duration D` (JSBSim fixed-wing, MAVLink out to a free local UDP
port, nothing listening), 1-4 instances at once, each asked to simulate D = S × the target
wall time; real-time factor = D / wall time of the slowest (start-up included; the next
column removes the one-instance start-up time). `--max-speed` rows: no pacing, the ceiling on
this machine. CPU % is per instance (children's rusage over the wall time). The rows run
after every other part of the benchmark, so none of our own work competes with them; other
users of the shared machine may."""

ISSUE14_REMEASURED = "\n".join([  # measured by hand: kept, not regenerated, by `python -m bench`
    '## Issue 14 table, re-measured',
    '',
    'Measured by hand on 2026-12-25 (10:29-10:36 UTC), commit 7e5f9ef (main) and 33c426d (the',
    "budget fix below), not by `python -m bench`; the shared 2-core machine ran other helpers'",
    'flights meanwhile (1-minute load average given per row). Scenarios from',
    '`bench/scenario_gen.random_scenario` with `np.random.default_rng(14)`, no threats',
    "(`field_size_m` is the range the field's width and height are drawn from):",
    '',
    '```',
    '8x16:          random_scenario(rng, 8, 16, 2, 0, field_size_m=(5000.0, 6000.0))',
    '8x48:          random_scenario(rng, 8, 48, 0, 0, field_size_m=(9000.0, 9000.0))',
    '8x200:         random_scenario(rng, 8, 200, 0, 0, field_size_m=(9000.0, 9000.0))',
    ('8x16-3000nofly: random_scenario(rng, 8, 16, 3000, 0, field_size_m=(40000.0, 40000.0), '
     'clearance_m=150.0)'),
    'prlimit --as=6000000000 -- nice -n 19 /usr/bin/time -v \\',
    '    groundstation plan SCEN.toml --json --budget-s B --out PLAN.json',
    '```',
    '',
    '| case | issue 14 (3d1b0be) | now (7e5f9ef) | load |',
    '|---|---|---|---|',
    ('| plan 8 x 16, 6 x 5 km, 2 no-fly, `--budget-s 10` | 160 s wall (no budget) | 5.4 s / 7.0 '
     's wall (two runs), 93-95 MB peak RSS, converged in 23 rounds, 16/16 assigned, J 2089.3 | '
     '3.0 / 0.8 |'),
    ('| plan 8 x 48, 9 x 9 km, `--budget-s 30` | killed after 402 s at 24 GB (no budget); still '
     'running at 150 s with `--budget-s 20` | 30.5 s / 30.3 s wall, 173-178 MB, 48/48 assigned, '
     'J 6321.8, not converged (54-64 rounds) | 2.9 / 0.7 |'),
    ('| plan 8 x 200, 9 x 9 km, `--budget-s 5` | > 200 s | 5.61 s wall (12 % over: start-up '
     'outside the budget); with 33c426d 5.19 s twice (4 % over), 99-126 MB, 65-67 assigned, '
     '133-135 listed unassigned, J 11786-12106 | 2.3 / 0.8 |'),
    ('| plan 8 x 16 with 3,000 no-fly areas, `--budget-s 10` | 98 s | **fails**: `MemoryError` '
     'traceback after 15 s at 4.2 GB (6 GB cap) building the visibility graph (`np.tile` of '
     '16,160 corners: 16,160 x 32,320 floats; the segment test would then need 32 TiB) | 0.8 |'),
    ('| `ecops-companion` holding 8 x 200 (uav1, one daemon, real `ecops-sitl run`, speed-up 1, '
     '`watchdog_s = 10`; `/tmp` script below), 90 s | "not petting the watchdog" 9 times in 45 '
     's | **still stalls**: 17 times in 85 s (every check from 3 s after its term began: '
     '`coordination-10hz, offline-5hz stalled`); 104 % of a core; 7 planning ticks (94 '
     'generations) in 90 s; RSS 114-130 MB. The event loop itself is idle (py-spy): both timers '
     'await one market step on the worker thread | 2.3-1.4 |'),
    ('| the same with bcdff5a (state `loops`), 60 s | - | 11 times in 55 s; `loops` at the last '
     'state save: `coordination-10hz` 22 ticks, `overdue_s` 52.8; `offline-5hz` 12 ticks, '
     '`overdue_s` 52.6; `waypoints-1hz` 56 ticks and `separation-2hz` 110, worst lag 0.05 / '
     '0.08 s (they never wait for the worker); 57 % of a core | 2.3-6.0 |'),
    ('| an idle daemon holding before activation (`scenarios/paper-fig13.toml`, same set-up), '
     '60 s | 56 % of a core | 3.6 % of a core, 111 MB; 221 of 265 planning ticks skipped '
     'converged; `coordination-10hz` 540 ticks, 12 periods skipped, worst lag 0.90 s; no '
     'watchdog miss | 2.3-6.0 |'),
    ('| `ecops-companion` holding 8 x 16 with 3,000 no-fly areas | (not measured) | **dies** at '
     'mission load: 4.1 GB RSS at 10 s, 10 GB at 30 s, then a `MemoryError` traceback '
     '(visibility graph: 32.4 TiB asked) | 0.9 |'),
    '',
    '`--budget-s` now bounds the wall time within 10 % on every case that runs (2-4 % over; the',
    "rest is writing the JSON). Where the daemon's step goes (py-spy, 9 dumps of the worker thread",
    '`brain_0`, all in the same stack): `MarketCoordination.step` -> `MarketNode.handle_timer` ->',
    ('`_settle` -> `VehicleAgent._bid_auction` -> `PlannerValuer.value_of` -> '
     '`VehiclePlanner._query`'),
    '-> `_evaluate_all` -> `objective.evaluate`. One value query of a 31-task bundle on this',
    'mission costs 1.9 s CPU (35 route evaluations of 25-50 ms each, cProfile), a singleton 19 ms,',
    "`insertion_gains` for all 200 candidates 1.3 ms. The daemon's market values every candidate",
    "exactly (`value_shortlist = 0`; the preview uses 1 without windows), and a lone coordinator's",
    'whole initial auction runs inside one `_settle` call. On 7e5f9ef the daemon published no',
    'loop-lag figures (state.json had `planning.last_tick_ms` only; the watchdog log line was the',
    'only sign); bcdff5a adds `loops` to the state (docs/companion.md, "State").',
    '',
    'The daemon runs: `ecops-sitl run --out udpout:127.0.0.1:PORT --seed 1` and `ecops-companion',
    '--config C.toml` (both `nice -n 19`), C.toml as `bench/live.py` `companion_memory` writes it',
    'with the scenario above, `[runtime] speedup = 1, watchdog_s = 10.0`; RSS and CPU from',
    '`/proc/PID`, `py-spy dump --pid PID` every 10 s, `loops` from `STATE_DIR/state.json`.',
])

HOW_TO_RUN = """\
## How to run

```
pip install -e '.[bench]'        # highspy, pyvrp, ortools, ompl (wheels, CPython 3.11 x86-64)
nice python -m bench             # full run (~20 min): tables, docs/benchmarks.md + docs/benchmarks/
nice python -m bench --jobs 1    # the same in one process (the default pool has 2 workers)
nice python -m bench --quick     # smoke run, a few minutes, into build/bench-quick/
python -m bench --only paths     # one section (alloc, paths, live, sitl)
python -m bench.planner all        # the planner-only benchmark (speed, paths, tour)
```

Anchors missing from the environment are skipped and named at the top of this file. On this
machine (CPython 3.11.7, Linux x86-64) `pip install` took all four from PyPI as binary
wheels: highspy 1.16.0, pyvrp 0.14.1, ortools 9.15.6755, ompl 2.0.1 — none had to be built
from source or left out. OMPL 2.0.1's nanobind bindings print "leaked function" notices at
interpreter exit; they are harmless. OMPL's own time limit is wall-clock and a Python
termination callback deadlocks these bindings, so `bench/pathplan.py` resumes `solve()`
until the CPU budget is spent."""
