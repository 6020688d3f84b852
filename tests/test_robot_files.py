"""A robot is a URDF plus an actuator file (issue 15 item 1): the shipped pairs load into the
numbers their documents state, and every malformed file is a clear RobotFileError."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from purpose_robot.description import REFERENCE_ROBOT, Robot
from purpose_robot.model import build_arm_model
from purpose_robot.robot_files import ROBOTS_DIR, RobotFileError, load_robot, robot_from_parameters, shipped_robot

REF_URDF = ROBOTS_DIR / "reference_arm.urdf"
REF_ACT = ROBOTS_DIR / "reference_arm.actuators.yaml"

# shared/docs/robot-model.md, "Geometry and mass" and "Limits" tables (typed in from the document).
DOC_LINKS = [(0.35, 2.5, 0.175), (0.30, 2.0, 0.150), (0.21, 1.0, 0.105)]   # l, m, c; I = m l^2 / 12
DOC_RANGE = [(-math.pi, math.pi), (0.0, math.pi), (0.0, math.pi)]
DOC_SPEED_CAP = [3.0, 3.0, 5.0]
DOC_CONT_TORQUE = [65.0, 65.0, 36.0]
DOC_POWER_W = [400.0, 400.0, 200.0]
DOC_BASE_KG, DOC_TOTAL_KG, DOC_REACH_M, DOC_G = 1.5, 7.0, 0.86, 9.81
# docs/sea_driver_sim.md: gear 100, springs 4000 / 4000 / 2000 Nm/rad, 4 / 4 / 6.5 rad/s no-load, DOB 30 Hz
DOC_SPRING = [4000.0, 4000.0, 2000.0]
DOC_NO_LOAD = [4.0, 4.0, 6.5]


def test_reference_pair_is_the_documented_arm():
    r = load_robot(REF_URDF, REF_ACT)
    robot = r.robot
    assert r.joint_names == ("joint1", "joint2", "joint3")
    for link, (length, mass, com) in zip(robot.links, DOC_LINKS, strict=True):
        assert (link.length_m, link.mass_kg, link.com_m) == pytest.approx((length, mass, com), abs=1e-15)
        assert link.inertia_kgm2 == pytest.approx(mass * length**2 / 12.0, rel=1e-15)
    assert robot.base_mass_kg == DOC_BASE_KG
    assert robot.arm_mass_kg == pytest.approx(DOC_TOTAL_KG, abs=1e-12)
    assert robot.reach_m == pytest.approx(DOC_REACH_M, abs=1e-12)
    np.testing.assert_allclose(np.stack([robot.q_min, robot.q_max], axis=1), DOC_RANGE, atol=1e-15)
    np.testing.assert_array_equal(robot.qd_max, DOC_SPEED_CAP)
    np.testing.assert_array_equal(robot.u_max, DOC_CONT_TORQUE)
    assert [a.power_w for a in robot.actuators] == DOC_POWER_W
    assert [a.spring_stiffness_nm_rad for a in robot.actuators] == DOC_SPRING
    assert [a.no_load_speed_rad_s for a in robot.actuators] == DOC_NO_LOAD
    assert all(a.gear_ratio == 100.0 and a.dob_cutoff_hz == 30.0 for a in robot.actuators)
    assert robot.gravity_mps2 == DOC_G
    assert r.gravity_base_mps2 == (0.0, -DOC_G, 0.0)   # REP 103 world -z, seen in the rotated base frame
    # the description's robot is this pair, and Robot() is the reference robot
    assert robot == REFERENCE_ROBOT == Robot()


def test_reference_pair_gives_the_hand_models_dynamics():
    """The shipped URDF through adam equals the hand model of the Robot read from it (independent code)."""
    r = shipped_robot("reference_arm")
    dyn, hand = r.dynamics(), build_arm_model(r.robot)
    rng = np.random.default_rng(3)
    for _ in range(10):
        q, qd, qdd = (rng.uniform(-3, 3, 3) for _ in range(3))
        np.testing.assert_allclose(dyn.tau(q, qd, qdd, 6.0), hand.tau(q, qd, qdd, 6.0), rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.asarray(dyn.jac(q)), np.asarray(hand.jac(q)), rtol=0, atol=1e-12)


def test_four_link_arm_is_planar_and_matches_its_hand_model():
    r = shipped_robot("planar4_arm")
    robot = r.robot
    assert r.n_joints == robot.n_joints == 4
    assert robot.reach_m == pytest.approx(0.90, abs=1e-12)
    assert robot.arm_mass_kg == pytest.approx(1.5 + 2.2 + 1.8 + 1.2 + 0.6, abs=1e-12)
    assert [a.power_w for a in robot.actuators] == [400.0, 400.0, 200.0, 200.0]
    dyn, hand = r.dynamics(), build_arm_model(robot)
    rng = np.random.default_rng(4)
    for _ in range(10):
        q, qd, qdd = (rng.uniform(-3, 3, 4) for _ in range(3))
        np.testing.assert_allclose(dyn.tau(q, qd, qdd, 2.0), hand.tau(q, qd, qdd, 2.0), rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.asarray(dyn.mass(q, 2.0)), np.asarray(hand.mass(q, 2.0)), rtol=0, atol=1e-12)
    # hanging straight down: EE at (0, -0.90); horizontal, the 2 kg payload adds 2 g 0.9 Nm at joint 1
    np.testing.assert_allclose(np.asarray(dyn.fk(np.zeros(4))).ravel(), [0.0, -0.90], atol=1e-15)
    horiz = np.array([np.pi / 2, 0, 0, 0])
    extra = np.asarray(dyn.gravity(horiz, 2.0) - dyn.gravity(horiz, 0.0)).ravel()
    assert extra[0] == pytest.approx(2 * 9.81 * 0.90, rel=1e-12)


def test_panda_is_spatial_with_its_published_numbers():
    r = shipped_robot("panda")
    assert r.n_joints == 7 and r.planar is None
    assert r.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    with pytest.raises(RobotFileError, match="not a planar arm.*not along -y"):
        _ = r.robot
    assert r.gravity_base_mps2 == (0.0, 0.0, -9.81)
    # franka_description joint_limits.yaml
    assert r.q_min_rad[3] == -3.0718 and r.q_max_rad[5] == 3.7525
    assert r.effort_limit_nm == (87.0,) * 4 + (12.0,) * 3
    assert r.u_max_nm == r.effort_limit_nm
    assert all(cap < v for cap, v in zip(r.qd_max_rad_s, r.velocity_limit_rad_s, strict=True))
    dyn = r.dynamics()
    # flange at q = 0: x = a4 + a5 + a7 = 0.088 m, z = d1 + d3 + d5 - 0.107 = 0.926 m (modified DH table)
    np.testing.assert_allclose(np.asarray(dyn.fk(np.zeros(7))).ravel(), [0.088, 0.0, 0.926], atol=1e-12)
    # straight up (q = 0) the gravity torques vanish on joints whose axis is vertical (1, 3, 5, 7)
    g0 = np.asarray(dyn.gravity(np.zeros(7), 0.0)).ravel()
    np.testing.assert_allclose(g0[[0, 2, 4, 6]], 0.0, atol=1e-12)
    # 1 kg at the flange, q = 0: joint 2's axis is horizontal (world y), lever arm the flange's x = 0.088 m
    dg = np.asarray(dyn.gravity(np.zeros(7), 1.0) - dyn.gravity(np.zeros(7), 0.0)).ravel()
    assert abs(dg[1]) == pytest.approx(9.81 * 0.088, rel=1e-12)


# ---- malformed files: clear errors, one test each ----

def _write(tmp_path: Path, yaml_text: str | None = None, urdf_text: str | None = None) -> tuple[Path, Path]:
    u, a = tmp_path / "arm.urdf", tmp_path / "arm.actuators.yaml"
    u.write_text(REF_URDF.read_text() if urdf_text is None else urdf_text)
    a.write_text(REF_ACT.read_text() if yaml_text is None else yaml_text)
    return u, a


def _yaml_edit(old: str, new: str, count: int = 1) -> str:
    text = REF_ACT.read_text()
    assert old in text, old
    return text.replace(old, new, count)


def _joint3_block_edit(old: str, new: str) -> str:
    """Edit a key inside joint3's own block (joints 1-2 share an anchor)."""
    text = REF_ACT.read_text()
    head, tail = text.split("  joint3:\n")
    assert old in tail, old
    return head + "  joint3:\n" + tail.replace(old, new, 1)


