"""The external-force and payload estimator against the simulator (prints the table of
docs/purpose_control.md "Estimation"). ROS-free, about 15 s.

    .venv/bin/python bench/bench_estimation.py

The scenarios are those of ``tests/test_estimation.py`` (its helpers are reused): the arm held
by the driver's hold law in a bent pose, or moved by the tracker, on the SEA simulator with 5
physics sub-steps; the estimator fed what /joint_states carries.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from test_estimation import BENT, K_O, held, hold_run, move_run, push  # noqa: E402

from purpose_control.estimation import EstimatorOptions, measure_cost  # noqa: E402


def main() -> int:
    t0 = time.time()
    rows: list[tuple[str, str]] = []
    step = hold_run(BENT, 3.5, events={0.5: held((30.0, 0.0)), 1.5: held((0.0, 0.0)), 2.5: push((-25.0, 0.0), 0.2)})
    e = step.error(1.0, 1.5)
    rows.append(("step 30 N along x, held (bent pose, at rest): steady-state error, mean / max",
                 f"{np.abs(e.mean(0)).max():.3f} / {np.abs(e).max():.3f} N"))
    rows.append(("  time to 63 % (step on / off)",
                 f"{step.rise_ms(0.5, 0, 30.0):.0f} / {step.rise_ms(1.5, 0, 0.0, start=30.0):.0f} ms "
                 f"(1/K_o = {1e3 / K_O:.0f} ms + the 1 ms tick)"))
    rows.append(("push -25 N along x for 0.2 s: peak seen, payload moved",
                 f"{-step.force_n[step.window(2.5, 2.75), 0].min():.2f} N, "
                 f"{np.abs(step.payload_kg - 6.0).max():.3f} kg"))
    rows.append(("no force at rest: largest estimate", f"{np.abs(step.force_n[step.window(0.1, 0.5)]).max():.3f} N"))

    def ramp(to: tuple[float, float]) -> dict:
        return {0.5 + i * 1e-3: held((to[0] * i / 1000, to[1] * i / 1000)) for i in range(1001)}

    r = hold_run(BENT, 2.0, events=ramp((20.0, 0.0)))
    lag = -r.error(0.7, 1.5)[:, 0]
    rows.append(("ramp 0 -> 20 N along x in 1 s: lag mean / max (rate / K_o = 0.40 N)",
                 f"{lag.mean():.3f} / {lag.max():.3f} N"))
    d = hold_run(BENT, 2.0, events=ramp((15.0, 10.0)), options=EstimatorOptions(payload_kg=6.0, estimate_payload=False))
    lag2 = -d.error(0.7, 1.5).mean(0)
    rows.append(("ramp 0 -> (15, 10) N in 1 s, payload fit off: lag x / y (0.30 / 0.20 N)",
                 f"{lag2[0]:.3f} / {lag2[1]:.3f} N"))

    quiet = move_run()
    rows.append(("tracked 2 s move out of hanging, no force: largest estimate",
                 f"{np.abs(quiet.force_n).max():.3f} N (payload {np.abs(quiet.payload_kg - 6).max():.3f} kg off)"))
    pm = move_run(push_at_s=1.0)
    rows.append(("  push 30 N along x for 0.2 s at 1.0 s: time to 63 %, error while held / after",
                 f"{pm.rise_ms(1.0, 0, 30.0):.0f} ms, {np.abs(pm.error(1.08, 1.2)).max():.2f} / "
                 f"{np.abs(pm.error(1.35, 4.0)).max():.2f} N"))

    v_on = hold_run(BENT, 4.5, events={0.5: held((0.0, -20.0))})
    i63 = int(np.argmax(v_on.payload_kg - 6.0 >= (1 - math.exp(-1)) * 20.0 / 9.81))
    rows.append(("held 20 N down (fit on): becomes payload, 63 % after / final payload",
                 f"{v_on.t_s[i63] - 0.5:.2f} s / {v_on.payload_kg[-1]:.3f} kg (6 + 2.04)"))
    vp = hold_run(BENT, 1.5, events={0.5: push((0.0, -20.0), 0.2)})
    rows.append(("push 20 N down for 0.2 s (fit on): payload moved", f"{vp.payload_kg[-1] - 6.0:+.3f} kg"))

    p75 = hold_run(BENT, 3.0, sim_payload_kg=7.5, model_payload_kg=6.0)
    rows.append(("7.5 kg, modelled 6 kg, at rest: payload after 3 s", f"{p75.payload_kg[-1]:.3f} kg"))
    c = hold_run(BENT, 4.0, events={0.5: lambda sim: sim.set_payload(7.5)})
    i63 = int(np.argmax(c.payload_kg - 6.0 >= (1 - math.exp(-1)) * 1.5))
    rows.append(("payload 6 -> 7.5 kg at rest: 63 % after / after 3.5 s / vertical force shown first",
                 f"{c.t_s[i63] - 0.5:.2f} s / {c.payload_kg[-1]:.3f} kg / "
                 f"{-c.force_n[c.window(0.5, 0.6), 1].min():.1f} N"))
    m = move_run(sim_payload_kg=7.5)
    rows.append(("7.5 kg through the tracked move planned for 6 kg: payload at 0.5 / 1.0 / 2.0 / 4.0 s",
                 " / ".join(f"{m.payload_kg[m.window(t, t + 0.001)][0]:.2f}" for t in (0.5, 1.0, 2.0, 3.999)) + " kg"))
    cost = measure_cost()
    rows.append(("cost of one update (median / lower quartile)",
                 f"{cost['median_us']:.1f} / {cost['lower_quartile_us']:.1f} us"))
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, K_o = {K_O:.0f}/s, payload time constant "
          f"{EstimatorOptions().payload_time_constant_s} s, SEA simulator with 5 sub-steps\n")
    print("| scenario | measured |\n|---|---|")
    for a, b in rows:
        print(f"| {a} | {b} |")
    print(f"\n({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
