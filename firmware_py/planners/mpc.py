"""MPC: a constrained receding-horizon planner (one OSQP quadratic program per control step).

Decision variables: the tray's accelerations per axis, held over ``block_steps`` (move blocking:
short blocks first, long ones later, 0.5 s in 8 blocks by default), plus a slack on the object's
limits. The state layout is
per axis (:data:`AXES`, here y2, z2, theta2): every axis shares the same 1-D model, so adding
the roll and x axes adds blocks, not structure: :class:`firmware_py.planners3d.mpc3d.
Mpc3DPlanner` is this planner over (x2, y2, z2, rx2, ry2) through the hooks of :class:`MpcPlanner`.

Per axis the model predicts the *actual* tray motion from the reference accelerations: a double
integrator behind ``drive_delay_s`` (whole steps) and, when ``drive_bandwidth_hz`` is set, the
drives' second-order lag (``drive_damping``). With the firmware's lag inverse on (the default)
the drives' lag is already cancelled downstream, so the default model is the delay-free double
integrator: the same prediction is exact in ``aac simulate``. The 1-D model is linear and time
invariant, so its maps from (state, blocked accelerations) to the state at the knots are built
once (:class:`BlockedModel`).

Each step (see docs/PLANNERS.md for the full formulation):

- the vehicle's motion over the horizon is predicted from the *low band* of the estimate
  (second-order low-pass at ``input_lowpass_hz``, below what the drives follow): its value and
  rate, the rate decaying with ``prediction_decay_s`` ("constant acceleration, decaying"), led
  by the low-pass's own delay. The high band is not predicted and not chased (Fig. 5's split);
- the object's f_t, f_n and m_r at each knot are linearised (analytic Jacobian,
  :func:`contact_jacobian`) about the previous plan's predicted trajectory;
- cost: friction (f_t / g)^2 integrated over the horizon, jerk between blocks, return to centre
  of the stroke, a terminal rate, the slacks;
- constraints (hard): acceleration box, tilt / stroke and rates at every knot, every leg's
  length and rate (linearised through the kinematics Jacobian about the current pose) at
  ``leg_knots`` knots; (soft, one slack) the object's friction cone (a share of mu_s), normal
  force and the two tipping edges;
- OSQP is set up once (fixed sparsity; the dense blocks are stored whole) and every step updates
  q, l, u and the matrix values (``update(Px=..., Ax=...)``), warm-started. A failed solve
  (infeasible, non-finite) brakes the tray's motion and is counted; a solve stopped at the
  iteration cap is used (the limiter downstream enforces the hard limits) and counted.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

from ..cost import CostParams
from ..filters import lowpass1, lowpass2
from ..model import ObjectParams, PlanarMotion
from ..platform import PlatformLimiter, PlatformLimits
from .base import Planner, VehicleInput

__all__ = ["AXES", "MpcParams", "BlockedModel", "MpcPlanner", "contact_linear", "contact_jacobian"]

#: the tray coordinates the QP moves, in the order of its variable blocks
AXES = ("y2", "z2", "theta2")


@dataclass(frozen=True)
class MpcParams:
    """The ``[planner.mpc]`` section (SI units).

    Attributes:
        block_steps: control steps per decision block (move blocking); their sum is the horizon
            (default 100 steps = 0.5 s at 200 Hz in 8 blocks: fine first, coarse later).
        input_lowpass_hz: the prediction sees the vehicle signals low-passed here (frequency
            separation: above this the drives cannot follow, so the planner does not chase it).
        pitch_lowpass_hz: the same for the pitch rate and acceleration. Lower: theta1'' is a
            second derivative, its spectrum is the high band's (a 4 mrad, 9 Hz pitch vibration is
            13 rad/s^2), and cancelling its lever-arm force needs the -dz theta2'' push, i.e.
            saturated tilt accelerations at 9 Hz. The vehicle's pitch on the paper's wave and on
            ramps changes below 1 Hz.
        target_lowpass_hz: the tilt target of ``weight_position`` (tilt coordination) follows
            the specific force low-passed here: a slow regulariser, it must not follow a 9 Hz
            pitch vibration's g sin(theta1) (which it did at the force's 8 Hz band: the tray
            tilted 1.7 times the vehicle's pitch at 9 Hz).
        prediction_decay_s: the low band's rate is extrapolated with this time constant.
        rate_lowpass_hz: the rate used for the extrapolation is low-passed again here
            (first order): the extrapolation leads the low band by its own delay, a lead that
            would otherwise give back at 9 Hz what the low-pass took off.
        weight_friction: on (f_t / g)^2 integrated over the horizon [1/s].
        weight_tipping: on (m_r / (g b / 2))^2 integrated (0: tipping only as a constraint).
        weight_jerk: per axis (y2, z2, theta2), on the change of acceleration between blocks
            per second [(s^2 / m)^2 resp. (s^2 / rad)^2].
        weight_acceleration: per axis, on the block accelerations squared, integrated
            [(s^2 / m)^2 resp. (s^2 / rad)^2]. On theta2 it prices the direct push -dz theta2''
            (the cheapest way to cancel a fast sideways force, and one 3 Hz drives cannot
            deliver): fast content is then left to the translation or not chased.
        weight_position: per axis, on ((q - q_target) / q_max)^2 integrated: y2, z2 return to
            centre (target 0), theta2 to the tilt coordination of the predicted low-band force,
            -atan2(f_y, f_z). Without it the plan is blind to a pendulum-like motion of tray and
            tilt that leaves f_t = 0 (y2'' = -g theta2), and it swings.
        weight_rate: per axis, on (qd / qd_max)^2 integrated (damps that motion further, and
            makes the plan take the slow one of the many (y2, theta2) histories that leave f_t = 0:
            HIL horizontal / wave, seed 100, 0.21 / 0.11 at 0.3, 0.052 / 0.060 at 3, ideal 0.017 ->
            0.035; the fast histories are exact on an ideal platform only).
        weight_terminal_rate: per axis, on (qd / qd_max)^2 at the horizon's end.
        weight_slack: quadratic and linear penalty on each slack.
        friction_share: the soft friction cone |f_t| <= friction_share mu_s f_n.
        f_n_min_m_s2, n_min_min_m_s2: soft lower bounds on f_n and on both edges' n_min.
        leg_knots: knots (spread over the horizon) at which the legs are constrained.
        drive_bandwidth_hz: model the drives' second-order lag (None: the tray follows the
            reference, as behind the firmware's lag inverse or in ``aac simulate``).
        drive_damping: its damping ratio.
        drive_delay_s: transport delay between reference and tray, rounded to whole steps.
        refresh_steps: the QP's matrices (the object's linearisation, the legs' Jacobian) are
            rebuilt when the linearisation point moved (see ``MpcPlanner._needs_refresh``) and at
            least every this many steps; in between only q, l, u change (no refactorisation).
        max_iter, eps: OSQP's iteration cap and (absolute = relative) tolerance (max_iter at
            least ``MpcPlanner.OSQP_SETTINGS["adaptive_rho_interval"]``, 50).
        brake_time_s: the fallback brakes every axis's rate with this time constant.
    """

    block_steps: tuple[int, ...] = (1, 2, 3, 6, 10, 16, 26, 36)
    input_lowpass_hz: float = 8.0
    pitch_lowpass_hz: float = 3.0
    target_lowpass_hz: float = 1.0
    prediction_decay_s: float = 0.3
    rate_lowpass_hz: float = 5.0
    weight_friction: float = 100.0
    weight_tipping: float = 0.0
    weight_jerk: tuple[float, float, float] = (1e-7, 1e-7, 1e-8)
    weight_acceleration: tuple[float, float, float] = (0.0, 0.0, 0.0)
    weight_position: tuple[float, float, float] = (0.05, 0.05, 0.5)
    weight_rate: tuple[float, float, float] = (3.0, 3.0, 3.0)
    weight_terminal_rate: tuple[float, float, float] = (0.1, 0.1, 0.1)
    weight_slack: float = 1e5
    friction_share: float = 0.8
    f_n_min_m_s2: float = 2.0
    n_min_min_m_s2: float = 0.5
    leg_knots: int = 3
    refresh_steps: int = 20
    drive_bandwidth_hz: float | None = None
    drive_damping: float = 0.7
    drive_delay_s: float = 0.0
    max_iter: int = 50
    eps: float = 1e-4
    brake_time_s: float = 0.1

    #: the config section (error messages) and the number of axes the per-axis tuples hold
    SECTION: ClassVar[str] = "planner.mpc"
    N_AXES: ClassVar[int] = len(AXES)

    def __post_init__(self) -> None:
        if len(self.block_steps) < 2 or any(not isinstance(b, int) or isinstance(b, bool) or b < 1
                                             for b in self.block_steps):
            raise ValueError(f"{self.SECTION}.block_steps must be >= 2 integers >= 1, got {self.block_steps!r}")
        for name in ("input_lowpass_hz", "pitch_lowpass_hz", "target_lowpass_hz", "prediction_decay_s", "rate_lowpass_hz", "weight_friction", "weight_slack",
                     "friction_share", "drive_damping", "eps", "brake_time_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{self.SECTION}.{name} must be a positive number, got {value!r}")
        for name in ("weight_tipping", "f_n_min_m_s2", "n_min_min_m_s2", "drive_delay_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{self.SECTION}.{name} must be a number >= 0, got {value!r}")
        for name in ("weight_jerk", "weight_acceleration", "weight_position", "weight_rate", "weight_terminal_rate"):
            value = getattr(self, name)
            if len(value) != self.N_AXES or any(not (math.isfinite(v) and v >= 0) for v in value):
                raise ValueError(f"{self.SECTION}.{name} must be {self.N_AXES} numbers >= 0, got {value!r}")
        if self.drive_bandwidth_hz is not None and not (math.isfinite(self.drive_bandwidth_hz)
                                                        and self.drive_bandwidth_hz > 0):
            raise ValueError(f"{self.SECTION}.drive_bandwidth_hz must be > 0 or omitted, got {self.drive_bandwidth_hz!r}")
        for name in ("leg_knots", "max_iter", "refresh_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{self.SECTION}.{name} must be an integer >= 1, got {value!r}")
        if self.friction_share > 1.0:
            raise ValueError(f"{self.SECTION}.friction_share must lie in (0, 1], got {self.friction_share!r}")


# ---------------------------------------------------------------------------------------------
# The 1-D prediction model
# ---------------------------------------------------------------------------------------------

class BlockedModel:
    """The per-axis linear model and its maps to the knots (built once; pure linear algebra).

    State x (``nx``): without lag [q, qd, pipeline]; with lag [q_ref, qd_ref, q, qd, pipeline],
    where q_ref is the reference *after* the delay and pipeline the ``delay_steps`` accelerations
    still in transit (oldest first). Outputs at a step: the tray's q, qd and the acceleration it
    holds over that step. ``maps(steps)`` gives, for each step index n of a list, matrices
    (Mx, Mu) with output(n) = Mx x0 + Mu U (U the block values), for q, qd and qdd.
    """

    def __init__(self, dt_s: float, block_steps, delay_steps: int = 0,
                 bandwidth_hz: float | None = None, damping: float = 0.7):
        self.dt_s = dt = float(dt_s)
        self.block_steps = tuple(int(b) for b in block_steps)
        self.n_blocks = len(self.block_steps)
        self.n_steps = sum(self.block_steps)
        self.starts = np.concatenate(([0], np.cumsum(self.block_steps)[:-1])).astype(int)
        self.ends = np.cumsum(self.block_steps).astype(int)
        self.durations_s = dt * np.array(self.block_steps, dtype=float)
        self.block_of_step = np.repeat(np.arange(self.n_blocks), self.block_steps)
        self.delay_steps = d = int(delay_steps)
        self.lag = bandwidth_hz is not None
        n_core = 4 if self.lag else 2
        self.n_core = n_core
        self.nx = nx = n_core + d
        phi = np.zeros((nx, nx))
        gam = np.zeros(nx)
        # the core's input is the delayed acceleration: the oldest pipeline entry, or u if d == 0
        if self.lag:
            w = 2.0 * math.pi * float(bandwidth_hz)
            a_c = np.array([[0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1], [w * w, 0, -w * w, -2 * damping * w]], float)
            b_c = np.array([0.0, 1.0, 0.0, 0.0])
            big = np.zeros((5, 5))
            big[:4, :4], big[:4, 4] = a_c * dt, b_c * dt
            e = scipy.linalg.expm(big)
            core_phi, core_gam = e[:4, :4], e[:4, 4]
            self.c_q = np.zeros(nx); self.c_q[2] = 1.0
            self.c_qd = np.zeros(nx); self.c_qd[3] = 1.0
            self.c_qdd = np.zeros(nx); self.c_qdd[:4] = [w * w, 0.0, -w * w, -2 * damping * w]
            self.d_qdd_direct = False
        else:
            core_phi = np.array([[1.0, dt], [0.0, 1.0]])
            core_gam = np.array([0.5 * dt * dt, dt])
            self.c_q = np.zeros(nx); self.c_q[0] = 1.0
            self.c_qd = np.zeros(nx); self.c_qd[1] = 1.0
            self.c_qdd = np.zeros(nx)
            if d:
                self.c_qdd[n_core] = 1.0
            self.d_qdd_direct = d == 0  # the tray's acceleration is u itself
        phi[:n_core, :n_core] = core_phi
        if d:
            phi[:n_core, n_core] = core_gam          # driven by the oldest entry
            for i in range(d - 1):
                phi[n_core + i, n_core + i + 1] = 1.0  # shift
            gam[n_core + d - 1] = 1.0
        else:
            gam[:n_core] = core_gam
        self.phi, self.gam = phi, gam
        # trajectory of the state as a linear function of [x0; U]
        nb = self.n_blocks
        traj = np.zeros((self.n_steps + 1, nx, nx + nb))
        x = np.zeros((nx, nx + nb)); x[:, :nx] = np.eye(nx)
        traj[0] = x
        for n in range(self.n_steps):
            u = np.zeros(nx + nb); u[nx + self.block_of_step[n]] = 1.0
            x = phi @ x + np.outer(gam, u)
            traj[n + 1] = x
        self._traj = traj

    def maps(self, steps):
        """((Mx_q, Mu_q), (Mx_qd, Mu_qd), (Mx_qdd, Mu_qdd)) at the given step indices."""
        steps = np.asarray(steps, dtype=int)
        x = self._traj[steps]                    # (k, nx, nx + nb)
        nx = self.nx
        out = []
        for c in (self.c_q, self.c_qd, self.c_qdd):
            m = np.einsum("i,kij->kj", c, x)
            out.append(m)
        if self.d_qdd_direct:
            blocks = self.block_of_step[np.minimum(steps, self.n_steps - 1)]
            out[2][np.arange(steps.size), nx + blocks] += 1.0
        return tuple((m[:, :nx], m[:, nx:]) for m in out)

    def advance(self, x: np.ndarray, u: float) -> np.ndarray:
        """One step of the model from x under the reference acceleration u."""
        return self.phi @ x + self.gam * u


# ---------------------------------------------------------------------------------------------
# The object's contact, linearised (vehicle form, vectorised over knots)
# ---------------------------------------------------------------------------------------------

def contact_linear(p: ObjectParams, f_y, f_z, omega1, alpha1, q, qd, qdd, jacobian: bool = True):
    """(f_t, f_n, m_r) and their Jacobians with respect to the tray's (q, qd, qdd).

    Arguments are arrays over knots: the vehicle's specific force at the base centre and pitch
    rate / acceleration (vehicle frame), the tray's q, qd, qdd (k, 3) in :data:`AXES` order.
    Returns (values (3, k), jac (3, k, 3, 3)) with jac[o, k, v, a] = d out_o / d (v-th
    derivative of axis a); jac is None with ``jacobian=False`` (the planner needs the values
    every step, the Jacobian only when it rebuilds its matrices). The same expressions as
    :func:`firmware_py.model.contact_vehicle` (a test checks both against it and the Jacobian
    against finite differences).
    """
    dz, h0, k2 = p.dz, p.h0, p.k2
    y, z, th = q[:, 0], q[:, 1], q[:, 2]
    yd, zd, thd = qd[:, 0], qd[:, 1], qd[:, 2]
    ydd, zdd, thdd = qdd[:, 0], qdd[:, 1], qdd[:, 2]
    c, s = np.cos(th), np.sin(th)
    w, a = omega1, alpha1
    ww = w * w
    w2 = thd * thd
    dzc, dzs = dz * c, dz * s
    s_y = y - dzs
    s_z = h0 + z + dzc
    sd_y = yd - dzc * thd
    sd_z = zd - dzs * thd
    sdd_y = ydd + dzs * w2 - dzc * thdd
    sdd_z = zdd - dzc * w2 - dzs * thdd
    two_w = 2.0 * w
    fq_y = f_y + sdd_y - two_w * sd_z - a * s_z - ww * s_y
    fq_z = f_z + sdd_z + two_w * sd_y + a * s_y - ww * s_z
    f_t = fq_y * c + fq_z * s
    f_n = fq_z * c - fq_y * s
    m_r = k2 * (a + thdd) - f_t * dz
    vals = np.stack([f_t, f_n, m_r])
    if not jacobian:
        return vals, None
    k = th.size
    # d fq / d variable: (2, k, 3 derivs, 3 axes)
    d = np.zeros((2, k, 3, 3))
    d[0, :, 0, 0] = -ww; d[1, :, 0, 0] = a               # y
    d[0, :, 0, 1] = -a;  d[1, :, 0, 1] = -ww             # z
    d[1, :, 1, 0] = two_w                                # yd
    d[0, :, 1, 1] = -two_w                               # zd
    d[0, :, 2, 0] = 1.0                                  # ydd
    d[1, :, 2, 1] = 1.0                                  # zdd
    # theta: d s / d theta = (-dz c, -dz s), d sd / d theta = (dz s thd, -dz c thd),
    # d sdd / d theta = (dz (c w2 + s thdd), dz (s w2 - c thdd))
    dsdd_y = dzc * w2 + dzs * thdd
    dsdd_z = dzs * w2 - dzc * thdd
    d[0, :, 0, 2] = dsdd_y + two_w * dzc * thd + a * dzs + ww * dzc
    d[1, :, 0, 2] = dsdd_z + two_w * dzs * thd - a * dzc + ww * dzs
    # theta'
    d[0, :, 1, 2] = 2.0 * dzs * (thd + w)
    d[1, :, 1, 2] = -2.0 * dzc * (thd + w)
    # theta''
    d[0, :, 2, 2] = -dzc
    d[1, :, 2, 2] = -dzs
    cc, ss = c[:, None, None], s[:, None, None]
    jac = np.empty((3, k, 3, 3))
    jac[0] = cc * d[0] + ss * d[1]
    jac[1] = cc * d[1] - ss * d[0]
    jac[0, :, 0, 2] += f_n      # the rotation of the tray axes themselves
    jac[1, :, 0, 2] -= f_t
    jac[2] = -dz * jac[0]
    jac[2, :, 2, 2] += k2
    return vals, jac


def contact_jacobian(p: ObjectParams, *args):
    """The Jacobian part of :func:`contact_linear`."""
    return contact_linear(p, *args)[1]


# ---------------------------------------------------------------------------------------------
# The planner
# ---------------------------------------------------------------------------------------------

class MpcPlanner(Planner):
    """The receding-horizon QP planner (see the module docstring).

    Variables x = [U (axis-major: y2 blocks, z2 blocks, theta2 blocks), s_obj]; s_obj >= 0
    relaxes the object's limits (soft). The state and leg limits are hard rows: from any state
    the limiter downstream admits, braking within the acceleration box keeps them, so they are
    feasible (a state outside them, e.g. after a fault, makes the QP infeasible: the fallback
    brakes). Soft state limits were tried and dropped: a slack cheap enough for OSQP's
    conditioning let the plans lean on it and the limiter then clamped them.
    """

    name = "mpc"
    translates = True
    #: every cost term but the slacks' is multiplied by this, so that a typical cost is O(1) next
    #: to the slacks' penalty (OSQP converges in tens of iterations instead of hundreds)
    COST_SCALE = 3e3
    #: OSQP's settings besides the iteration cap and tolerances (``max_iter``, ``eps``). The rho
    #: adaptation interval is what OSQP picks itself with check_termination 5; it is stated because
    #: max_iter must not fall below it: rho then never adapts and the solves stop converging
    #: (max_iter 30: every solve capped, ideal horizontal 2.4; 50: as good as 100)
    OSQP_SETTINGS = {"polishing": False, "check_termination": 5, "adaptive_rho": True, "adaptive_rho_interval": 50}

    # ---- what a subclass over other axes (the 6-DOF :class:`..planners3d.mpc3d.Mpc3DPlanner`)
    # replaces: the axes, the object's outputs and rows, the input's prediction, the legs' pose
    #: the tray coordinates the QP moves (its variable blocks, in order)
    axes: ClassVar[tuple[str, ...]] = AXES
    #: the column(s) of the axes that tilt (the tilt target of ``weight_position``, the refresh test)
    TILT_COLS: ClassVar = 2
    #: the contact outputs (rows of :func:`contact_linear`) that are tangential forces (friction
    #: cost) and the (moment, base side) pairs of the tipping cost
    TANGENTIAL: ClassVar[tuple[int, ...]] = (0,)
    #: the number of contact outputs (planar: f_t, f_n, m_r)
    N_OUT: ClassVar[int] = 3
    #: object rows (each one per force knot) and the sign of the slack in them
    OBJECT_ROWS: ClassVar[tuple[tuple[str, float], ...]] = (
        ("fric_pos", -1.0), ("fric_neg", -1.0), ("f_n", 1.0), ("tip_pos", 1.0), ("tip_neg", 1.0))
    #: linearisation-point tolerances of the predicted vehicle channels (see _needs_refresh)
    REFRESH_TOL: ClassVar[tuple[float, ...]] = (0.2, 0.2, 0.05, 0.5)
    #: the pose change per axis after which the legs are linearised again
    LEG_TOL: ClassVar[tuple[float, ...]] = (0.002, 0.002, 0.01)
    #: spread a refresh over two steps (the compute's tail): the step that finds the
    #: linearisation point moved linearises the object's rows (:meth:`_object_rows`) and solves
    #: with the matrices OSQP holds; the next step installs the rows and refactorises (a leg
    #: refresh due on the first step waits for the second: one refactorisation). The rows are
    #: then one step older when used, as they are on every step between refreshes.
    SPREAD_REFRESH: ClassVar[bool] = False

    def __init__(self, params: MpcParams = MpcParams(), model: ObjectParams = ObjectParams(),
                 cost: CostParams = CostParams(), limits: PlatformLimits = PlatformLimits(),
                 geometry=None, leg_rate_max_m_s: float = 0.5):
        from .. import kinematics
        self.params = params
        self.model = model
        self.cost = cost
        self.limits = limits
        self.kin = kinematics
        self.geometry = geometry if geometry is not None else kinematics.StewartGeometry.default()
        self.leg_rate_max_m_s = float(leg_rate_max_m_s)
        self.leg_margin_m = float(limits.leg_margin_m)

    def _limit_arrays(self):
        """(q_max, qd_max, qdd_max) per axis."""
        return self.limits.q_max, self.limits.qd_max, self.limits.qdd_max

    def _tipping(self):
        """((output row, base side [m]), ...) of the tipping cost."""
        return ((2, self.model.b),)

    def _axes_of(self, v) -> np.ndarray:
        """The QP's axes of a fed-back state vector."""
        return np.array(v, dtype=float)

    # ------------------------------------------------------------------ set-up
    def reset(self, dt_s: float) -> None:
        super().reset(dt_s)
        p = self.params
        dt = self.dt_s
        self.delay_steps = int(round(p.drive_delay_s / dt))
        self.bm = bm = BlockedModel(dt, p.block_steps, self.delay_steps, p.drive_bandwidth_hz, p.drive_damping)
        self._q_max, self._qd_max, self._qdd_max = self._limit_arrays()
        nb, na = bm.n_blocks, len(self.axes)
        self.na, self.nb = na, nb
        self.n_u = na * nb
        self.n_var = self.n_u + 1
        self.i_obj = self.n_u
        # knots: forces at block starts; state limits at block ends; legs at a spread subset
        (self.Fq_x, self.Fq_u), (self.Fqd_x, self.Fqd_u), (self.Fqdd_x, self.Fqdd_u) = bm.maps(bm.starts)
        (self.Sq_x, self.Sq_u), (self.Sqd_x, self.Sqd_u), _ = bm.maps(bm.ends)
        self.tau_force = dt * bm.starts.astype(float)
        self.tau_state = dt * bm.ends.astype(float)
        self.w_knot = bm.durations_s
        self.leg_idx = np.unique(np.round(np.linspace(0, nb - 1, min(p.leg_knots, nb))).astype(int))
        self._reset_input()
        # model state per axis, history for the delay
        self.x_axes = np.zeros((na, bm.nx))
        self._fb_hist = deque(maxlen=self.delay_steps + 1)
        self._qd_prev = None
        self.u_prev = np.zeros(na)
        self.U = np.zeros((na, nb))                     # the last plan
        self._build_cost_maps()
        self._build_structure()
        self.solves = self.fallbacks = self.inaccurate = self.refreshes = 0
        self.iterations_max = self.iterations_total = 0
        self.solve_us = deque(maxlen=1 << 16)
        self._solver = None
        self._ext = None        # OSQP's extension object (see _solve)
        self._lin = None        # (tilt knots, predicted vehicle channels) of the last matrix refresh
        self._leg_lin = None    # pose of the last leg Jacobian
        self._steps_since_refresh = 0
        self._A_out_pending = None   # rows of a spread refresh, installed next step
        self._refresh_tol = np.array(self.REFRESH_TOL)
        self._leg_tol = np.array(self.LEG_TOL)

    def _reset_input(self) -> None:
        """The input's low-pass filters and the prediction's ramps (planar: f_y, f_z, omega1, alpha1)."""
        p, dt = self.params, self.dt_s
        fs = 1.0 / dt
        # the input's low band
        corner = min(p.input_lowpass_hz, 0.45 * fs)
        corner_pitch = min(p.pitch_lowpass_hz, 0.45 * fs)
        self.lowpass = [lowpass2(corner, fs), lowpass2(corner, fs),
                        lowpass2(corner_pitch, fs), lowpass2(corner_pitch, fs)]   # f_y, f_z, omega1, alpha1
        lead = math.sqrt(2.0) / (2.0 * math.pi)
        self.lowpass_lead_s = np.array([lead / corner, lead / corner, lead / corner_pitch, lead / corner_pitch])
        self.target_lowpass = [lowpass2(min(p.target_lowpass_hz, 0.45 * fs), fs) for _ in range(2)]
        self.rate_lowpass = [lowpass1(min(p.rate_lowpass_hz, 0.45 * fs), fs) for _ in range(4)]
        T = p.prediction_decay_s
        self._ramp_force = self.lowpass_lead_s[:, None] + T * (1.0 - np.exp(-self.tau_force / T))[None, :]
        self._ramp_state = self.lowpass_lead_s[:2, None] + T * (1.0 - np.exp(-self.tau_state / T))[None, :]
        self._low_prev = None

    def _build_cost_maps(self) -> None:
        p, bm, S = self.params, self.bm, self.COST_SCALE
        nb, na = self.nb, self.na
        q_max, qd_max = self._q_max, self._qd_max
        D = np.eye(nb) - np.eye(nb, k=-1)
        jerk_scale = 1.0 / np.concatenate(([self.dt_s], 0.5 * (bm.durations_s[1:] + bm.durations_s[:-1])))
        Dw = D * jerk_scale[:, None]
        dur = bm.durations_s[:, None]
        self.P_u_const = np.zeros((self.n_u, self.n_u))
        self._w_pos = np.array([2.0 * S * p.weight_position[i] / q_max[i] ** 2 for i in range(na)])
        self._w_rate = np.array([2.0 * S * p.weight_rate[i] / qd_max[i] ** 2 for i in range(na)])
        self._w_term = np.array([2.0 * S * p.weight_terminal_rate[i] / qd_max[i] ** 2 for i in range(na)])
        self._w_jerk = np.array([2.0 * S * p.weight_jerk[i] for i in range(na)])
        for i in range(na):
            sl = slice(i * nb, (i + 1) * nb)
            self.P_u_const[sl, sl] = (self._w_jerk[i] * Dw.T @ Dw
                                      + 2.0 * S * p.weight_acceleration[i] * np.diag(bm.durations_s)
                                      + self._w_pos[i] * self.Sq_u.T @ (dur * self.Sq_u)
                                      + self._w_rate[i] * self.Sqd_u.T @ (dur * self.Sqd_u)
                                      + self._w_term[i] * np.outer(self.Sqd_u[-1], self.Sqd_u[-1]))
        # linear-term maps: q_u[axis] = (free - target) @ M
        self._M_pos = dur * self.Sq_u            # (ks, nb)
        self._M_rate = dur * self.Sqd_u
        self._jerk_row = Dw[0] * jerk_scale[0]    # times u_prev
        self._wk = S * p.weight_friction * self.w_knot / self.model.g ** 2
        self._wt = [(o, S * p.weight_tipping * self.w_knot / (0.5 * self.model.g * b) ** 2) for o, b in self._tipping()]

    def _extra_rows(self):
        """((name, count), ...) of further hard rows after the legs' (planar: none); their
        mask, matrix and bounds are the subclass's (:meth:`_fill_extra_rows`)."""
        return ()

    def _fill_extra_rows(self, mask, A, l, u) -> None:
        """Set the fixed mask, matrix and bounds of :meth:`_extra_rows`."""

    def _build_structure(self) -> None:
        """Row layout of A and the fixed sparsity (dense blocks stored whole)."""
        nb, na, nu = self.nb, self.na, self.n_u
        kl = self.leg_idx.size
        rows = {}
        r = 0
        for name, count in ((("box", self.n_var), ("q", na * nb), ("qd", na * nb), ("leg", 6 * kl),
                             ("legd", 6 * kl)) + tuple(self._extra_rows())
                            + tuple((name, nb) for name, _ in self.OBJECT_ROWS)):
            rows[name] = slice(r, r + count)
            r += count
        self.rows = rows
        self.n_con = r
        mask = np.zeros((r, self.n_var), dtype=bool)
        A = np.zeros((r, self.n_var))
        inf = osqp.constant("OSQP_INFTY")      # OSQP's infinity; the per-step update does not clamp
        l = np.full(r, -inf)
        u = np.full(r, inf)
        mask[rows["box"], :] = np.eye(self.n_var, dtype=bool)
        A[rows["box"], :] = np.eye(self.n_var)
        # the limiter downstream brakes with BRAKE_SHARE of the acceleration limit: plans that
        # brake harder would be clamped there, so the plan keeps to the same share
        qdd_max = PlatformLimiter.BRAKE_SHARE * self._qdd_max
        l[rows["box"]] = np.concatenate((np.repeat(-qdd_max, nb), [0.0]))
        u[rows["box"]] = np.concatenate((np.repeat(qdd_max, nb), [inf]))
        q_max, qd_max = self._q_max, self._qd_max
        for name, m_u, lim in (("q", self.Sq_u, q_max), ("qd", self.Sqd_u, qd_max)):
            start = rows[name].start
            for i in range(na):
                rr = slice(start + i * nb, start + (i + 1) * nb)
                mask[rr, i * nb:(i + 1) * nb] = True
                A[rr, i * nb:(i + 1) * nb] = m_u
        for name in ("leg", "legd"):
            mask[rows[name], :nu] = True
        self._fill_extra_rows(mask, A, l, u)
        for name, sign in self.OBJECT_ROWS:
            mask[rows[name], :nu] = True
            mask[rows[name], self.i_obj] = True
            A[rows[name], self.i_obj] = sign
        self.A_mask, self.A, self.l, self.u = mask, A, l, u
        self.P_mask = np.triu(np.ones((self.n_var, self.n_var), dtype=bool))
        self.P = np.zeros((self.n_var, self.n_var))
        w = self.params.weight_slack
        self.P[self.i_obj, self.i_obj] = 2.0 * w
        self.q_lin = np.zeros(self.n_var)
        self.q_lin[self.n_u:] = w
        self._A_mask_T = mask.T.copy()
        self._P_mask_T = self.P_mask.T.copy()
        # the object's outputs' rows (n_out, kf, nu), rebuilt on a refresh
        self.A_out = np.zeros((self.N_OUT, nb, nu))
        self._G_u = np.stack((self.Fq_u, self.Fqd_u, self.Fqdd_u))     # (3, kf, nb)

    # ------------------------------------------------------------------ per step
    def _predict_vehicle(self, u: VehicleInput):
        """Low band of (f_y, f_z, omega1, alpha1) extrapolated at the force knots (4, kf), and
        (f_y, f_z) at the state knots (2, ks)."""
        x = (float(u.f_vehicle[0]), float(u.f_vehicle[1]), float(u.omega1_rad_s), float(u.alpha1_rad_s2))
        if self._low_prev is None:
            for filt, x0 in zip(self.lowpass + self.target_lowpass, x + x[:2]):
                filt.reset(x0)
        self.tilt_target = -math.atan2(self.target_lowpass[0](x[0]), self.target_lowpass[1](x[1]))
        low = np.array([filt(v) for filt, v in zip(self.lowpass, x)])
        if self._low_prev is None:
            for filt in self.rate_lowpass:
                filt.reset(0.0)
            rate = np.zeros(4)
        else:
            rate = np.array([filt(v) for filt, v in zip(self.rate_lowpass, (low - self._low_prev) / self.dt_s)])
        self._low_prev = low
        pred = low[:, None] + rate[:, None] * self._ramp_force
        # the pitch rate integrates the pitch acceleration's low band (held)
        pred[2] = low[2] + rate[2] * self.lowpass_lead_s[2] + low[3] * self.tau_force
        at_state = low[:2, None] + rate[:2, None] * self._ramp_state
        return pred, at_state

    def _update_model_state(self, state: PlanarMotion) -> None:
        """The model's state per axis from the fed-back reference (q, qd) and the delay's history."""
        bm = self.bm
        q, qd = self._axes_of(state.q), self._axes_of(state.qd)
        applied = self.u_prev if self._qd_prev is None else (qd - self._qd_prev) / self.dt_s
        self._qd_prev = qd
        if not self._fb_hist:
            for _ in range(self.delay_steps + 1):
                self._fb_hist.append((q, qd))
            self.x_axes[:] = 0.0
            self.x_axes[:, 0], self.x_axes[:, 1] = q, qd
            if bm.lag:
                self.x_axes[:, 2], self.x_axes[:, 3] = q, qd
            return
        self._fb_hist.append((q, qd))
        self.x_axes = self.x_axes @ bm.phi.T + np.outer(applied, bm.gam)
        # the reference part of the state is known exactly: the fed-back state delay_steps ago
        # (the drives' part, with a lag, is the model's own)
        q_old, qd_old = self._fb_hist[0]
        self.x_axes[:, 0], self.x_axes[:, 1] = q_old, qd_old

    def _contact(self, veh: np.ndarray, q, qd, qdd, jacobian: bool):
        """The object's outputs (N_OUT, k) at the knots and their Jacobian (N_OUT, k, 3, na)
        with respect to the tray's (q, qd, qdd) per axis (None without ``jacobian``)."""
        return contact_linear(self.model, veh[0], veh[1], veh[2], veh[3], q, qd, qdd, jacobian=jacobian)

    def _object_bounds(self, c: np.ndarray, refresh: bool) -> None:
        """The object's soft rows from the outputs' constant parts c (N_OUT, kf) (bounds every
        step, the matrix rows from ``A_out`` on a refresh): |f_t| <= m f_n, f_n >= f_n_min,
        f_n / 2 -+ m_r / b >= n_min_min."""
        p, A, l, ub, rows = self.params, self.A, self.l, self.u, self.rows
        c_ft, c_fn, c_mr = c
        m = p.friction_share * self.model.mu_s
        b = self.model.b
        ub[rows["fric_pos"]] = -(c_ft - m * c_fn)
        ub[rows["fric_neg"]] = -(-c_ft - m * c_fn)
        l[rows["f_n"]] = p.f_n_min_m_s2 - c_fn
        l[rows["tip_pos"]] = p.n_min_min_m_s2 - (0.5 * c_fn - c_mr / b)
        l[rows["tip_neg"]] = p.n_min_min_m_s2 - (0.5 * c_fn + c_mr / b)
        if refresh:
            nu = self.n_u
            A_ft, A_fn, A_mr = self.A_out
            A[rows["fric_pos"], :nu] = A_ft - m * A_fn
            A[rows["fric_neg"], :nu] = -A_ft - m * A_fn
            A[rows["f_n"], :nu] = A_fn
            A[rows["tip_pos"], :nu] = 0.5 * A_fn - A_mr / b
            A[rows["tip_neg"], :nu] = 0.5 * A_fn + A_mr / b

    def _pose6(self, q0: np.ndarray) -> np.ndarray:
        """The kinematics' pose of the QP's axes q0."""
        return self.kin.planar_to_pose6(q0[0], q0[1], q0[2], self.geometry.h0_m)

    #: the columns of the kinematics' pose (x, y, z, rx, ry, rz) that are the QP's axes
    LEG_COLS: ClassVar = slice(1, 4)

    def step(self, u: VehicleInput, state: PlanarMotion) -> np.ndarray:
        t0 = time.perf_counter()
        p = self.params
        nb, na, nu = self.nb, self.na, self.n_u
        self._update_model_state(state)
        veh, veh_state = self._predict_vehicle(u)
        X = self.x_axes
        U_nom = self.U
        free_q = self.Fq_x @ X.T                        # (kf, na)
        nom_q = free_q + self.Fq_u @ U_nom.T
        nom_qd = self.Fqd_x @ X.T + self.Fqd_u @ U_nom.T
        nom_qdd = self.Fqdd_x @ X.T + self.Fqdd_u @ U_nom.T
        pending = self._A_out_pending
        if pending is not None:
            # the second half of a spread refresh: install the rows linearised last step
            self.A_out, self._A_out_pending = pending, None
            refresh, linearise = True, False
        else:
            refresh = linearise = self._needs_refresh(nom_q[:, self.TILT_COLS], veh)
        vals, jac = self._contact(veh, nom_q, nom_qd, nom_qdd, jacobian=linearise)
        if linearise and self.SPREAD_REFRESH:
            A_new = self._object_rows(jac)
            if self._solver is not None:
                # this step keeps the matrices OSQP holds (its rows, its bounds' constant parts);
                # the next one installs the new rows and refactorises
                self._A_out_pending, refresh = A_new, False
            else:
                self.A_out = A_new
        elif linearise:
            # out(U) = vals + sum_v jac_v G_v (U - U_nom): the rows A_out (N_OUT, kf, nu)
            for i in range(na):
                self.A_out[:, :, i * nb:(i + 1) * nb] = (
                    jac[:, :, 0, i, None] * self.Fq_u + jac[:, :, 1, i, None] * self.Fqd_u
                    + jac[:, :, 2, i, None] * self.Fqdd_u)
        A_out = self.A_out
        c = vals - A_out @ U_nom.reshape(-1)
        # ---- cost: the linear term every step, the quadratic one on a refresh
        ql = self.q_lin
        qu = None
        for o in self.TANGENTIAL:
            term = 2.0 * (A_out[o].T @ (self._wk * c[o]))
            qu = term if qu is None else qu + term
        if p.weight_tipping > 0:
            for o, wt in self._wt:
                qu += 2.0 * (A_out[o].T @ (wt * c[o]))
        S_free_q = self.Sq_x @ X.T                        # (ks, na)
        S_free_qd = self.Sqd_x @ X.T
        tilt_target = self.tilt_target
        dev = S_free_q.copy()
        dev[:, self.TILT_COLS] -= tilt_target
        qu_axes = (self._w_pos[:, None] * (dev.T @ self._M_pos) + self._w_rate[:, None] * (S_free_qd.T @ self._M_rate)
                   + self._w_term[:, None] * np.outer(S_free_qd[-1], self.Sqd_u[-1])
                   - self._w_jerk[:, None] * np.outer(self.u_prev, self._jerk_row))
        ql[:nu] = qu + qu_axes.reshape(-1)
        if refresh:
            Pu = None
            for o in self.TANGENTIAL:
                term = 2.0 * (A_out[o].T @ (self._wk[:, None] * A_out[o]))
                Pu = term if Pu is None else Pu + term
            if p.weight_tipping > 0:
                for o, wt in self._wt:
                    Pu += 2.0 * (A_out[o].T @ (wt[:, None] * A_out[o]))
            self.P[:nu, :nu] = self.P_u_const + Pu
        # ---- constraints
        A, l, ub, rows = self.A, self.l, self.u, self.rows
        q_max, qd_max = self._q_max, self._qd_max
        sq, sqd = rows["q"], rows["qd"]
        ub[sq] = (q_max[:, None] - S_free_q.T).reshape(-1)
        l[sq] = (-q_max[:, None] - S_free_q.T).reshape(-1)
        ub[sqd] = (qd_max[:, None] - S_free_qd.T).reshape(-1)
        l[sqd] = (-qd_max[:, None] - S_free_qd.T).reshape(-1)
        self._extra_bounds(S_free_q, S_free_qd)
        # legs, linearised about the current pose: l = l0 + J (q - q0), l' = J qd
        q0 = self._axes_of(state.q)
        leg_refresh = self._leg_lin is None or (self._A_out_pending is None and bool(
            (np.abs(q0 - self._leg_lin) > self._leg_tol).any()))
        if leg_refresh:
            self._legs_linearise(q0)
        li = self.leg_idx
        leg_free = self._l0[:, None] + self._J @ (S_free_q[li] - self._leg_lin).T    # (6, kl)
        legd_free = self._J @ S_free_qd[li].T
        g = self.geometry
        ub[rows["leg"]] = (g.leg_max_m - self.leg_margin_m - leg_free).reshape(-1)
        l[rows["leg"]] = (g.leg_min_m + self.leg_margin_m - leg_free).reshape(-1)
        vmax = self.leg_rate_max_m_s
        ub[rows["legd"]] = (vmax - legd_free).reshape(-1)
        l[rows["legd"]] = (-vmax - legd_free).reshape(-1)
        self._object_bounds(c, refresh)
        command = self._solve(refresh or leg_refresh, state, p_changed=refresh)
        self.solve_us.append((time.perf_counter() - t0) * 1e6)
        return command

    def _object_rows(self, jac: np.ndarray) -> np.ndarray:
        """The rows A_out (N_OUT, kf, nu) of the object's outputs from their Jacobian (N_OUT,
        kf, 3, na) (:meth:`_contact`), as a new array: out(U) = vals + A_out (U - U_nom)."""
        out = np.einsum("okva,vkb->okab", jac, self._G_u, optimize=False)
        return out.reshape(self.N_OUT, self.nb, self.n_u)

    def _extra_bounds(self, S_free_q: np.ndarray, S_free_qd: np.ndarray) -> None:
        """Bounds of :meth:`_extra_rows` for the free response (q, qd) at the state knots (ks, na)."""

    def _needs_refresh(self, theta_knots: np.ndarray, veh: np.ndarray) -> bool:
        """Rebuild the matrices when the linearisation point moved (tilt 0.01 rad, force
        0.2 m/s^2, pitch rate 0.05 rad/s, pitch acceleration 0.5 rad/s^2 at any knot) or after
        ``refresh_steps`` steps."""
        self._steps_since_refresh += 1
        last = self._lin
        if (last is None or self._steps_since_refresh >= self.params.refresh_steps
                or np.abs(theta_knots - last[0]).max() > 0.01
                or (np.abs(veh - last[1]).max(axis=1) > self._refresh_tol).any()):
            self._lin = (theta_knots.copy(), veh.copy())
            self._steps_since_refresh = 0
            self.refreshes += 1
            return True
        return False

    def _legs_linearise(self, q0: np.ndarray) -> None:
        self._l0, jac6 = self.kin.lengths_and_jacobian(self.geometry, self._pose6(q0))
        self._J = J = np.ascontiguousarray(jac6[:, self.LEG_COLS])  # (6, na): planar y, z, rx
        self._leg_lin = q0.copy()
        nb, kl = self.nb, self.leg_idx.size
        Sq_u, Sqd_u = self.Sq_u[self.leg_idx], self.Sqd_u[self.leg_idx]
        rows_q = (J[:, None, :, None] * Sq_u[None, :, None, :]).reshape(6 * kl, self.n_u)
        rows_qd = (J[:, None, :, None] * Sqd_u[None, :, None, :]).reshape(6 * kl, self.n_u)
        self.A[self.rows["leg"], :self.n_u] = rows_q
        self.A[self.rows["legd"], :self.n_u] = rows_qd

    def _solve(self, matrices_changed: bool, state: PlanarMotion, p_changed: bool = True) -> np.ndarray:
        """Update OSQP's data (vectors every step; the matrices' values when they changed,
        refactorising) and solve, warm-started from the last solution.

        The per-step calls go to OSQP's extension object (``OSQP._solver``) when it has the
        methods used: the Python wrapper's ``update`` / ``solve`` clamp the bounds, keep a
        derivative cache and copy every info field into a namespace, ~60 us a step at 200 Hz.
        The bounds are kept within +-OSQP_INFTY here instead (set once in ``_build_structure``).
        """
        p, nb, na = self.params, self.nb, self.na
        try:
            if self._solver is None:
                P_sp = sp.csc_matrix(self.P_mask.astype(float))
                A_sp = sp.csc_matrix(self.A_mask.astype(float))
                P_sp.data[:] = self.P.T[self._P_mask_T]
                A_sp.data[:] = self.A.T[self._A_mask_T]
                self._solver = osqp.OSQP()
                self._solver.setup(P_sp, self.q_lin, A_sp, self.l, self.u, verbose=False, warm_starting=True,
                                   max_iter=p.max_iter, eps_abs=p.eps, eps_rel=p.eps, **self.OSQP_SETTINGS)
                ext = getattr(self._solver, "_solver", None)
                self._ext = ext if all(hasattr(ext, a) for a in ("update_data_vec", "update_data_mat", "solve",
                                                                  "info", "solution")) else None
            elif self._ext is not None:
                self._ext.update_data_vec(q=self.q_lin, l=self.l, u=self.u)
                if matrices_changed:
                    self._ext.update_data_mat(P_x=self.P.T[self._P_mask_T] if p_changed else None, P_i=None,
                                              A_x=self.A.T[self._A_mask_T], A_i=None)
            elif matrices_changed:
                self._solver.update(q=self.q_lin, l=self.l, u=self.u, Px=self.P.T[self._P_mask_T],
                                    Ax=self.A.T[self._A_mask_T])
            else:
                self._solver.update(q=self.q_lin, l=self.l, u=self.u)
            if self._ext is not None:
                self._ext.solve()
                info = self._ext.info
                x = np.array(self._ext.solution.x)
            else:
                res = self._solver.solve(raise_error=False)
                info, x = res.info, res.x
            self.last_info = info
            status = info.status_val
        except Exception:   # noqa: BLE001 - any solver failure falls back to braking
            status, x = -1, None
        self.solves += 1
        # OSQP 1.x: 1 solved, 2 solved inaccurate, 7 iteration cap, 8 time limit (usable iterates);
        # 3-6 (primal / dual infeasible), 9 non-convex, 10-11 and exceptions: fall back
        if x is None or status not in (1, 2, 7, 8) or not np.all(np.isfinite(x)):
            return self._fallback(state)
        if status != 1:
            self.inaccurate += 1
        it = int(info.iter)
        self.iterations_max = max(self.iterations_max, it)
        self.iterations_total += it
        self.U = x[:self.n_u].reshape(na, nb)
        cmd = self.U[:, 0].copy()
        self.u_prev = cmd
        return cmd

    def _fallback(self, state: PlanarMotion) -> np.ndarray:
        """Brake the tray's motion (every axis's rate to zero with ``brake_time_s``), counted."""
        self.fallbacks += 1
        qdd_max = PlatformLimiter.BRAKE_SHARE * self._qdd_max
        cmd = np.clip(-self._axes_of(state.qd) / self.params.brake_time_s, -qdd_max, qdd_max)
        self.U = np.repeat(cmd[:, None], self.nb, axis=1)
        self.u_prev = cmd
        self._solver = None    # set up afresh next step
        self._lin = None
        self._A_out_pending = None
        return cmd

    def diagnostics(self) -> dict:
        times = np.asarray(self.solve_us) if self.solve_us else np.zeros(1)
        return {
            "mpc_solves": self.solves,
            "mpc_fallbacks": self.fallbacks,
            "mpc_inaccurate": self.inaccurate,
            "mpc_refreshes": self.refreshes,
            "mpc_iterations_max": self.iterations_max,
            "mpc_iterations_mean": self.iterations_total / max(1, self.solves - self.fallbacks),
            "mpc_step_us_median": float(np.median(times)),
            "mpc_step_us_p99": float(np.percentile(times, 99)),
        }
