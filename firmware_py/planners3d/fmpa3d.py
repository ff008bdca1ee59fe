"""3DOF-FMPA generalised to 6-DOF: tilt about both axes towards the specific force, turning about
the object's centre of mass, and translation from a spherical pendulum (DESIGN.md section 10).

- Tilt. The target tilt (rx2*, ry2*) turns the tray normal along the specific force at the
  object's centre of mass Q (:func:`.base.tilt_towards`, capped to the cone): with the tray turning
  about Q that is where mu = 0. The target is the *input itself* (as in the planar 3DOF-FMPA,
  whose module docstring gives the measurements against a low band), carried to Q with the
  vehicle's rates and the pendulum's translation. The FMPA step chooses the tilt acceleration a
  (2-vector, held over the look-ahead) that minimises the predicted tilt error at the look-ahead
  points h_k, sum_k |tau + tau' h_k + a h_k^2 / 2 - (tau* + tau*' h_k)|^2, the target extrapolated
  linearly as the FMPA extrapolates its input. Small-angle mu is proportional to that error, so
  this is the FMPA's look-ahead search on mu^2, solved in closed form rather than by Brent's
  method (with look-ahead points 30 and 60 ms it acts as a PD law of about 4 Hz, damping 0.7),
  capped at the tilt acceleration limit so that the turn about Q below is computed for the
  acceleration actually applied (and, likewise, so that the rate stays within the rate limit at
  the step's end: brake-in-turn 0.037 -> 0.023). It is not the planar FMPA's search over L
  (whose other terms, normal force, tipping, limits, are left to the limiter here).
- Turning about Q: the tray origin adds r (e_z - n) with n = R_2 e_z the tray normal (planar:
  y2 = r sin theta2, z2 = r (1 - cos theta2)), r = dz by default, so the tilt does not push the
  object sideways.
- Translation: a spherical pendulum of length l hangs from a pivot l above Q, driven by the
  pivot's specific force (20 Hz low-pass) and the vehicle's rotation (Euler, Coriolis and
  centripetal terms); its bob's displacement from rest, l (d - d_rest), is the tray's (x2, y2,
  z2), tracked by a PD law with the bob's acceleration fed forward (planar: the Pendulum
  Algorithm).
- Residual translation: the tangential specific force at Q that the current tilt leaves
  (f_Q - (f_Q . n) n) is cancelled by translation, with a return to centre at
  ``residual_return_hz`` (0.5 Hz): the tilt takes the sustained part, the translation what the
  tilt cannot follow fast enough. Measured (ideal, mu_peak, without -> with): turn 0.0119 ->
  0.0084, lane-change 0.0199 -> 0.0124, side-sill 0.236 -> 0.143 (unactuated 0.165),
  brake-in-turn 0.028 -> 0.037, horizontal 0.0106 -> 0.0069; a 0.2 Hz return runs the sill into
  the stroke (0.77).
- Counter-rotation (``rotation_cancel_hz``, 2.5 Hz; None: off): the vehicle's pitch and roll
  phi1, integrated from its body rates, split into a critically damped low-pass l and the rest
  c = l - phi1. The tray turns by c (its acceleration c'' = l'' - alpha1 fed forward, no lag),
  its origin moves by c x (0, 0, h0 + dz) so that Q stays where it was, and the FMPA above works
  on the vehicle with c taken out (rates less -c', specific force turned back by c). Floor bumps
  (pitch and roll at a few Hz) are cancelled kinematically, where tilting into their lever-arm
  accelerations saturated the tilt. Measured (ideal, mu_peak, without -> with): side-sill 0.143
  -> 0.0178 (unactuated 0.165), wave 0.0091 -> 0.0083; level driving gives the same bits (c = 0).
  Below 2 Hz the channel takes the wave's 0.5 Hz pitch too and its lever arm runs the
  translation into the stroke (1.5 Hz: 0.59).
- The target's rate. With the input's force rate (``VehicleInput3D.f_vehicle_rate``, the
  firmware's Kalman filter has it; alpha1' optional) the target's rate is computed: f_Q' from
  f', alpha', the pendulum's jerk (its drive's rate through the same low-pass) and the
  counter-rotation's own rates, through :func:`.base.tilt_towards_rate`, then the
  ``target_rate_hz`` low-pass. Without it (the ideal runner) the target is differenced step to
  step. Differencing turned the estimate's noise (f_Q = f + the bob's acceleration keeps f's
  part above the 20 Hz drive low-pass) into ~0.2 rad/s of target rate at standstill and ~3 rad/s^2
  of tilt-acceleration jitter (x35 through the look-ahead's rate gain); computed, ~1 rad/s^2
  (HIL turn, seed 100). HIL mu_peak, seed 100, differenced -> computed: lane-change 0.160 ->
  0.085, slalom 0.093 -> 0.033, turn:101 0.054 -> 0.024, turn 0.055 -> 0.056, brake-in-turn
  0.103 -> 0.147 (the tray overshoots the reference downstream, docs/HIL3D.md).
- Do no harm (the quiet gate, ``quiet_gate_hz`` > 0; the planar 3DOF-FMPA's, see
  :mod:`firmware_py.planners.fmpa3`): a :class:`~firmware_py.filters.SpectralGate` on f_z and on
  the rotation's push at Q, (h0 + dz) alpha1 about x and y, above 4 Hz blends the whole input
  (f, omega1, alpha1) to its ``quiet_band_hz`` low band and scales its rates by the same weight.
  A sill's roll and pitch accelerations close it within a few steps; smooth driving never opens
  it (turn, lane change, slalom, brake-in-turn: the same bits). With loop latency no causal
  planner gets the sill's counter-rotation right (it chased the sill at 2x the flat tray in the
  HIL: side-sill 0.328, unactuated 0.165); with the gate the tray stays flat: side-sill 0.166,
  sill-left:101 0.152 (0.150), sill-right:101 0.151 (0.150), HIL seed 100. A 1 Hz band (the
  planar value) still tilted the tray late, after the bump (1.2x); 0.1 Hz: 1.0x. In ideal
  simulation the gate gives up what a perfect platform could do (side-sill 0.0178 -> 0.166;
  ``quiet_gate_hz = 0`` for the physics).
- The tray's yaw is held at 0.

The cone, the box and the legs are the limiter's (:mod:`firmware_py.platform3d`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..filters import QuietInput, check_quiet_gate, lowpass2
from ..model3d import Motion6, Object3DParams
from ..planners.pendulum import PendulumParams
from ..platform3d import Platform3DLimits
from .base import Planner3D, VehicleInput3D, tilt_towards, tilt_towards_rate

__all__ = ["Fmpa3DParams", "SphericalPendulum", "Fmpa3DPlanner", "normal_terms"]


@dataclass(frozen=True)
class Fmpa3DParams:
    """Attributes: horizon_points_s (the FMPA's look-ahead points [s]), target_rate_hz (low-pass of
    the target tilt's rate estimate [Hz]), rotate_about_m (the tray's turning point above its
    surface [m]; None: the object's centre of mass, dz), yaw_hold_hz (PD that holds rz2 = 0),
    residual_return_hz (the residual translation's return to centre [Hz]; None: no residual
    channel), rotation_cancel_hz (the counter-rotation's crossover [Hz]; None: off), target_lp_hz
    (a low-pass on the target's input [Hz]; None: the input itself; set, the target is
    differenced), the quiet gate (module docstring): quiet_gate_hz its corner [Hz] (0: off),
    quiet_gate_m_s2 the rms [m/s^2] where it starts to close and where it is shut, quiet_band_hz
    the low band kept when shut [Hz], quiet_attack_s / quiet_release_s [s],
    pendulum (length, damping, drive low-pass, tracking: ``[planner.fmpa3d.pendulum]``)."""

    horizon_points_s: tuple[float, ...] = (0.03, 0.06)
    target_lp_hz: float | None = None
    target_rate_hz: float = 20.0
    rotate_about_m: float | None = None
    yaw_hold_hz: float = 2.0
    residual_return_hz: float | None = 0.5
    rotation_cancel_hz: float | None = 2.5
    quiet_gate_hz: float = 4.0
    quiet_gate_m_s2: tuple[float, float] = (0.15, 0.3)
    quiet_band_hz: float = 0.1
    quiet_attack_s: float = 0.05
    quiet_release_s: float = 1.0
    pendulum: PendulumParams = field(default_factory=PendulumParams)

    def __post_init__(self) -> None:
        if not self.horizon_points_s or not all(math.isfinite(h) and h > 0 for h in self.horizon_points_s):
            raise ValueError(f"planner.fmpa3d.horizon_points_s must be positive numbers, got {self.horizon_points_s!r}")
        for name in ("target_rate_hz", "yaw_hold_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"planner.fmpa3d.{name} must be a positive number, got {value!r}")
        if self.residual_return_hz is not None and not (math.isfinite(self.residual_return_hz) and self.residual_return_hz > 0):
            raise ValueError(f"planner.fmpa3d.residual_return_hz must be a positive number, got {self.residual_return_hz!r}")
        if self.rotation_cancel_hz is not None and not (math.isfinite(self.rotation_cancel_hz)
                                                         and self.rotation_cancel_hz > 0):
            raise ValueError(f"planner.fmpa3d.rotation_cancel_hz must be a positive number, got {self.rotation_cancel_hz!r}")
        if self.target_lp_hz is not None and not (math.isfinite(self.target_lp_hz) and self.target_lp_hz > 0):
            raise ValueError(f"planner.fmpa3d.target_lp_hz must be a positive number, got {self.target_lp_hz!r}")
        if self.rotate_about_m is not None and not (math.isfinite(self.rotate_about_m) and self.rotate_about_m >= 0):
            raise ValueError(f"planner.fmpa3d.rotate_about_m must be >= 0, got {self.rotate_about_m!r}")
        check_quiet_gate("planner.fmpa3d", self.quiet_gate_hz, self.quiet_gate_m_s2, self.quiet_band_hz,
                         self.quiet_attack_s, self.quiet_release_s)


class SphericalPendulum:
    """A rod of length l from a pivot fixed in the vehicle, its direction d (unit, vehicle axes;
    at rest d = -f / |f|). Per unit mass, in the vehicle's rotating axes:

        l d'' = F - (F . d) d - l |d'|^2 d - 2 zeta w_p l d',  w_p = sqrt(g / l),
        F = -f_pivot - alpha x b - 2 omega x b' - omega x (omega x b),  b = l d.

    Plain floats (the control loop's form): ``d``, ``d_d``, ``d_dd`` are 3-tuples.
    """

    def __init__(self, params: PendulumParams, g: float):
        self.p = params
        self.omega_p = math.sqrt(g / params.length_m)
        self.reset()

    def reset(self, f_pivot=None) -> None:
        if f_pivot is None:
            self.d = (0.0, 0.0, -1.0)
        else:
            fx, fy, fz = (float(v) for v in f_pivot)
            norm = math.sqrt(fx * fx + fy * fy + fz * fz)
            self.d = (-fx / norm, -fy / norm, -fz / norm)
        self.d_d = (0.0, 0.0, 0.0)
        self.d_dd = (0.0, 0.0, 0.0)
        self.d_ddd = (0.0, 0.0, 0.0)

    def step(self, f_pivot, omega, alpha, dt: float, f_pivot_rate=None, alpha_rate=(0.0, 0.0, 0.0)) -> None:
        """Advance by dt [s] under the pivot's specific force and the vehicle's body rates
        (vehicle axes, 3 numbers each). With ``f_pivot_rate`` (d/dt f_pivot [m/s^3]) also the
        rod's jerk d''' at the step's start (``d_ddd``, with alpha' = ``alpha_rate``; the rates
        of the Coriolis and centripetal terms are left out: second order in the vehicle's
        rates); without it ``d_ddd`` is 0."""
        l = self.p.length_m
        fx, fy, fz = f_pivot
        wx, wy, wz = omega
        ax, ay, az = alpha
        dx, dy, dz = self.d
        ex, ey, ez = self.d_d
        bx, by, bz = l * dx, l * dy, l * dz
        vx, vy, vz = l * ex, l * ey, l * ez
        # omega x b, then omega x (omega x b)
        cx, cy, cz = wy * bz - wz * by, wz * bx - wx * bz, wx * by - wy * bx
        gx = -fx - (ay * bz - az * by) - 2.0 * (wy * vz - wz * vy) - (wy * cz - wz * cy)
        gy = -fy - (az * bx - ax * bz) - 2.0 * (wz * vx - wx * vz) - (wz * cx - wx * cz)
        gz = -fz - (ax * by - ay * bx) - 2.0 * (wx * vy - wy * vx) - (wx * cy - wy * cx)
        along = gx * dx + gy * dy + gz * dz
        speed_sq = ex * ex + ey * ey + ez * ez
        damp = 2.0 * self.p.damping * self.omega_p
        ddx = (gx - along * dx) / l - speed_sq * dx - damp * ex
        ddy = (gy - along * dy) / l - speed_sq * dy - damp * ey
        ddz = (gz - along * dz) / l - speed_sq * dz - damp * ez
        self.d_dd = (ddx, ddy, ddz)
        if f_pivot_rate is not None:
            # G' = -f_pivot' - alpha' x b - alpha x b';
            # l d''' = G' - (G'.d) d - (G.d') d - (G.d) d' - 2 zeta w_p l d''
            rx, ry, rz = f_pivot_rate
            jx, jy, jz = alpha_rate
            hx = -rx - (jy * bz - jz * by) - (ay * vz - az * vy)
            hy = -ry - (jz * bx - jx * bz) - (az * vx - ax * vz)
            hz = -rz - (jx * by - jy * bx) - (ax * vy - ay * vx)
            # ... - 2 (d'.d'') d - |d'|^2 d'
            h_along = hx * dx + hy * dy + hz * dz
            g_dd = gx * ex + gy * ey + gz * ez
            c = (h_along + g_dd) / l + 2.0 * (ex * ddx + ey * ddy + ez * ddz)
            k = along / l + speed_sq
            self.d_ddd = (hx / l - c * dx - k * ex - damp * ddx, hy / l - c * dy - k * ey - damp * ddy,
                          hz / l - c * dz - k * ez - damp * ddz)
        else:
            self.d_ddd = (0.0, 0.0, 0.0)
        # semi-implicit Euler, then back onto the sphere
        ex, ey, ez = ex + ddx * dt, ey + ddy * dt, ez + ddz * dt
        dx, dy, dz = dx + ex * dt, dy + ey * dt, dz + ez * dt
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        dx, dy, dz = dx / norm, dy / norm, dz / norm
        radial = ex * dx + ey * dy + ez * dz
        self.d = (dx, dy, dz)
        self.d_d = (ex - radial * dx, ey - radial * dy, ez - radial * dz)

    def bob_floats(self):
        """The bob's displacement from rest l (d - (0, 0, -1)), its velocity and acceleration [m,
        m/s, m/s^2], vehicle axes, as three 3-tuples."""
        l = self.p.length_m
        d, e, a = self.d, self.d_d, self.d_dd
        return ((l * d[0], l * d[1], l * (d[2] + 1.0)), (l * e[0], l * e[1], l * e[2]),
                (l * a[0], l * a[1], l * a[2]))

    def bob_jerk_floats(self):
        """The bob's jerk l d''' [m/s^3], vehicle axes, a 3-tuple (see :meth:`step`)."""
        l = self.p.length_m
        j = self.d_ddd
        return (l * j[0], l * j[1], l * j[2])

    def bob(self):
        """:meth:`bob_floats` as three arrays (3,)."""
        return tuple(np.array(v) for v in self.bob_floats())


def normal_terms(rx: float, ry: float, rxd: float, ryd: float, rxdd: float, rydd: float):
    """The tray normal n = R_2 e_z of the tilt (rx, ry) with yaw 0, and its first two time
    derivatives, vehicle axes, three 3-tuples (plain floats; R_2 = Ry Rx, n' = R_2 (w2 x e_z),
    n'' = R_2 (a2 x e_z + w2 x (w2 x e_z)) with w2, a2 the body rates of
    :func:`firmware_py.model3d.euler_body_rates`)."""
    sa, ca, sb, cb = math.sin(rx), math.cos(rx), math.sin(ry), math.cos(ry)
    # body rates for yaw 0: u = rx', v = ry' cos rx, w = -ry' sin rx
    u, v, w = rxd, ryd * ca, -ryd * sa
    du = rxdd
    dv = rydd * ca - ryd * sa * rxd
    # R_2 = Ry(ry) Rx(rx): columns (cb, 0, -sb), (sb sa, ca, cb sa), (sb ca, -sa, cb ca)
    n = (sb * ca, -sa, cb * ca)
    # w2 x e_z = (v, -u, 0)
    n_d = (cb * v - sb * sa * u, -ca * u, -sb * v - cb * sa * u)
    # a2 x e_z + w2 x (w2 x e_z) = (dv + u w, v w - du, -(u^2 + v^2))
    gx, gy, gz = dv + u * w, v * w - du, -(u * u + v * v)
    n_dd = (cb * gx + sb * sa * gy + sb * ca * gz, ca * gy - sa * gz, -sb * gx + cb * sa * gy + cb * ca * gz)
    return n, n_d, n_dd


class Fmpa3DPlanner(Planner3D):
    """See the module docstring."""

    name = "fmpa3d"

    def __init__(self, params: Fmpa3DParams = Fmpa3DParams(), model: Object3DParams = Object3DParams(),
                 limits: Platform3DLimits = Platform3DLimits()):
        self.params = params
        self.model = model
        self.limits = limits
        self.r = model.dz if params.rotate_about_m is None else params.rotate_about_m
        h = np.asarray(params.horizon_points_s, dtype=float)
        self._w0 = float(np.sum(h**2 / 2.0))
        self._w1 = float(np.sum(h**3 / 2.0))
        self._den = float(np.sum(h**4 / 4.0))
        self._pivot_z = model.h0 + model.dz + params.pendulum.length_m
        self._q_rest_z = model.h0 + model.dz

    def reset(self, dt_s: float) -> None:
        super().reset(dt_s)
        fs = 1.0 / dt_s
        p = self.params
        self.drive = [lowpass2(min(p.pendulum.drive_hz, 0.45 * fs), fs) for _ in range(3)]
        self.drive_rate = [lowpass2(min(p.pendulum.drive_hz, 0.45 * fs), fs) for _ in range(3)]
        self.rate_filter = [lowpass2(min(p.target_rate_hz, 0.45 * fs), fs) for _ in range(2)]
        self.target_filter = (None if p.target_lp_hz is None
                              else [lowpass2(min(p.target_lp_hz, 0.45 * fs), fs) for _ in range(3)])
        self.pendulum = SphericalPendulum(p.pendulum, self.model.g)
        self.target_prev = None
        self.residual = ([0.0] * 3, [0.0] * 3)  # the residual channel's reference position and rate
        self.cancel = [0.0] * 4  # the counter-rotation c (about x, y) and its rate c'
        self._phi = [0.0] * 4  # the vehicle's pitch and roll from its rates, and l' (the low-pass's rate)
        self.quiet = QuietInput.from_params(p, fs, 9, 3)   # on (f, omega1, alpha1); None: off
        self._first = True

    def step(self, u: VehicleInput3D, state: Motion6) -> np.ndarray:
        """One step in plain floats (the control loop's budget, benchmarks/bench_loop3d.py)."""
        dt, p = self.dt_s, self.params
        fx, fy, fz = (float(v) for v in u.f_vehicle)
        wx, wy, wz = (float(v) for v in u.omega1_rad_s)
        ax, ay, az = (float(v) for v in u.alpha1_rad_s2)
        rates = u.f_vehicle_rate is not None  # the target's rate from the input's rates, else by differences
        if rates:
            fdx, fdy, fdz = (float(v) for v in u.f_vehicle_rate)
            jx, jy, jz = (0.0, 0.0, 0.0) if u.alpha1_rate_rad_s3 is None else (
                float(v) for v in u.alpha1_rate_rad_s3)
        if self.quiet is not None:
            # do no harm (the planar 3DOF-FMPA's quiet gate, module docstring): a sustained band
            # above quiet_gate_hz in f_z and in the rotation's push at Q blends the input to its
            # low band and scales its rates
            lever = self._q_rest_z
            w, x9 = self.quiet.step((fx, fy, fz, wx, wy, wz, ax, ay, az), fz, lever * ax, lever * ay)
            if w < 1.0:
                fx, fy, fz, wx, wy, wz, ax, ay, az = x9
                if rates:
                    fdx, fdy, fdz, jx, jy, jz = w * fdx, w * fdy, w * fdz, w * jx, w * jy, w * jz
        q, qd = state.q.tolist(), state.qd.tolist()
        cx_, cy_, cxd, cyd = self.cancel
        cxdd = cydd = 0.0
        if p.rotation_cancel_hz is not None:
            # the counter-rotation c = l - phi (module docstring): phi the vehicle's pitch and roll
            # from its body rates, l their critically damped low-pass; the FMPA below sees the
            # vehicle with c taken out: its rates and accelerations less -c', -c'', its specific
            # force turned back by c (f + phi_c x f, phi_c = -c)
            w_c = 2.0 * math.pi * p.rotation_cancel_hz
            phx, phy, lxd, lyd = self._phi
            lxdd = w_c * w_c * (phx - (cx_ + phx)) - 2.0 * w_c * lxd
            lydd = w_c * w_c * (phy - (cy_ + phy)) - 2.0 * w_c * lyd
            cxdd, cydd = lxdd - ax, lydd - ay
            self._phi = [phx + wx * dt + 0.5 * ax * dt * dt, phy + wy * dt + 0.5 * ay * dt * dt,
                         lxd + lxdd * dt, lyd + lydd * dt]
            if rates:
                # f_c = f - c x f: f_c' = f' - c' x f - c x f'; alpha_c' = l''' (x, y: the
                # low-pass's jerk, alpha1' cancels), alpha1' (z)
                fdx, fdy, fdz = (fdx - cyd * fz - cy_ * fdz, fdy + cxd * fz + cx_ * fdz,
                                 fdz + cyd * fx - cxd * fy + cy_ * fdx - cx_ * fdy)
                jx = -w_c * w_c * cxd - 2.0 * w_c * lxdd
                jy = -w_c * w_c * cyd - 2.0 * w_c * lydd
            fx, fy, fz = fx - cy_ * fz, fy + cx_ * fz, fz + cy_ * fx - cx_ * fy
            wx, wy, ax, ay = wx + cxd, wy + cyd, ax + cxdd, ay + cydd
        # the pendulum: driven by the pivot's specific force (low-passed), the vehicle's rotation;
        # pivot at (0, 0, pz): alpha x P + omega x (omega x P)
        pz = self._pivot_z
        f_pivot = (fx + ay * pz + wx * wz * pz, fy - ax * pz + wy * wz * pz, fz - (wx * wx + wy * wy) * pz)
        if self._first:
            for filt, x0 in zip(self.drive, f_pivot):
                filt.reset(x0)
            self.pendulum.reset(f_pivot)
        d0, d1, d2 = self.drive
        if rates:
            # f_pivot' (alpha' x P + alpha x (omega x P) + omega x (alpha x P)), low-passed as f_pivot
            fpd = (fdx + (jy + ax * wz + wx * az) * pz, fdy + (-jx + ay * wz + wy * az) * pz,
                   fdz - 2.0 * (wx * ax + wy * ay) * pz)
            if self._first:
                for filt, x0 in zip(self.drive_rate, fpd):
                    filt.reset(x0)
            e0, e1, e2 = self.drive_rate
            self.pendulum.step((d0(f_pivot[0]), d1(f_pivot[1]), d2(f_pivot[2])), (wx, wy, wz), (ax, ay, az), dt,
                               (e0(fpd[0]), e1(fpd[1]), e2(fpd[2])), (jx, jy, jz))
        else:
            self.pendulum.step((d0(f_pivot[0]), d1(f_pivot[1]), d2(f_pivot[2])), (wx, wy, wz), (ax, ay, az), dt)
        bob, bob_d, bob_dd = self.pendulum.bob_floats()
        # the target: the tray normal along the specific force at Q (Q moves with the bob)
        sx, sy, sz = bob[0], bob[1], self._q_rest_z + bob[2]
        cx, cy, cz = wy * sz - wz * sy, wz * sx - wx * sz, wx * sy - wy * sx
        f_q = (fx + (ay * sz - az * sy) + (wy * cz - wz * cy) + 2.0 * (wy * bob_d[2] - wz * bob_d[1]) + bob_dd[0],
               fy + (az * sx - ax * sz) + (wz * cx - wx * cz) + 2.0 * (wz * bob_d[0] - wx * bob_d[2]) + bob_dd[1],
               fz + (ax * sy - ay * sx) + (wx * cy - wy * cx) + 2.0 * (wx * bob_d[1] - wy * bob_d[0]) + bob_dd[2])
        if self.target_filter is not None:
            if self._first:
                for filt, x0 in zip(self.target_filter, f_q):
                    filt.reset(x0)
            f_q = tuple(filt(v) for filt, v in zip(self.target_filter, f_q))
        r0, r1 = self.rate_filter
        if rates and self.target_filter is None:
            # f_Q' = f' + alpha' x s + 3 alpha x s' + alpha x (omega x s) + omega x (alpha x s)
            #        + omega x (omega x s') + 2 omega x s'' + s'''
            jb = self.pendulum.bob_jerk_floats()
            vx, vy, vz = bob_d
            kx, ky, kz = wy * vz - wz * vy, wz * vx - wx * vz, wx * vy - wy * vx     # omega x s'
            ex, ey, ez = ay * sz - az * sy, az * sx - ax * sz, ax * sy - ay * sx     # alpha x s
            fqd = (fdx + (jy * sz - jz * sy) + 3.0 * (ay * vz - az * vy) + (ay * cz - az * cy)
                   + (wy * ez - wz * ey) + (wy * kz - wz * ky) + 2.0 * (wy * bob_dd[2] - wz * bob_dd[1]) + jb[0],
                   fdy + (jz * sx - jx * sz) + 3.0 * (az * vx - ax * vz) + (az * cx - ax * cz)
                   + (wz * ex - wx * ez) + (wz * kx - wx * kz) + 2.0 * (wz * bob_dd[0] - wx * bob_dd[2]) + jb[1],
                   fdz + (jx * sy - jy * sx) + 3.0 * (ax * vy - ay * vx) + (ax * cy - ay * cx)
                   + (wx * ey - wy * ex) + (wx * ky - wy * kx) + 2.0 * (wx * bob_dd[1] - wy * bob_dd[0]) + jb[2])
            tx, ty, txd, tyd = tilt_towards_rate(f_q[0], f_q[1], f_q[2], fqd[0], fqd[1], fqd[2],
                                                 self.limits.tilt_max_rad)
            if self._first:
                r0.reset(txd)
                r1.reset(tyd)
                self._first = False
            txd, tyd = r0(txd), r1(tyd)
        else:
            tx, ty = tilt_towards(f_q[0], f_q[1], f_q[2], self.limits.tilt_max_rad)
            if self._first:
                self.target_prev = (tx, ty)
                r0.reset(0.0)
                r1.reset(0.0)
                self._first = False
            txd, tyd = r0((tx - self.target_prev[0]) / dt), r1((ty - self.target_prev[1]) / dt)
        self.target_prev = (tx, ty)
        self.target_rate = (txd, tyd)
        # the FMPA's look-ahead choice, in closed form (module docstring), on the tilt less the
        # counter-rotation; the counter-rotation's acceleration added
        w0, w1, den = self._w0, self._w1, self._den
        fq3, fq4, fqd3, fqd4 = q[3] - cx_, q[4] - cy_, qd[3] - cxd, qd[4] - cyd
        a_x = (w0 * (tx - fq3) + w1 * (txd - fqd3)) / den + cxdd
        a_y = (w0 * (ty - fq4) + w1 * (tyd - fqd4)) / den + cydd
        # within the tilt's acceleration limit and, at the step's end, its rate limit (the
        # limiter's rate guard), so that the turn about Q below is the one applied
        norm = math.hypot(a_x, a_y)
        a_lim = self.limits.tilt_acc_max_rad_s2
        if norm > a_lim:
            a_x, a_y = a_x * (a_lim / norm), a_y * (a_lim / norm)
        w_max = self.limits.tilt_rate_max_rad_s
        v0, v1 = qd[3] + a_x * dt, qd[4] + a_y * dt
        speed = math.hypot(v0, v1)
        if speed > w_max:
            a_x, a_y = (v0 * (w_max / speed) - qd[3]) / dt, (v1 * (w_max / speed) - qd[4]) / dt
        # turning about Q: the origin follows r (e_z - n) and its derivatives
        n, n_d, n_dd = normal_terms(q[3], q[4], qd[3], qd[4], a_x, a_y)
        r = self.r
        ref = [bob[0] - r * n[0], bob[1] - r * n[1], bob[2] + r * (1.0 - n[2])]
        ref_d = [bob_d[i] - r * n_d[i] for i in range(3)]
        ref_dd = [bob_dd[i] - r * n_dd[i] for i in range(3)]
        n_res = n
        if p.rotation_cancel_hz is not None:
            # Q stays where the vehicle's rotation less c would leave it: o = c x (0, 0, h0 + dz)
            sq = self._q_rest_z
            ref[0] += sq * cy_
            ref[1] -= sq * cx_
            ref_d[0] += sq * cyd
            ref_d[1] -= sq * cxd
            ref_dd[0] += sq * cydd
            ref_dd[1] -= sq * cxdd
            half = 0.5 * dt * dt
            self.cancel = [cx_ + cxd * dt + half * cxdd, cy_ + cyd * dt + half * cydd, cxd + cxdd * dt,
                           cyd + cydd * dt]
            n_res = normal_terms(q[3] - cx_, q[4] - cy_, 0.0, 0.0, 0.0, 0.0)[0]  # the FMPA's own tilt
        if p.residual_return_hz is not None:
            # translation takes what the tilt does not: the tangential specific force at Q left by
            # the current tilt, cancelled, with a return to centre
            n = n_res
            along = f_q[0] * n[0] + f_q[1] * n[1] + f_q[2] * n[2]
            w_c = 2.0 * math.pi * p.residual_return_hz
            pos, vel = self.residual
            half = 0.5 * dt * dt
            for i in range(3):
                a_res = -(f_q[i] - along * n[i]) - w_c * w_c * pos[i] - 2.0 * w_c * vel[i]
                ref[i] += pos[i]
                ref_d[i] += vel[i]
                ref_dd[i] += a_res
                pos[i] += vel[i] * dt + half * a_res
                vel[i] += a_res * dt
        w_t = 2.0 * math.pi * p.pendulum.tracking_hz
        k_p, k_d = w_t * w_t, 2.0 * w_t
        w_y = 2.0 * math.pi * p.yaw_hold_hz
        return np.array([ref_dd[0] + k_p * (ref[0] - q[0]) + k_d * (ref_d[0] - qd[0]),
                         ref_dd[1] + k_p * (ref[1] - q[1]) + k_d * (ref_d[1] - qd[1]),
                         ref_dd[2] + k_p * (ref[2] - q[2]) + k_d * (ref_d[2] - qd[2]),
                         a_x, a_y, -w_y * w_y * q[5] - 2.0 * w_y * qd[5]])

    def diagnostics(self) -> dict:
        return {"quiet_gate_open_min": 1.0 if self.quiet is None else self.quiet.open_min}