@pytest.mark.parametrize(("yaml_text", "message"), [
    (_yaml_edit("  joint3:\n", "  jointX:\n"), r"joint 'jointX' is not in .*arm.urdf"),
    (REF_ACT.read_text().split("  joint3:\n")[0], r"missing joint\(s\) \['joint3'\]"),
    (_joint3_block_edit("    torque_kp: 9.0\n", "    torque_kp: 9.0\n    torque_ki: 1.0\n"),
     r"joints.joint3: unknown key 'torque_ki'"),
    (_joint3_block_edit("spring_stiffness_nm_rad: 2000", "spring_stiffness_nm_deg: 35"),
     r"joints.joint3.spring_stiffness_nm_deg: wrong unit 'nm_deg' for spring_stiffness: give it in nm_rad"),
    (_joint3_block_edit("no_load_speed_rad_s: 6.5", "no_load_speed_rpm: 62"),
     r"wrong unit 'rpm' for no_load_speed: give it in rad_s"),
    (_joint3_block_edit("spring_stiffness_nm_rad: 2000", "spring_stiffness_nm_rad: -2000"),
     r"joints.joint3.spring_stiffness_nm_rad: -2000 must be > 0"),
    (_joint3_block_edit("peak_torque_nm: 70", "peak_torque_nm: .nan"),
     r"joints.joint3.peak_torque_nm: nan is not finite"),
    (_joint3_block_edit("gear_ratio: 100", "gear_ratio: a hundred"),
     r"joints.joint3.gear_ratio: 'a hundred' is not a number"),
    (_joint3_block_edit("    dob_cutoff_hz: 30\n", ""), r"joints.joint3: missing dob_cutoff_hz"),
    (_joint3_block_edit("motor_encoder_counts: 16384", "motor_encoder_counts: 163.5"), r"not a whole number of counts"),
    (_joint3_block_edit("continuous_torque_nm: 36", "continuous_torque_nm: 80"),
     r"continuous_torque_nm 80.0 exceeds peak_torque_nm 70.0"),
    (_joint3_block_edit("planning_speed_cap_rad_s: 5.0", "planning_speed_cap_rad_s: 7.0"),
     r"planning_speed_cap_rad_s 7.0 exceeds no_load_speed_rad_s"),
    (_yaml_edit("format: purpose-actuators/1", "format: 2"), r"format must be 'purpose-actuators/1'"),
    (_yaml_edit("payload_frame: ee", "payload_frame: gripper"), r"robot.payload_frame 'gripper' is not a link"),
    (_yaml_edit("gravity_mps2: 9.81", "gravity_mps2: -9.81"), r"robot.gravity_mps2: -9.81 must be >= 0"),
    (_yaml_edit("joints:", "joint:"), r"unknown key 'joint'"),
    ("joints: [1, 2", r"not valid YAML"),
])
def test_bad_actuator_file_is_a_clear_error(tmp_path, yaml_text, message):
    u, a = _write(tmp_path, yaml_text=yaml_text)
    with pytest.raises(RobotFileError, match=message):
        load_robot(u, a)


