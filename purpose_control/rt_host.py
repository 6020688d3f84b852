"""The real-time host: the SEA driver and the tracker in one process, one 1 kHz loop.

    python -m purpose_control.rt_host --ros-args -p payload_kg:=6.0 -p realtime_priority:=10

As ros2_control runs the hardware interface and its controllers in one real-time loop (and the
paper ran its torque loops and the TV-LQR in one Simulink Real-Time model at 1 kHz), the
driver's stepping thread steps the arm, publishes ``/joint_states`` and hands the same state to
the tracker by a function call; the tracker's answer is queued for the step the designed delay
later (``command_delay_ticks``) and published on ``/sea/torque_command`` for everyone else.
Across two processes every tick cost two DDS hand-overs and four thread wake-ups, about
0.3 ms of CPU per message in the middleware and a command deadline that the scheduler decided
(``docs/graph.md``, "Where the CPU goes").

Both stay ROS nodes (``sea_driver_sim`` and ``tracker``) with their topics, parameters, statuses
and diagnostics; one executor on the main thread serves both. Parameters are those of the two
nodes; ``-p name:=value`` sets a name on both (``payload_kg``, ``command_delay_ticks``,
``use_sim_time``), ``-p sea_driver_sim:name:=value`` or ``-p tracker:name:=value`` one of them.
The driver's ``realtime_priority`` applies to the one loop thread; ``run_stack.py`` puts the
Fast DDS threads one below (``dds_thread_priority``): they carry no 1 kHz input here, but they
take the writers' locks (acknowledgements from the recorder, heartbeats), and one preempted by
another process while holding them stalled the loop's publish for milliseconds. For the same
reason the process's other Python threads (the executor, the gain pool's feeder and result
threads, the parent watch) run at SCHED_FIFO three below the loop: they share the GIL with it,
and one preempted while holding it kept the loop waiting (with re-planning, which sends a
segment and its gains through them several times a second, 1.8-3.4 % of the ticks started
late with them at normal scheduling).

The driver then takes no commands from ``/sea/torque_command`` (its tracker is the only source);
``python -m sea_driver_sim`` and ``python -m purpose_control`` remain for a graph of separate
processes (``run_stack.py --separate-loops``).
"""

from __future__ import annotations

import sys

from purpose_ros import localhost, parent_watch
from purpose_ros.shutdown import stopping_by_signal

localhost.configure()  # before rclpy is imported: loopback-only DDS

import rclpy  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402

from purpose_control.node import PARAMETERS as TRACKER_PARAMETERS  # noqa: E402
from purpose_control.node import SWITCH_INTERVAL_S, TrackerNode  # noqa: E402
from purpose_ros.loop_publisher import LoopPublisher  # noqa: E402
from purpose_ros.params import InvalidParameter, refuse_start, unknown_message, unknown_overrides  # noqa: E402
from sea_driver_sim.errors import InvalidConfig, InvalidReset  # noqa: E402
from sea_driver_sim.node import PARAMETERS as DRIVER_PARAMETERS  # noqa: E402
from sea_driver_sim.node import SeaDriverNode  # noqa: E402
from sea_driver_sim.realtime import raise_python_threads  # noqa: E402


def main(args: list[str] | None = None) -> int:
    """Spin both nodes until SIGINT/SIGTERM; exit 0, 2 on a bad parameter, 1 if the loop failed."""
    parent_watch.start_from_env("rt_host")  # started by run_stack: stop when it dies
    rclpy.init(args=args)
    driver: SeaDriverNode | None = None
    tracker: TrackerNode | None = None
    offload: LoopPublisher | None = None
    executor = SingleThreadedExecutor()
    code = 0
    try:
        tracker = TrackerNode(in_process=True)
        driver = SeaDriverNode(in_process_controller=True)
        # both nodes take this process's global -p overrides: a name is unknown if neither has it
        unknown = sorted((set(unknown_overrides(tracker, (p.name for p in TRACKER_PARAMETERS)))
                          - {p.name for p in DRIVER_PARAMETERS})
                         | (set(unknown_overrides(driver, (p.name for p in DRIVER_PARAMETERS)))
                            - {p.name for p in TRACKER_PARAMETERS}))
        if unknown:
            raise InvalidParameter(unknown_message("rt_host", unknown, TRACKER_PARAMETERS + DRIVER_PARAMETERS))
        driver.controller = tracker.answer_state
        driver.post_tick = tracker.publish_due_status
        driver.clock_follower = tracker.follow_clock  # sim time without a /clock subscription
        if driver.clock_mode == "sim":
            # Every 1 kHz message of this process goes to observers only: in simulated time, where
            # the loop's throughput sets the real-time factor, one thread sends them, just below
            # the loop's priority (purpose_ros.loop_publisher). Not in real time: there the loop
            # has 0.75 ms of slack per tick to send them itself, and handing the GIL back and forth
            # with a sending thread made more tick starts late (docs/graph.md, "Where the CPU goes").
            offload = LoopPublisher("rt_publisher", priority=max(driver.loop_priority - 1, 0))
            driver.offload = tracker.offload = offload
        executor.add_node(driver)
        executor.add_node(tracker)
        # the executor thread must hand the GIL to the loop quickly when a tick is due
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        if driver.loop_priority > 0:  # real time and paced simulated time
            # The executor, the gain pool's threads and the watchers share the GIL with the loop:
            # below it (and below Fast DDS's threads and the sending thread), above every normal
            # process, so none is preempted while holding the GIL (see the docstring).
            sender = offload.thread_id if offload is not None else None  # it sets its own priority
            outcome = raise_python_threads(max(driver.loop_priority - 3, 1), skip=[sender] if sender else [])
            (driver.get_logger().warning if "refused" in outcome else driver.get_logger().info)(outcome)
        driver.start()
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (InvalidConfig, InvalidReset, ValueError) as exc:
        code = refuse_start("rt_host", exc, shutdown=False)  # (the finally shuts rclpy down)
    except Exception:
        if not stopping_by_signal():  # a signal inside rclpy's take_message raises
            raise
    finally:
        if driver is not None:
            driver.stop()
            if driver.failed:
                code = 1
        if tracker is not None:
            tracker.stop()
            tracker.shutdown()
        if offload is not None and not offload.close():
            print("rt_host: the sending thread did not finish", file=sys.stderr)
        executor.shutdown()
        for node in (driver, tracker):
            if node is not None:
                node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
