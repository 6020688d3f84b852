"""Issue 14's scenarios, open loop (plan once + TV-LQR) against re-planning, on the whole graph.

    .venv/bin/python bench/bench_replan.py                         # all four, every mode, sim time at 0.2x
    .venv/bin/python bench/bench_replan.py --scenarios pull --modes open informed replan
    .venv/bin/python bench/bench_replan.py --sim-speed 1           # paced at real time
    .venv/bin/python bench/bench_replan.py --realtime --scenarios moving-target
    .venv/bin/python bench/bench_replan.py --out /tmp/replan --figures docs/img   # keep runs, draw figures
    .venv/bin/python bench/bench_replan.py --from /tmp/replan --figures docs/img  # table + figures again

Each row is one ``scripts/run_stack.py --scenario NAME [--replan] --summary-json --scenario-data``
run (purpose_tools/scenarios.py defines the scenarios). Modes: ``open`` (plan once for gravity,
TV-LQR only), ``informed`` (plan once for the force the scenario holds on the EE from its start,
``run_stack --force``, TV-LQR only: pull's 20 N; a scenario without one has no informed row) and
``replan`` (the gravity-only first plan, then ``--replan``). Default clock: simulated time paced at
``--sim-speed`` 0.2 x real time. Why slower than real time: a re-plan is a wall-clock solve
(0.15-0.7 s alone, 1.5-2.8 s inside the graph on this shared 2-core machine at load 3-5), and
the splice is ``--replan-lead`` (0.8 s) of the *driver's* clock after the state; at 0.2x the
solver gets 5x the wall time per simulated second, i.e. this emulates a machine on which the
solve fits the lead. ``--realtime`` measures what this machine does in real time. The table says
which clock each row ran on.

Columns: final EE error to the final target; re-planned segments published / spliced in /
dropped late; state -> ready at the tracker p50 / p99 (the driver's clock); the largest
reference jump at a splice; peak measured |spring torque| per joint (execution and settling); the
largest excess over the torque-speed envelope; the scenario's own figure (push: largest EE
deviation from the first plan and the time back within 1 cm; heavy-payload: the final payload
estimate; pull: the force the first plan was made for as the tracker reads it off the plan
(``planned_external_force_n``) against the estimated one, the first plan's peak torque against the
measured, the force direction re-planned for, from straight down, and the excursion outside the
joint range); late commands (every run
counts them; the real-time deadline counters with ``--realtime``); run_stack's exit code (1: the
arm ended more than 2 cm from the final target).

``--figures DIR`` draws ``DIR/scenario_<name>.png`` per scenario from the runs' arrays: the EE
path (first plan, re-planned segments, measured both ways), the planned segments over time (EE x
and y of each segment from its splice, with the measured), and the applied vs estimated external
force (and payload); for ``pull`` also the poses along the lift with their force ellipses.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from purpose_ros.localhost import child_env  # noqa: E402
from purpose_tools import scenarios as _scenarios  # noqa: E402

MODES = ("open", "informed", "replan")
COLOURS = {"open": "tab:orange", "informed": "tab:green", "replan": "tab:blue"}
STYLES = {"open": "--", "informed": ":", "replan": "-"}


def mode_applies(name: str, mode: str) -> bool:
    """``informed`` needs a force the scenario holds from its start (pull); the others every scenario."""
    return mode != "informed" or _scenarios.SCENARIOS[name].expected_force_n is not None


def run_one(name: str, mode: str, out: Path, args: argparse.Namespace) -> dict[str, Any]:
    stem = out / f"{name}_{mode}"
    cmd = [sys.executable, str(REPO / "scripts" / "run_stack.py"), "--scenario", name,
           "--domain-id", str(args.domain_id), "--summary-json", f"{stem}.json",
           "--scenario-data", f"{stem}.npz", "--log-dir", f"{stem}_logs",
           "--startup-timeout", str(args.startup_timeout)]
    if not args.realtime:
        cmd += ["--sim-time", "--sim-speed", str(args.sim_speed)]
    if mode == "replan":
        cmd += ["--replan"]
    if mode == "informed":
        force = _scenarios.SCENARIOS[name].expected_force_n
        assert force is not None, name
        cmd += ["--force", *(repr(float(f)) for f in force)]
    t0 = time.monotonic()
    load = os.getloadavg()
    proc = subprocess.run(cmd, cwd=REPO, env=child_env(domain_id=args.domain_id), capture_output=True, text=True,
                          timeout=900)
    (out / f"{name}_{mode}.log").write_text(proc.stdout + proc.stderr)
    meta = {"exit": proc.returncode, "wall_s": time.monotonic() - t0, "load": load,
            "clock": "realtime" if args.realtime else f"sim x{args.sim_speed:g}",
            "utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}
    (out / f"{name}_{mode}.meta.json").write_text(json.dumps(meta))
    print(f"{name} {mode}: exit {proc.returncode} after {meta['wall_s']:.0f} s", file=sys.stderr)
    return meta


def _f(x: Any, fmt: str = "{:.3g}") -> str:
    if x is None:
        return "-"
    if isinstance(x, list):
        return "[" + ", ".join(_f(v, fmt) for v in x) + "]"
    return fmt.format(x)


def row(name: str, mode: str, out: Path) -> str | None:
    p = out / f"{name}_{mode}.json"
    meta_p = out / f"{name}_{mode}.meta.json"
    meta = json.loads(meta_p.read_text()) if meta_p.exists() else {}
    if not p.exists():
        return f"| {name} | {mode} | {meta.get('clock', '-')} | no summary (exit {meta.get('exit')}) |" + " |" * 10
    s = json.loads(p.read_text())
    rp = s.get("replan") or {}
    fig = s.get("scenario_figures") or {}
    lat = rp.get("latency_s") or {}
    env = (fig.get("limit_excursions") or {}).get("envelope_max_nm")
    own = "-"
    if name == "push" and fig.get("push"):
        parts = []
        for key, what in (("push", "the first plan"), ("push_from_reference_in_force", "the reference in force")):
            pm = fig.get(key)
            if not pm or pm.get("max_deviation_m") is None:
                continue
            b1, b2 = pm.get("time_back_within_s"), pm.get("time_back_within_1mm_s")
            never1 = "never" if b1 is None else f"{b1:.2f} s"
            never2 = "never" if b2 is None else f"{b2:.2f} s"
            parts.append(f"from {what}: {pm['max_deviation_m'] * 1e3:.1f} mm, within 1 cm after {never1}, "
                         f"1 mm after {never2}")
        own = "; ".join(parts)
    elif name == "heavy-payload" and fig.get("payload_estimate_kg"):
        pe = fig["payload_estimate_kg"]
        at1 = next((x["value"] for x in pe["samples"] if abs(x["t_s"] - 1.0) < 0.05), None)
        own = f"estimate {_f(at1, '{:.2f}')} kg at 1 s, {_f(pe['final'], '{:.2f}')} kg final (7.5 applied)"
    elif name == "pull" and fig.get("pull"):
        pu = fig["pull"]
        lim = fig.get("limit_excursions") or {}
        own = (f"planned for {_f(s.get('planned_external_force_n'), '{:.1f}')} N, estimated "
               f"{_f(pu['estimated_force_mean_n'], '{:.1f}')} N; first plan's peak torque "
               f"{_f(s.get('planned_peak_abs_torque_nm'), '{:.1f}')} Nm; direction "
               f"{_f(pu['force_direction_deg_from_down'], '{:.1f}')} deg from down; outside the range "
               f"{_f(lim.get('range_max_rad'), '{:.3f}')} rad ({lim.get('range_samples', '-')} samples)")
    elif name == "moving-target":
        own = f"final q {_f(s.get('measured_final_ee_position_m'), '{:.3f}')} m"
    misses = s.get("deadline_misses") or {}
    miss = ", ".join(f"{k.split('.')[-1]} {v}" for k, v in misses.items() if v)
    spl = "-" if mode != "replan" else f"{rp.get('segments_published')} / {rp.get('count')} / {rp.get('dropped')}"
    latency = "-" if mode != "replan" else f"{_f(lat.get('p50'), '{:.2f}')} / {_f(lat.get('p99'), '{:.2f}')} s"
    jump = "-" if mode != "replan" or rp.get("max_splice_jump_rad") is None else \
        f"{rp['max_splice_jump_rad'] * 1e3:.1f} mrad"
    err = s.get("final_ee_error_m")
    return (f"| {name} | {mode} | {meta.get('clock', s.get('clock'))} | "
            f"{'-' if err is None else f'{err * 1e3:.2f} mm'} | {spl} | {latency} | {jump} | "
            f"{_f(fig.get('peak_abs_torque_nm'), '{:.1f}')} Nm | {_f(env, '{:.2f}')} Nm | {own} | "
            f"{miss or '0'} | {meta.get('exit', '-')} |")


def table(names: list[str], modes: list[str], out: Path) -> str:
    lines = ["| scenario | mode | clock | final EE error | re-plans published / spliced / dropped | "
             "state -> ready p50 / p99 | splice jump | peak \\|torque\\| | envelope excess | scenario figure | "
             "misses | exit |", "|" + "---|" * 13]
    for n in names:
        for m in modes:
            if not mode_applies(n, m):
                continue
            r = row(n, m, out)
            if r:
                lines.append(r)
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def _load(out: Path, name: str, mode: str) -> dict[str, Any] | None:
    p = out / f"{name}_{mode}.npz"
    if not p.exists():
        return None
    with np.load(p, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["segments"] = [(d[f"seg{i}_t_s"], d[f"seg{i}_q"]) for i in range(int(d["n_segments"]))]
    return d


def _force_ellipse(q: np.ndarray, lengths: np.ndarray, u_max: np.ndarray, scale: float) -> np.ndarray:
    """Force ellipse at the EE of pose q: the forces |W^-1 J^T F| <= 1 (W = diag u_max), drawn
    as points (n, 2) around the EE, ``scale`` m per 100 N."""
    from purpose_planner.manipulability import jacobian_np

    J = jacobian_np(q, lengths)[0]
    Jw = J / u_max[None, :]
    A = Jw @ Jw.T  # F^T A F <= 1
    w, V = np.linalg.eigh(A)
    th = np.linspace(0, 2 * np.pi, 100)
    circle = np.stack([np.cos(th), np.sin(th)])
    # along a stretched arm the structure carries any force (radius -> infinity): capped at 400 N
    F = V @ (circle * np.minimum(1.0 / np.sqrt(np.maximum(w, 1e-12)), 400.0)[:, None])
    return (F * scale / 100.0).T


def figure(name: str, out: Path, fig_dir: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from purpose_robot.description import REFERENCE_ROBOT

    L = REFERENCE_ROBOT.lengths_m
    runs = {m: _load(out, name, m) for m in MODES}
    if not any(runs.values()):
        return None
    base = runs["replan"] or runs["open"]
    assert base is not None
    pull = name == "pull"
    ncol = 4 if pull else 3
    fig = plt.figure(figsize=(21 if pull else 15, 5.6))
    gs = fig.add_gridspec(2, ncol, width_ratios=[1.0, 1.2, 1.2, 1.4] if pull else [1.0, 1.2, 1.2])
    ax_path, ax_force = fig.add_subplot(gs[:, 0]), fig.add_subplot(gs[:, 2])
    ax_time = fig.add_subplot(gs[0, 1])
    ax_y = fig.add_subplot(gs[1, 1], sharex=ax_time)
    colours = COLOURS
    p_plan = _scenarios.ee_position_m(base["plan_q"], L)
    ax_path.plot(p_plan[:, 0], p_plan[:, 1], "k--", lw=1.2, label="first plan")
    ax_time.plot(base["plan_t_s"], p_plan[:, 0], "k--", lw=1.0, label="first plan")
    ax_y.plot(base["plan_t_s"], p_plan[:, 1], "k--", lw=1.0)
    ri = runs.get("informed")
    if ri is not None:   # the first plan made for the expected force
        p_inf = _scenarios.ee_position_m(ri["plan_q"], L)
        ax_path.plot(p_inf[:, 0], p_inf[:, 1], "--", color="darkgreen", lw=1.2, label="first plan, informed")
        ax_time.plot(ri["plan_t_s"], p_inf[:, 0], "--", color="darkgreen", lw=1.0, label="first plan, informed")
        ax_y.plot(ri["plan_t_s"], p_inf[:, 1], "--", color="darkgreen", lw=1.0)
    rr = runs["replan"]
    if rr is not None and rr["segments"]:
        spliced = set(np.round(rr["spliced_at_s"], 3).tolist())
        cmap = plt.get_cmap("viridis")
        n = len(rr["segments"])
        labelled: set[float] = set()
        starts = {round(float(t[0]), 3) for t, _ in rr["segments"]}
        # a few starts: one legend entry each; many (a splice every sample, 20 Hz): one entry for
        # the spliced and one for the others, the colour the splice's time
        few = len(starts) <= 8
        took_n = len(starts & spliced)
        for i, (ts, qs) in enumerate(rr["segments"]):
            ps = _scenarios.ee_position_m(qs, L)
            took = round(float(ts[0]), 3) in spliced
            c = cmap(i / max(n - 1, 1))
            ls = "-" if took else ":"
            # one legend entry per start: real-time iterations for the same splice supersede one
            # another at the tracker (docs/replanning.md), dozens of segments on a few starts
            start = round(float(ts[0]), 3)
            lab = None
            if few and start not in labelled:
                labelled.add(start)
                k = sum(round(float(t[0]), 3) == start for t, _ in rr["segments"])
                lab = f"re-planned from {ts[0]:.2f} s ({k} segment{'s' if k > 1 else ''}, " \
                      f"{'spliced' if took else 'not spliced'})"
            elif not few and took not in labelled:
                labelled.add(took)
                lab = (f"re-planned, spliced ({took_n} of {len(starts)} starts; colour: time)" if took
                       else f"re-planned, not spliced ({len(starts) - took_n})")
            ax_path.plot(ps[:, 0], ps[:, 1], ls, color=c, lw=1.0, alpha=0.9)
            ax_time.plot(ts, ps[:, 0], ls, color=c, lw=1.3, label=lab)
            ax_y.plot(ts, ps[:, 1], ls, color=c, lw=1.3)
            for ax in (ax_time, ax_y):
                ax.axvline(ts[0], color=c, lw=0.5, alpha=0.5)
    for m, d in runs.items():
        if d is None:
            continue
        p = _scenarios.ee_position_m(d["q"], L)
        ax_path.plot(p[:, 0], p[:, 1], color=colours[m], lw=2.0, alpha=0.8, label=f"measured, {m}")
        ax_time.plot(d["t_s"], p[:, 0], color=colours[m], lw=2.0, alpha=0.5, label=f"measured, {m}")
        ax_y.plot(d["t_s"], p[:, 1], color=colours[m], lw=2.0, alpha=0.5)
    tgt = base["final_target_m"]
    ax_path.plot(*_scenarios.MOVING_TARGET_FROM_M, "kx", ms=9, label="target (0, 0.86)")
    if name == "moving-target":
        ax_path.plot(tgt[0], tgt[1], "r*", ms=12, label="moved target (0.10, 0.80)")
        ax_path.set_xlim(-0.2, 0.25)
        ax_path.set_ylim(0.55, 0.92)
    else:
        ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.set_xlabel("EE x (m)")
    ax_path.set_ylabel("EE y (m)")
    ax_path.set_title("EE path")
    ax_path.legend(fontsize=7, loc="lower left")
    ax_y.set_xlabel("time since the execution's start (s)")
    ax_time.set_ylabel("EE x (m)")
    ax_y.set_ylabel("EE y (m)")
    ax_time.set_title("planned segments over time (each from its splice)")
    ax_time.legend(fontsize=6, loc="upper left")
    if name == "moving-target":
        ax_y.set_ylim(0.5, 0.9)
    for m, d in runs.items():
        if d is None:
            continue
        ls = STYLES[m]
        ax_force.plot(d["applied_t_s"], d["applied_force_n"][:, 0], color="k", ls=ls, lw=1.0,
                      label=f"applied fx ({m})")
        ax_force.plot(d["est_t_s"], d["est_force_n"][:, 0], color=colours[m], ls=ls, lw=1.4,
                      label=f"estimated fx ({m})")
        ax_force.plot(d["est_t_s"], d["est_force_n"][:, 1], color=colours[m], ls=ls, lw=0.8, alpha=0.6,
                      label=f"estimated fy ({m})")
    ax_force.set_xlabel("time since the execution's start (s)")
    ax_force.set_ylabel("external force on the EE (N)")
    ax_force.set_xlim(-0.2, float(base["t_s"][-1]))
    if name == "heavy-payload":
        ax_force.set_title("payload: applied vs estimated (and the EE force)")
        ax_kg = ax_force.twinx()
        for m, d in runs.items():
            if d is None:
                continue
            ls = STYLES[m]
            ax_kg.plot(d["applied_t_s"], d["applied_payload_kg"], color="tab:red", ls=ls, lw=1.0,
                       label=f"applied payload ({m})")
            ax_kg.plot(d["est_t_s"], d["est_payload_kg"], color="tab:green", ls=ls, lw=1.6,
                       label=f"estimated payload ({m})")
        ax_kg.set_ylabel("payload (kg)")
        ax_kg.set_ylim(5.0, 8.5)
        ax_kg.legend(fontsize=7, loc="lower right")
    else:
        ax_force.set_title("external force: applied vs estimated")
    ax_force.legend(fontsize=7, loc="upper right")
    if pull:
        ax_pose = fig.add_subplot(gs[:, 3])
        for m, d in runs.items():
            if d is None:
                continue
            for a in (1.0, 2.0, float(d["t_s"][-1])):
                i = int(np.argmin(np.abs(d["t_s"] - a)))
                q = d["q"][i]
                phi = np.cumsum(q)
                xs = np.r_[0.0, np.cumsum(L * np.sin(phi))]
                ys = np.r_[0.0, -np.cumsum(L * np.cos(phi))]
                ax_pose.plot(xs, ys, "-o", color=colours[m], ms=3, lw=1.5, alpha=0.7)
                e = _force_ellipse(q, L, REFERENCE_ROBOT.u_max, 0.05)
                ax_pose.plot(xs[-1] + e[:, 0], ys[-1] + e[:, 1], color=colours[m], lw=0.8, alpha=0.8)
        ax_pose.plot([], [], color=colours["open"], label="open loop (planned for gravity)")
        if runs.get("informed") is not None:
            ax_pose.plot([], [], color=colours["informed"], label="informed (planned once for the 20 N pull)")
        ax_pose.plot([], [], color=colours["replan"], label="re-planned (gravity + measured pull)")
        ax_pose.annotate("", xy=(0.25, 0.45), xytext=(0.05, 0.45),
                         arrowprops={"arrowstyle": "->", "color": "tab:red", "lw": 2})
        ax_pose.text(0.05, 0.5, "20 N pull", color="tab:red", fontsize=8)
        ax_pose.set_aspect("equal", adjustable="datalim")
        ax_pose.set_title("measured poses at 1.0 s, 2.0 s and the end with their force\n"
                          "ellipses (0.05 m per 100 N, cut at 400 N)")
        ax_pose.legend(fontsize=7, loc="lower left")
    fig.suptitle(f"scenario {name}: {_scenarios.SCENARIOS[name].description}", fontsize=11)
    fig.tight_layout()
    fig_dir.mkdir(parents=True, exist_ok=True)
    path = fig_dir / f"scenario_{name}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", choices=_scenarios.NAMES, default=list(_scenarios.NAMES))
    ap.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    ap.add_argument("--sim-speed", type=float, default=0.2, help="simulated time paced at this x real time")
    ap.add_argument("--realtime", action="store_true", help="real time instead of simulated time")
    ap.add_argument("--domain-id", type=int, default=31)
    ap.add_argument("--startup-timeout", type=float, default=300.0, metavar="S",
                    help="run_stack --startup-timeout (default 300 s: the re-planner's warm-up builds a real-time "
                         "iteration per grid, 120 s were not enough at load 13)")
    ap.add_argument("--out", type=Path, help="keep the runs' summaries and arrays here (default: a temp folder)")
    ap.add_argument("--from", dest="from_dir", type=Path, help="no runs: the table (and figures) from this folder")
    ap.add_argument("--figures", type=Path, metavar="DIR", help="draw DIR/scenario_<name>.png")
    args = ap.parse_args(argv)
    out = args.from_dir or args.out or Path(tempfile.mkdtemp(prefix="bench_replan_"))
    out.mkdir(parents=True, exist_ok=True)
    if args.from_dir is None:
        for n in args.scenarios:
            for m in args.modes:
                if mode_applies(n, m):
                    run_one(n, m, out, args)
    print(f"runs in {out}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load "
          f"{' '.join(f'{v:.2f}' for v in os.getloadavg())}\n")
    print(table(args.scenarios, args.modes, out))
    if args.figures is not None:
        for n in args.scenarios:
            p = figure(n, out, args.figures)
            if p is not None:
                print(f"figure: {p}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
