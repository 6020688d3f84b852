"""Dynamics backends side by side (issue 15, item 2): hand-written CasADi vs adam-generated CasADi
vs Pinocchio, for the reference arm.

    .venv/bin/python bench/bench_dynamics_backends.py [--calls 4000] [--no-codegen]
                                                      [--robots reference_arm planar4_arm panda]

For M(q), inverse dynamics (hand: recursive Newton-Euler ``rnea``; adam: CRBA M qdd + reduced
RNEA bias, the only inverse dynamics adam's CasADi backend has; Pinocchio: ``pin.rnea``) and
FK + position Jacobian, prints per function:

* the symbolic size: SX instructions of the function and of its Jacobian with respect to all
  inputs (what a collocation NLP evaluates), and the instructions after CasADi's common
  subexpression elimination (``cse``);
* numeric call time (us) of the CasADi function from Python (numpy in, DM out), of the same
  function compiled to C (``generate`` + gcc -O2, loaded with ``external``), and of its
  Jacobian's compiled call;
* Pinocchio's numeric call for reference.

Then, for every shipped robot (``purpose_robot/robots``: the reference arm, the 4-link planar arm,
the 7-DOF Panda) loaded from its URDF and actuator file, the same columns for the adam functions
generated from its URDF, the generic recursive Newton-Euler of ``purpose_robot.rnea`` ("rnea",
inverse dynamics only) and the hand model for the planar arms: how the generated functions grow
with the number of joints.

Times are the lower quartile over batches of 20 calls; the hand/adam pairs are timed
interleaved in the same batches' loop, so their ratios are what to read on this noisy 2-core
machine, not the absolutes.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

from purpose_robot.description import REFERENCE_ROBOT  # noqa: E402
from purpose_robot.model import build_arm_model  # noqa: E402
from purpose_robot.urdf import urdf_text  # noqa: E402
from purpose_robot.urdf_dynamics import reference_urdf_dynamics  # noqa: E402

PAYLOAD_KG = 6.0


def per_call_us(fns: list[Callable[[], object]], calls: int, batch: int = 20) -> list[float]:
    """Per-call time (us) of each fn: lower quartile over batches, the fns interleaved batch by batch."""
    samples: list[list[float]] = [[] for _ in fns]
    for _ in range(max(1, calls // batch)):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            for _ in range(batch):
                fn()
            samples[k].append((time.perf_counter() - t0) / batch * 1e6)
    return [statistics.quantiles(s, n=4)[0] if len(s) >= 4 else min(s) for s in samples]


def full_jacobian(f: ca.Function) -> ca.Function:
    """d(outputs)/d(all inputs) as one SX function (what an NLP's derivative evaluates)."""
    args = f.sx_in()
    out = ca.vertcat(*[ca.vec(o) for o in f.call(args)])
    x = ca.vertcat(*[ca.vec(a) for a in args])
    return ca.Function(f.name() + "_jac", args, [ca.jacobian(out, x)])


def with_cse(f: ca.Function) -> ca.Function:
    args = f.sx_in()
    return ca.Function(f.name() + "_cse", args, f.call(args), {"cse": True})


def compile_c(f: ca.Function, folder: Path, tag: str) -> ca.Function:
    cg = ca.CodeGenerator(f"{tag}_{f.name()}.c")
    cg.add(f)
    cg.generate(str(folder) + "/")
    so = folder / f"{tag}_{f.name()}.so"
    subprocess.run(["gcc", "-O2", "-fPIC", "-shared", f"{tag}_{f.name()}.c", "-o", str(so)], check=True, cwd=folder)
    return ca.external(f.name(), str(so))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=4000)
    ap.add_argument("--points", type=int, default=500, help="evaluation points of the mapped functions")
    ap.add_argument("--no-codegen", action="store_true", help="skip the compiled-to-C columns")
    ap.add_argument("--robots", nargs="*", default=["reference_arm", "planar4_arm", "panda"],
                    help="shipped robots of the per-robot table (none: skip it)")
    args = ap.parse_args()

    import pinocchio as pin

    t0 = time.perf_counter()
    hand = build_arm_model()
    t_hand = time.perf_counter() - t0
    t0 = time.perf_counter()
    adam = reference_urdf_dynamics()
    t_adam = time.perf_counter() - t0
    pmodel = pin.buildModelFromXML(urdf_text(REFERENCE_ROBOT.with_payload(PAYLOAD_KG)))
    pmodel.gravity.linear = np.array([0.0, -REFERENCE_ROBOT.gravity_mps2, 0.0])
    pdata = pmodel.createData()
    frame = pmodel.getFrameId("payload")

    rng = np.random.default_rng(0)
    q, qd, qdd = rng.uniform(-np.pi, np.pi, 3), rng.uniform(-5, 5, 3), rng.uniform(-30, 30, 3)
    m = PAYLOAD_KG

    # FK + Jacobian as one function each
    qs = ca.SX.sym("q", 3)
    hand_kin = ca.Function("hand_kin", [qs], [hand.fk(qs), hand.jac(qs)])
    adam_kin = ca.Function("adam_kin", [qs], [adam.fk(qs), adam.jac(qs)])

    def pin_kin() -> object:
        pin.computeJointJacobians(pmodel, pdata, q)
        pin.updateFramePlacements(pmodel, pdata)
        return pin.getFrameJacobian(pmodel, pdata, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)

    rows = [
        ("M(q)", hand.mass, adam.mass, (q, m), lambda: pin.crba(pmodel, pdata, q)),
        ("inverse dynamics", hand.rnea, adam.inverse_dynamics, (q, qd, qdd, m),
         lambda: pin.rnea(pmodel, pdata, q, qd, qdd)),
        ("FK + Jacobian", hand_kin, adam_kin, (q,), pin_kin),
    ]
    # the hand model's Lagrangian inverse dynamics (M qdd + h), for what adam's form costs
    extra = [("inverse dyn. (hand M qdd+h)", hand.inverse_dynamics, (q, qd, qdd, m))]

    print(f"build: hand model {t_hand * 1e3:.0f} ms, adam from URDF {t_adam * 1e3:.0f} ms; "
          f"per-point times over map({args.points}), lower quartile of batches")
    folder = Path(tempfile.mkdtemp(prefix="bench_dyn_"))
    header = (f"{'function':<28}{'backend':<8}{'instr':>7}{'cse':>6}{'jac instr':>10}{'py call us':>11}"
              f"{'VM ns/pt':>10}{'C ns/pt':>9}{'C jac ns/pt':>12}{'pin us':>8}")
    print(header)
    print("-" * len(header))
    summary = []
    n_pts = args.points
    for name, f_hand, f_adam, fargs, pin_fn in rows:
        stats = {}
        calls: list[Callable[[], object]] = []
        mapped: list[Callable[[], object]] = []
        compiled: list[Callable[[], object]] = []
        margs = [ca.DM(np.tile(np.reshape(np.asarray(a, dtype=float), (-1, 1)), (1, n_pts))) for a in fargs]
        for label, f in (("hand", f_hand), ("adam", f_adam)):
            jac = full_jacobian(f)
            stats[label] = [f.n_instructions(), with_cse(f).n_instructions(), jac.n_instructions()]
            calls.append(partial(f, *fargs))
            fm, jm = f.map(n_pts), jac.map(n_pts)
            mapped.append(partial(fm, *margs))
            if not args.no_codegen:
                fc, jc = compile_c(fm, folder, label), compile_c(jm, folder, label)
                compiled += [partial(fc, *margs), partial(jc, *margs)]
        t_py = per_call_us(calls + [pin_fn], args.calls)
        t_vm = [t * 1e3 / n_pts for t in per_call_us(mapped, args.calls // 10, batch=5)]
        t_c = ([t * 1e3 / n_pts for t in per_call_us(compiled, args.calls // 10, batch=5)]
               if compiled else [float("nan")] * 4)
        for k, label in enumerate(("hand", "adam")):
            instr, cse, jinstr = stats[label]
            pin_col = f"{t_py[2]:8.2f}" if label == "hand" else f"{'':8}"
            print(f"{name if k == 0 else '':<28}{label:<8}{instr:7d}{cse:6d}{jinstr:10d}{t_py[k]:11.1f}"
                  f"{t_vm[k]:10.0f}{t_c[2 * k]:9.0f}{t_c[2 * k + 1]:12.0f}{pin_col}")
        summary.append((name, stats["adam"][0] / stats["hand"][0], stats["adam"][2] / stats["hand"][2],
                        t_vm[1] / t_vm[0], t_c[2] / t_c[0], t_c[3] / t_c[1], t_c[2] * 1e-3 / t_py[2]))
    for name, f, fargs in extra:
        fm = f.map(n_pts)
        margs = [ca.DM(np.tile(np.reshape(np.asarray(a, dtype=float), (-1, 1)), (1, n_pts))) for a in fargs]
        t_vm_extra = per_call_us([partial(fm, *margs)], args.calls // 10, batch=5)[0] * 1e3 / n_pts
        print(f"{name:<28}{'hand':<8}{f.n_instructions():7d}{with_cse(f).n_instructions():6d}"
              f"{full_jacobian(f).n_instructions():10d}{'':11}{t_vm_extra:10.0f}")
    print()
    print(f"{'ratios adam / hand':<28}{'instr':>7}{'jac instr':>10}{'VM':>7}{'C':>7}{'C jac':>7}"
          f"{'adam C / pin call':>19}")
    for name, r_i, r_j, r_vm, r_c, r_cj, r_pin in summary:
        print(f"{name:<28}{r_i:7.2f}{r_j:10.2f}{r_vm:7.2f}{r_c:7.2f}{r_cj:7.2f}{r_pin:19.3f}")
    if args.robots:
        robot_table(args, folder)
    shutil.rmtree(folder, ignore_errors=True)   # the generated C and .so files (tens of MB)
    return 0


def robot_table(args: argparse.Namespace, folder: Path) -> None:
    """The generated functions of each shipped robot, loaded from its two files."""
    import pinocchio as pin

    from purpose_robot.robot_files import shipped_robot

    print()
    print("per shipped robot (URDF + actuator file), payload 6 kg; hand = the planar hand model of the same files")
    header = (f"{'robot':<14}{'n':>3} {'function':<18}{'backend':<8}{'instr':>7}{'jac instr':>10}{'py call us':>11}"
              f"{'VM ns/pt':>10}{'C ns/pt':>9}{'C jac ns/pt':>12}{'pin us':>8}{'build s':>8}")
    print(header)
    print("-" * len(header))
    n_pts = args.points
    for rname in args.robots:
        robot = shipped_robot(rname)
        n = robot.n_joints
        t0 = time.perf_counter()
        adam = robot.dynamics()
        t_build = time.perf_counter() - t0
        hand = build_arm_model(robot.planar) if robot.planar is not None else None
        pmodel = pin.buildModelFromXML(robot.urdf_text)
        pmodel.gravity.linear = np.array([0.0, 0.0, -robot.gravity_mps2])
        pdata = pmodel.createData()
        rng = np.random.default_rng(1)
        q = rng.uniform(robot.q_min_rad, robot.q_max_rad)
        qd, qdd = rng.uniform(-2, 2, n), rng.uniform(-10, 10, n)
        qs = ca.SX.sym("q", n)
        kin = {"adam": ca.Function("adam_kin", [qs], [adam.fk(qs), adam.jac(qs)])}
        funcs = {"M(q)": {"adam": adam.mass}, "inverse dynamics": {"adam": adam.inverse_dynamics},
                 "FK + Jacobian": kin}
        funcs["inverse dynamics"]["rnea"] = robot.rnea()   # purpose_robot.rnea: generic Newton-Euler
        if hand is not None:
            funcs["M(q)"]["hand"] = hand.mass
            funcs["inverse dynamics"]["hand"] = hand.rnea
            funcs["FK + Jacobian"]["hand"] = ca.Function("hand_kin", [qs], [hand.fk(qs), hand.jac(qs)])
        fargs = {"M(q)": (q, PAYLOAD_KG), "inverse dynamics": (q, qd, qdd, PAYLOAD_KG), "FK + Jacobian": (q,)}
        pins = {"M(q)": partial(pin.crba, pmodel, pdata, q),
                "inverse dynamics": partial(pin.rnea, pmodel, pdata, q, qd, qdd),
                "FK + Jacobian": partial(pin.computeJointJacobians, pmodel, pdata, q)}
        first = True
        for fname, backends in funcs.items():
            labels = sorted(backends, key=lambda b: b != "hand")
            margs = [ca.DM(np.tile(np.reshape(np.asarray(a, dtype=float), (-1, 1)), (1, n_pts)))
                     for a in fargs[fname]]
            calls: list[Callable[[], object]] = []
            mapped: list[Callable[[], object]] = []
            compiled: list[Callable[[], object]] = []
            sizes = []
            for label in labels:
                f = backends[label]
                jac = full_jacobian(f)
                sizes.append((f.n_instructions(), jac.n_instructions()))
                calls.append(partial(f, *fargs[fname]))
                fm, jm = f.map(n_pts), jac.map(n_pts)
                mapped.append(partial(fm, *margs))
                if not args.no_codegen:
                    tag = f"{rname}_{label}"
                    fc, jc = compile_c(fm, folder, tag), compile_c(jm, folder, tag)
                    compiled += [partial(fc, *margs), partial(jc, *margs)]
            t_py = per_call_us(calls + [pins[fname]], args.calls)
            t_vm = [t * 1e3 / n_pts for t in per_call_us(mapped, args.calls // 10, batch=5)]
            t_c = ([t * 1e3 / n_pts for t in per_call_us(compiled, args.calls // 10, batch=5)]
                   if compiled else [float("nan")] * (2 * len(labels)))
            for k, label in enumerate(labels):
                pin_col = f"{t_py[-1]:8.2f}" if k == 0 else f"{'':8}"
                build_col = f"{t_build:8.1f}" if first else ""
                first = False
                print(f"{rname if fname == 'M(q)' and k == 0 else '':<14}{n if fname == 'M(q)' and k == 0 else '':>3} "
                      f"{fname if k == 0 else '':<18}{label:<8}{sizes[k][0]:7d}{sizes[k][1]:10d}{t_py[k]:11.1f}"
                      f"{t_vm[k]:10.0f}{t_c[2 * k]:9.0f}{t_c[2 * k + 1]:12.0f}{pin_col}{build_col}")


if __name__ == "__main__":
    sys.exit(main())