def _urdf_edit(old: str, new: str) -> str:
    text = REF_URDF.read_text()
    assert old in text, old
    return text.replace(old, new, 1)


@pytest.mark.parametrize(("urdf_text", "message"), [
    (_urdf_edit('effort="36" velocity="6.5"', 'effort="30" velocity="6.5"'),
     r"joint 'joint3' continuous_torque_nm 36.0 exceeds the URDF effort limit 30"),
    (_urdf_edit('effort="36" velocity="6.5"', 'effort="36" velocity="4.5"'),
     r"joint 'joint3' planning_speed_cap_rad_s 5.0 exceeds the URDF velocity limit 4.5"),
    (_urdf_edit('<mass value="2"/>', '<mass value="nan"/>'), r"link 'link2' mass: value='nan' is not finite"),
    (_urdf_edit('name="joint3" type="revolute"', 'name="joint3" type="prismatic"'), r"'prismatic': only revolute"),
    (_urdf_edit('name="joint3" type="revolute"', 'name="joint3" type="continuous"'), r"needs a finite range"),
    (_urdf_edit('lower="0" upper="3.141592653589793" effort="36"', 'lower="1" upper="0" effort="36"'),
     r"joint 'joint3' range \[1.0, 0.0\] is empty"),
    (_urdf_edit('<parent link="link2"/><child link="link3"/>', '<parent link="link9"/><child link="link3"/>'),
     r"refers to link 'link9'"),
    (_urdf_edit("</robot>", ""), r"not well-formed XML"),
])
def test_bad_urdf_is_a_clear_error(tmp_path, urdf_text, message):
    u, a = _write(tmp_path, urdf_text=urdf_text)
    with pytest.raises(RobotFileError, match=message):
        load_robot(u, a)


def test_missing_files_and_unshipped_names_are_clear_errors(tmp_path):
    with pytest.raises(RobotFileError, match="URDF file not found"):
        load_robot(tmp_path / "none.urdf", REF_ACT)
    with pytest.raises(RobotFileError, match="actuator file not found"):
        load_robot(REF_URDF, tmp_path / "none.yaml")
    with pytest.raises(RobotFileError, match=r"no shipped robot 'ur5'.*panda"):
        shipped_robot("ur5")


def test_off_convention_planar_arm_loads_with_a_reason(tmp_path):
    """A joint offset along x still loads (URDF dynamics), but is not a reference-convention planar Robot."""
    u, a = _write(tmp_path, urdf_text=_urdf_edit('<origin xyz="0 -0.3 0" rpy="0 0 0"/>',
                                                 '<origin xyz="0.01 -0.3 0" rpy="0 0 0"/>'))
    r = load_robot(u, a)
    assert r.planar is None and re.search("joint 'joint3' is not placed along -y", r.planar_reason)
    with pytest.raises(RobotFileError, match="not a planar arm in the reference convention"):
        _ = r.robot
    assert r.dynamics().n_joints == 3


