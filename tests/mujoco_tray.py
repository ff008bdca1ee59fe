"""MuJoCo as an independent oracle for the 3-D object model (docs/PHYSICS3D.md, "MuJoCo check").

A box (the object: b_x by b_y by 2 dz, 1 kg, a solid box's inertia) stands free on a tray. The
tray hangs from a kinematic chain that reproduces the project's frames exactly: a *vehicle* body
with slide x, y, z and hinge z, y, x joints in that order (MuJoCo composes a body's joints
intrinsically, so its orientation is Rz(rz1) Ry(ry1) Rx(rx1)), and a child *tray* body at
(0, 0, h0) with the same six joints (x2, y2, z2, rz2, ry2, rx2). Both bodies are heavy (10 t) and
driven: they start in the prescribed state and each step their generalised forces are set to
M(q) qdd + c(q, qd) (``mj_rne``) for the prescribed joint accelerations qdd, so MuJoCo integrates
the chain along the prescribed motion with its own integrator, exactly as it integrates the box.
(Resetting the chain's positions to the exact motion every step would not do: MuJoCo's
semi-implicit Euler puts the box h^2 a / 2 per step off the exact path, about T h a / 2 = 1 mm per
second at 2 m/s^2, which reads as creep.) The box's reaction on the 10 t chain is negligible; the
chain's orientation stays within ``frame_error`` of R_1 R_2.

Contact settings and why:

- ``timestep`` 1 ms: 20 steps per the contact's 20 ms time constant (MuJoCo wants >= 2) and well
  above the bandwidth of the prescribed motions (a few Hz).
- ``cone="elliptic"``: the model's friction cone is circular; MuJoCo's default pyramidal cone
  approximates it by a pyramid (anisotropic at 45 deg).
- ``condim=3``: sliding friction only, no torsional or rolling friction (the model has none).
- ``friction`` = mu_s on both geoms (MuJoCo takes the larger); MuJoCo has one coefficient, so
  static = kinetic.
- ``impratio=10``: friction constraints ten times stiffer than the normal one; the soft contact's
  creep under a sub-critical tangential load stays under 0.5 mm over a 1-3 s case (impratio=1:
  up to 1.1 mm), against 10 mm or more for every sliding case.
- ``solref``/``solimp`` defaults (0.02 s, damping ratio 1; 0.9..0.95): the box sinks about 0.1 mm;
  the box-on-box collision gives four corner contacts, so tipping about an edge is resolved.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_py.kinematics import rotation_matrix
from firmware_py.model3d import Motion6, Object3DParams

__all__ = ["TrayRun", "run_tray", "chain_pose", "ramp"]

_CHAIN = """
      <joint name="{p}x" type="slide" axis="1 0 0"/>
      <joint name="{p}y" type="slide" axis="0 1 0"/>
      <joint name="{p}z" type="slide" axis="0 0 1"/>
      <joint name="{p}rz" type="hinge" axis="0 0 1"/>
      <joint name="{p}ry" type="hinge" axis="0 1 0"/>
      <joint name="{p}rx" type="hinge" axis="1 0 0"/>
      <inertial pos="0 0 0" mass="1e4" diaginertia="1e4 1e4 1e4"/>"""

# MuJoCo joint order (x, y, z, rz, ry, rx) from the project's coordinates (x, y, z, rx, ry, rz).
_PERM = [0, 1, 2, 5, 4, 3]


def model_xml(p: Object3DParams, dt_s: float = 0.001, impratio: float = 10.0) -> str:
    mu = p.mu_s
    return f"""
<mujoco>
  <option timestep="{dt_s}" gravity="0 0 {-p.g}" cone="elliptic" impratio="{impratio}"/>
  <default><geom condim="3" friction="{mu} 0 0"/></default>
  <worldbody>
    <body name="vehicle">{_CHAIN.format(p="v")}
      <body name="tray" pos="0 0 {p.h0}">{_CHAIN.format(p="t")}
        <geom name="tray" type="box" size="0.5 0.5 0.01" pos="0 0 -0.01"/>
      </body>
    </body>
    <body name="box" pos="0 0 {p.h0 + p.dz}">
      <freejoint/>
      <geom name="object" type="box" size="{p.b_x / 2} {p.b_y / 2} {p.dz}" mass="1"/>
    </body>
  </worldbody>
