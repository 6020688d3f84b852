"""Draw the 3D panel's scene of a bag to a PNG, from the decoded marker messages only.

    python -m purpose_viz.render BAG OUT.png [--at T [T ...]] [--view auto|xy|xz|yz]

Reads ``/purpose/markers/arm``, ``/purpose/markers/ellipses`` and ``/purpose/markers/plan``
(rosbags' deserializer; nothing else of the bag, not the plan or the joint states) and draws
what a viewer shows at bag time ``T`` (seconds from the bag's start; default: the middle of
the arm markers): the latest arm and ellipse arrays received at or before T, and the plan
markers received since the last DELETEALL at or before T. Each LINE_STRIP is a line in its
marker's colour, each SPHERE_LIST dots, projected on a plane of ``world``: x-y looking along
-z for a planar arm (the paper's view: +y up, gravity down), x-z looking along +y for a
spatial one (``--view auto``: x-z when any point has z != 0; z up, gravity down). Bags without
markers: add them with ``python -m purpose_viz.bag``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag2 import ReaderError
from rosbags.typesys import Stores, get_typestore

from purpose_viz import spec

FIGSIZE_IN = (6.4, 6.4)
DPI = 110
PX_PER_M = FIGSIZE_IN[0] * DPI / 2.4  # line widths: a marker's scale.x in metres at the figure's scale (about)
VIEWS = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}  # drawn plane: (horizontal, vertical) axes of world
AXIS_NAMES = "xyz"


class RenderError(ValueError):
    """The bag cannot be read or has no markers at the requested time."""


@dataclass
class Scene:
    """The decoded markers drawn, with the bag times they were received at (s from the bag's start)."""

    at_s: float
    arm: list[Any]
    arm_t_s: float | None
    ellipses: list[Any]
    ellipses_t_s: float | None
    plan: list[Any]
    plan_t_s: float | None
    frame_ids: set[str]


def read_scene(bag: Path | str, at_s: float | None = None) -> Scene:
    """The marker messages a viewer shows at ``at_s`` (s from the bag's start; None: the middle of the arm markers)."""
    path = Path(bag)
    if path.is_file() and (path.parent / "metadata.yaml").is_file():
        path = path.parent
    if not path.exists():
        raise RenderError(f"{path}: no such bag")
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            conns = [c for c in reader.connections if c.topic in spec.MARKER_TOPICS]
            arm_conns = [c for c in conns if c.topic == spec.TOPIC_ARM]
            if sum(c.msgcount for c in arm_conns) == 0:
                raise RenderError(f"{path} has no {spec.TOPIC_ARM} markers "
                                  "(add them: python -m purpose_viz.bag SRC DST)")
            t0 = reader.start_time
            if at_s is None:
                times = [t for _, t, _ in reader.messages(connections=arm_conns)]
                at_ns = times[len(times) // 2]
            else:
                if not (np.isfinite(at_s) and 0 <= at_s <= (reader.end_time - t0) * 1e-9):
                    raise RenderError(f"--at {at_s} s is outside the bag (0 to {(reader.end_time - t0) * 1e-9:.3f} s)")
                at_ns = t0 + round(at_s * 1e9)
            last: dict[str, tuple[int, Any, str]] = {}
            plan: list[tuple[int, Any, str]] = []
            for conn, t_ns, raw in reader.messages(connections=conns, stop=at_ns + 1):
                if conn.topic == spec.TOPIC_PLAN:
                    plan.append((t_ns, bytes(raw), conn.msgtype))
                else:
                    last[conn.topic] = (t_ns, bytes(raw), conn.msgtype)

            def decoded(item: tuple[int, Any, str] | None) -> tuple[list[Any], float | None]:
                if item is None:
                    return [], None
                msg: Any = reader.deserialize(item[1], item[2])
                return list(msg.markers), (item[0] - t0) * 1e-9

            arm, arm_t = decoded(last.get(spec.TOPIC_ARM))
            ell, ell_t = decoded(last.get(spec.TOPIC_ELLIPSES))
            plan_markers: list[Any] = []
            plan_t: float | None = None
            for t_ns, raw, msgtype in plan:
                arr: Any = reader.deserialize(raw, msgtype)
                for m in arr.markers:
                    if m.action == spec.DELETEALL:
                        plan_markers = []
                    else:
                        plan_markers = [p for p in plan_markers if (p.ns, p.id) != (m.ns, m.id)] + [m]
                plan_t = (t_ns - t0) * 1e-9
    except (AnyReaderError, ReaderError, OSError, KeyError) as exc:
        raise RenderError(f"cannot read bag {path}: {exc}") from exc
    frames = {m.header.frame_id for m in arm + ell + plan_markers}
    return Scene((at_ns - t0) * 1e-9, arm, arm_t, ell, ell_t, plan_markers, plan_t, frames)


def _xyz(m: Any) -> np.ndarray:
    return np.array([[p.x, p.y, p.z] for p in m.points], dtype=float).reshape(-1, 3)


def _xy(m: Any, plane: tuple[int, int] = (0, 1)) -> np.ndarray:
    """A marker's points projected on the drawn plane (m, 2)."""
    return _xyz(m)[:, list(plane)]


def auto_view(scenes: list[Scene]) -> str:
    """``xy`` when every drawn point lies in z = 0 (a planar arm), else ``xz`` (a spatial arm, side view)."""
    flat = all(np.all(_xyz(m)[:, 2] == 0.0) for sc in scenes for m in sc.plan + sc.arm + sc.ellipses)
    return "xy" if flat else "xz"


def _draw(ax: Any, m: Any, label: str | None, plane: tuple[int, int] = (0, 1)) -> None:
    rgba = (m.color.r, m.color.g, m.color.b, m.color.a)
    xy = _xy(m, plane)
    if m.type == spec.LINE_STRIP:
        ax.plot(xy[:, 0], xy[:, 1], color=rgba, lw=max(0.8, m.scale.x * PX_PER_M * 0.5), label=label,
                solid_capstyle="round")
    elif m.type == spec.SPHERE_LIST:
        ax.scatter(xy[:, 0], xy[:, 1], s=(m.scale.x * PX_PER_M * 0.6) ** 2, color=rgba, zorder=5, label=label)


LABELS = {"arm_links": "measured arm", "arm_joints": None, "velocity_ellipse": "velocity ellipse (blue)",
          "force_ellipse": "force ellipse (red)", "plan_path": "planned EE path", "plan_arms": "plan's arm"}


def _limits(scenes: list[Scene], plane: tuple[int, int] = (0, 1)) -> tuple[np.ndarray, float]:
    """Centre and half width of a square view holding every drawn point of the scenes."""
    pts = [_xy(m, plane) for sc in scenes for m in sc.plan + sc.arm + sc.ellipses if len(m.points)]
    allp = np.vstack(pts) if pts else np.zeros((1, 2))
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    return (lo + hi) / 2, max(0.5, float(np.max(hi - lo)) / 2 + 0.1)


def _panel(ax: Any, scene: Scene, title: str, legend: bool, view: tuple[np.ndarray, float],
           plane: tuple[int, int] = (0, 1)) -> dict[str, Any]:
    labelled: set[str] = set()
    for m in scene.plan + scene.arm + scene.ellipses:  # plan under the arm, ellipses on top
        label = LABELS.get(m.ns, m.ns)
        _draw(ax, m, None if (label in labelled or not legend) else label, plane)
        if label:
            labelled.add(label)
    c, half = view
    ax.set_xlim(c[0] - half, c[0] + half)
    ax.set_ylim(c[1] - half, c[1] + half)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    frame = ", ".join(sorted(scene.frame_ids)) or spec.FRAME_ID
    h, v = (AXIS_NAMES[i] for i in plane)
    ax.set_xlabel(f"{h} [m] ({frame})")
    ax.set_ylabel(f"{v} [m] (gravity along -y)" if plane == (0, 1) else
                  f"{v} [m]" + (" (gravity along -z)" if v == "z" else ""))
    ax.set_title(title, fontsize=10)
    if legend:
        ax.legend(loc="lower left", fontsize=8, framealpha=0.8)
    return {"at_s": scene.at_s, "arm_t_s": scene.arm_t_s, "ellipses_t_s": scene.ellipses_t_s,
            "plan_t_s": scene.plan_t_s, "n_arm": len(scene.arm), "n_ellipses": len(scene.ellipses),
            "n_plan": len(scene.plan), "frame_ids": sorted(scene.frame_ids)}


def render(bag: Path | str, out: Path | str, at_s: float | Sequence[float] | None = None,
           title: str | None = None, view: str = "auto") -> dict[str, Any]:
    """Draw :func:`read_scene` at one or several bag times (panels side by side) to the PNG ``out``.

    ``view``: the plane drawn (``xy``, ``xz``, ``yz``; ``auto``: :func:`auto_view`).

    Returns what the first panel drew (times, marker counts, ``view``), and ``panels``: the same for each.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    times: list[float | None] = [None] if at_s is None else (
        [float(at_s)] if isinstance(at_s, (int, float)) else [float(t) for t in at_s])
    if not times:
        raise RenderError("no time to draw")
    scenes = [read_scene(bag, t) for t in times]
    if view == "auto":
        view = auto_view(scenes)
    if view not in VIEWS:
        raise RenderError(f"view must be auto or one of {', '.join(VIEWS)}, got {view!r}")
    plane = VIEWS[view]
    fig, axes = plt.subplots(1, len(scenes), figsize=(FIGSIZE_IN[0] * len(scenes), FIGSIZE_IN[1]), dpi=DPI,
                             squeeze=False)
    limits = _limits(scenes, plane)  # one scale for all panels
    panels = [{**_panel(ax, sc, f"markers at bag time {sc.at_s:.2f} s", legend=(i == 0), view=limits, plane=plane),
               "view": view}
              for i, (ax, sc) in enumerate(zip(axes[0], scenes, strict=True))]
    if title:
        (fig.suptitle if len(scenes) > 1 else axes[0][0].set_title)(title)
    fig.tight_layout()
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return {**panels[0], "panels": panels}


def main(argv: list[str] | None = None) -> int:
    """``python -m purpose_viz.render BAG OUT.png [--at T ...]``: exit 0, or 2 with one line on stderr."""
    parser = argparse.ArgumentParser(prog="python -m purpose_viz.render", description=__doc__.split("\n\n")[0])
    parser.add_argument("bag", type=Path)
    parser.add_argument("out", type=Path, help="PNG to write")
    parser.add_argument("--at", type=float, nargs="+", default=None, metavar="T",
                        help="bag time, s from the bag's start (default: the middle of the arm markers); "
                             "several: panels side by side")
    parser.add_argument("--title", default=None)
    parser.add_argument("--view", default="auto", choices=("auto", *VIEWS),
                        help="plane drawn (default auto: x-y for a planar arm, x-z for a spatial one)")
    args = parser.parse_args(argv)
    try:
        info = render(args.bag, args.out, args.at, args.title, args.view)
    except (RenderError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for i, pan in enumerate(info["panels"]):
        print(f"{'wrote ' + str(args.out) if i == 0 else ' ' * (6 + len(str(args.out)))}: bag time "
              f"{pan['at_s']:.3f} s, {pan['n_arm']} arm, {pan['n_ellipses']} ellipse, {pan['n_plan']} plan markers "
              f"(frame {', '.join(pan['frame_ids'])}, view {pan['view']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