# ---- the planner CLI plans with a loaded 3-joint planar robot, and refuses other arms clearly ----

def test_planner_cli_plans_for_a_loaded_three_joint_arm(tmp_path, capsys):
    from purpose_planner.__main__ import main

    # the reference arm with a 0.40 m first link (reach 0.91 m): a robot only the files describe
    u, a = _write(tmp_path, urdf_text=_urdf_edit('<origin xyz="0 -0.35 0" rpy="0 0 0"/>',
                                                 '<origin xyz="0 -0.4 0" rpy="0 0 0"/>'))
    out = tmp_path / "plan.json"
    rc = main(["plan", "--task", "strong", "--robot", str(u), "--actuators", str(a), "--target", "0", "0.91",
               "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    import json

    plan = json.loads(out.read_text())
    q_end = np.array(plan["q"][-1])
    # the end pose through the loaded arm's own FK (0.40 / 0.30 / 0.21 m) reaches the target
    lengths = np.array([0.40, 0.30, 0.21])
    phi = np.cumsum(q_end)
    p_end = [np.sum(lengths * np.sin(phi)), -np.sum(lengths * np.cos(phi))]
    np.testing.assert_allclose(p_end, [0.0, 0.91], atol=1e-3)


@pytest.mark.parametrize(("name", "args", "message"), [
    ("planar4_arm", ["--start", "0.1", "0.2", "0.3"],
     r"start_q_rad: expected 4 numbers for this robot \(4 joints, planar"),
    ("panda", ["--target", "0.3", "0.5"], r"target_m: expected 3 numbers for this robot \(7 joints, spatial"),
    ("panda", ["--force", "0", "0", "0", "1"], r"external_force_n: expected a list of 2 to 3 numbers"),
])
def test_planner_cli_sizes_vectors_by_the_robot(capsys, name, args, message):
    """The planner CLI plans any shipped robot (issue 15 item 4; tests/test_planner_any_robot.py
    solves them); vectors of the wrong size for the robot exit 2 with a message naming the sizes,
    before any solve."""
    from purpose_planner.__main__ import EXIT_BAD_INPUT, main

    rc = main(["plan", "--task", "strong", "--robot", str(ROBOTS_DIR / f"{name}.urdf"),
               "--actuators", str(ROBOTS_DIR / f"{name}.actuators.yaml"), *args])
    err = capsys.readouterr().err
    assert rc == EXIT_BAD_INPUT and re.search(message, err), err
    assert "Traceback" not in err


def test_planner_cli_needs_both_robot_files(capsys):
    from purpose_planner.__main__ import EXIT_BAD_INPUT, main

    assert main(["plan", "--task", "strong", "--robot", str(REF_URDF)]) == EXIT_BAD_INPUT
    assert "go together" in capsys.readouterr().err


def test_robot_from_parameters_is_the_nodes_one_loader() -> None:
    """Planner, tracker and driver read their robot_urdf / robot_actuators through one function:
    both empty is the reference arm (None), one alone is refused, a bad file gives its message; the
    planner node turns those into InvalidParameter naming the cause."""
    from dataclasses import replace

    from purpose_planner.node import PlannerParameters, planner_node_robot
    from purpose_ros.params import InvalidParameter

    urdf, act = str(ROBOTS_DIR / "planar4_arm.urdf"), str(ROBOTS_DIR / "planar4_arm.actuators.yaml")
    assert robot_from_parameters("", "") is None
    assert robot_from_parameters(urdf, act).n_joints == 4
    for only in ((urdf, ""), ("", act)):
        with pytest.raises(RobotFileError, match="go together"):
            robot_from_parameters(*only)
    with pytest.raises(RobotFileError, match="nothing.urdf"):
        robot_from_parameters("/nonexistent/nothing.urdf", act)
    p = PlannerParameters()
    assert planner_node_robot(p) is None
    assert planner_node_robot(replace(p, robot_urdf=urdf, robot_actuators=act)).n_joints == 4
    with pytest.raises(InvalidParameter, match="go together"):
        planner_node_robot(replace(p, robot_urdf=urdf))
    # the shipped reference files are the reference arm (its hand model, its tuned planner)
    ref = replace(p, robot_urdf=str(ROBOTS_DIR / "reference_arm.urdf"),
                  robot_actuators=str(ROBOTS_DIR / "reference_arm.actuators.yaml"))
    assert planner_node_robot(ref) is None