</mujoco>"""


@dataclass(frozen=True)
class TrayRun:
    """What MuJoCo's box did relative to the tray over a run.

    slide_m: largest displacement of the box's centre along the tray surface [m];
    tilt_deg: largest angle between the box's and the tray's z axes [deg];
    lift_m: largest rise of the box's centre above its resting height [m];
    frame_error: largest |R_tray(MuJoCo) - R_1 R_2| seen (the chain's convention check).
    """

    slide_m: float
    tilt_deg: float
    lift_m: float
    frame_error: float


def chain_pose(vehicle_q, platform_q, p: Object3DParams):
    """MuJoCo's tray pose (origin in the world [m], rotation (3, 3)) for the vehicle's and the
    platform's coordinates (6,) each: the chain's convention check against p_1 + R_1 r_23, R_1 R_2."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(model_xml(p))
    data = mujoco.MjData(model)
    data.qpos[0:6] = np.asarray(vehicle_q, dtype=float)[_PERM]
    data.qpos[6:12] = np.asarray(platform_q, dtype=float)[_PERM]
    mujoco.mj_kinematics(model, data)
    tray = model.body("tray").id
    return data.xpos[tray].copy(), data.xmat[tray].reshape(3, 3).copy()


def run_tray(vehicle: Motion6, platform: Motion6, p: Object3DParams, dt_s: float = 0.001) -> TrayRun:
    """Drive the tray through ``vehicle`` and ``platform`` (arrays over steps of ``dt_s``, both at
    rest at the first step) with the box at rest on it, and measure the box's motion."""
    import mujoco

    if np.any(vehicle.qd[0] != 0.0) or np.any(platform.qd[0] != 0.0):
        raise ValueError("the motion must start at rest (the box starts at rest)")
    model = mujoco.MjModel.from_xml_string(model_xml(p, dt_s))
    data = mujoco.MjData(model)
    tray_id = model.body("tray").id
    box_id = model.body("box").id
    out = np.zeros(model.nv)

    def drive(k: int) -> None:
        data.qpos[0:6] = vehicle.q[k, _PERM]
        data.qpos[6:12] = platform.q[k, _PERM]
        data.qvel[0:6] = vehicle.qd[k, _PERM]
        data.qvel[6:12] = platform.qd[k, _PERM]

    drive(0)
    mujoco.mj_kinematics(model, data)
    rot_tray = data.xmat[tray_id].reshape(3, 3).copy()
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot_tray.ravel())
    data.qpos[12:15] = data.xpos[tray_id] + rot_tray @ np.array([0.0, 0.0, p.dz])
    data.qpos[15:19] = quat
    data.qvel[12:18] = 0.0
    slide = tilt = lift = frame_error = 0.0
    n = vehicle.q.shape[0]
    for k in range(n - 1):
        mujoco.mj_forward(model, data)
        rot_tray = data.xmat[tray_id].reshape(3, 3)
        expected = (rotation_matrix(*vehicle.q[k, 3:]) @ rotation_matrix(*platform.q[k, 3:]))
        frame_error = max(frame_error, float(np.abs(rot_tray - expected).max()))
        rel = rot_tray.T @ (data.xpos[box_id] - data.xpos[tray_id])
        slide = max(slide, float(np.hypot(rel[0], rel[1])))
        lift = max(lift, float(rel[2] - p.dz))
        z_box = data.xmat[box_id].reshape(3, 3)[:, 2]
        tilt = max(tilt, float(np.degrees(np.arccos(np.clip(rot_tray[:, 2] @ z_box, -1.0, 1.0)))))
        data.qacc[0:6] = vehicle.qdd[k, _PERM]
        data.qacc[6:12] = platform.qdd[k, _PERM]
        mujoco.mj_rne(model, data, 1, out)
        data.qfrc_applied[:12] = out[:12]
        mujoco.mj_step(model, data)
    return TrayRun(slide, tilt, lift, frame_error)


def ramp(t_s, rise_s: float):
    """A smoothstep s(t) from 0 to 1 over ``rise_s`` and its integrals and derivatives.

    Returns (int int s, int s, s, s', s'') at ``t_s`` (array): the building block of the test
    motions (e.g. an acceleration a s(t) has velocity a int s and position a int int s).
    """
    t = np.asarray(t_s, dtype=float)
    u = np.clip(t / rise_s, 0.0, 1.0)
    on = t < rise_s
    s = 3 * u**2 - 2 * u**3
    s_d = np.where(on, (6 * u - 6 * u**2) / rise_s, 0.0)
    s_dd = np.where(on, (6 - 12 * u) / rise_s**2, 0.0)
    after = np.maximum(t - rise_s, 0.0)
    s_i = np.where(on, rise_s * (u**3 - u**4 / 2), rise_s / 2 + after)
    s_ii = np.where(on, rise_s**2 * (u**4 / 4 - u**5 / 10), 0.15 * rise_s**2 + rise_s / 2 * after + after**2 / 2)
    return s_ii, s_i, s, s_d, s_dd
