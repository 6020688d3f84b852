"""URDF of a planar arm, generated from its ``Robot`` description (for PyBullet).

The robot's own files (``purpose_robot/robots/*.urdf``) are the source of truth; this writer
re-emits a planar ``Robot`` in the layout the simulator expects (root ``base``, links
``link1..n``, the payload link on ``payload_mount``; gravity along -y is set by the caller).

The arm lies in the x-y plane with revolute joints about +z; at q = 0 every link points
along -y. The payload is its own link on a fixed joint at the EE so its mass can be changed
at run time (``pybullet.changeDynamics``) without regenerating the file.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from purpose_robot.description import REFERENCE_ROBOT, Robot

# PyBullet wants inertia tensors that satisfy the triangle inequality; the off-plane axes never
# move (planar arm), so they only need to be valid.
_OFF_PLANE_INERTIA_KGM2 = 1e-4


def _inertial(mass_kg: float, com_y_m: float, izz_kgm2: float) -> str:
    off = max(izz_kgm2, _OFF_PLANE_INERTIA_KGM2)
    return (
        f'<inertial><origin xyz="0 {com_y_m:.17g} 0" rpy="0 0 0"/><mass value="{mass_kg:.17g}"/>'
        f'<inertia ixx="{off}" ixy="0" ixz="0" iyy="{off}" iyz="0" izz="{izz_kgm2:.17g}"/>'
        "</inertial>"
    )


def urdf_text(robot: Robot = REFERENCE_ROBOT) -> str:
    """URDF XML of ``robot``, payload link included (its mass is ``robot.payload_kg``)."""
    parts = ['<?xml version="1.0"?>', '<robot name="purpose_arm">']
    parts.append(f'<link name="base">{_inertial(robot.base_mass_kg, 0.0, 1e-3)}</link>')
    parent, offset = "base", 0.0
    lim = robot.limits
    for i, link in enumerate(robot.links):
        name = f"link{i + 1}"
        parts.append(
            f'<link name="{name}">{_inertial(link.mass_kg, -link.com_m, link.inertia_kgm2)}</link>'
        )
        parts.append(
            f'<joint name="{robot.joint_names[i]}" type="revolute"><parent link="{parent}"/>'
            f'<child link="{name}"/><origin xyz="0 {-offset:.17g} 0" rpy="0 0 0"/>'
            f'<axis xyz="0 0 1"/><limit lower="{lim.q_min_rad[i]:.17g}" '
            f'upper="{lim.q_max_rad[i]:.17g}" effort="{lim.u_max_nm[i]:.17g}" '
            f'velocity="{lim.qd_max_rad_s[i]:.17g}"/><dynamics damping="0" friction="0"/></joint>'
        )
        parent, offset = name, link.length_m
    # A point mass: zero inertia in the plane, a token one off-plane (see above).
    payload_inertial = (
        f'<inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="{robot.payload_kg:.17g}"/>'
        f'<inertia ixx="{_OFF_PLANE_INERTIA_KGM2}" ixy="0" ixz="0" '
        f'iyy="{_OFF_PLANE_INERTIA_KGM2}" iyz="0" izz="0"/></inertial>'
    )
    parts.append(f'<link name="payload">{payload_inertial}</link>')
    parts.append(
        f'<joint name="payload_mount" type="fixed"><parent link="link{len(robot.links)}"/><child link="payload"/>'
        f'<origin xyz="0 {-robot.links[-1].length_m:.17g} 0" rpy="0 0 0"/></joint>'
    )
    parts.append("</robot>")
    return "\n".join(parts)


def write_urdf(robot: Robot = REFERENCE_ROBOT, directory: str | Path | None = None) -> Path:
    """Write the URDF to ``directory`` (a fresh temp dir by default) and return its path."""
    folder = Path(directory) if directory is not None else Path(tempfile.mkdtemp(prefix="purpose_urdf_"))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "purpose_arm.urdf"
    path.write_text(urdf_text(robot))
    return path
