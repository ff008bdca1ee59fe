"""The constrained receding-horizon planner (MPC) in 6-DOF: the planar MPC
(:class:`firmware_py.planners.mpc.MpcPlanner`, one warm-started OSQP problem per control step)
over five of the tray's coordinates, x2, y2, z2, rx2, ry2; the yaw rz2 is held at 0 by a PD law
outside the QP (no planner needs yaw, DESIGN.md section 10).

The formulation is the planar one with more blocks (docs/PLANNERS.md, "mpc3d"):

- variables: per axis the blocked reference accelerations (the same :class:`BlockedModel`, the
  same block lengths), plus one slack on the object's limits;
- prediction: the vehicle's low band (specific force f, body rates omega1 and alpha1, all three
  axes) extrapolated over the horizon with a decaying rate, as the planar MPC does on f_y, f_z,
  omega_x, alpha_x; the drives' lag and delay are in the per-axis model when configured;
- the object's outputs at the force knots (f_tx, f_ty, f_n, m_x, m_y: the vehicle form of
  :mod:`firmware_py.model3d`, :func:`~firmware_py.model3d.contact_outputs3_fn`) linearised about
  the previous plan by differences over the knots in one vectorised call (exact where the
  outputs are linear or quadratic, :func:`contact_linear3`); a refresh of that linearisation is
  spread over two steps (``MpcPlanner.SPREAD_REFRESH``: linearise, then refactorise);
- cost: (f_tx^2 + f_ty^2) / g^2 integrated, jerk, return to centre (the tilt pair to
  :func:`.base.tilt_towards` of the low-passed force), rates, terminal rate, slack;
- hard rows: acceleration box, the stroke box, the tilt cone as the octagon circumscribing it
  (|rx|, |ry| <= tilt_max and |rx +- ry| <= sqrt(2) tilt_max: the QP never forbids a tilt the
  limiter admits, so a state inside the cone is always feasible; the limiter downstream clips
  the exact cone, at most 8 % smaller on the octagon's corners), the same octagons for the tilt
  rate's and the tilt acceleration's norm limits (the latter at the box's 0.9 share: inside the
  limiter's norm), the translation rates per axis, every leg's length and rate through the
  6-DOF Jacobian (rz column dropped);
- soft rows (one slack): the friction cone as a polygon of ``friction_faces`` faces inscribed in
  |f_t| <= friction_share mu_s f_n, f_n >= f_n_min, and the four tipping edges of the
  rectangular base (f_n / 2 -+ m_x / b_y, f_n / 2 -+ m_y / b_x >= n_min_min).

On planar input (f_x = 0, no roll or yaw) the x2 and ry2 plans are 0 and the rest is the planar
MPC's problem with the cone's polygon for its two friction rows (tests/test_mpc3d.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from ..filters import QuietInput, check_quiet_gate, lowpass1, lowpass2
from ..model3d import Motion6, Object3DParams, contact_outputs3_fn, contact_outputs3_scalar_fn
from ..planners.mpc import MpcParams, MpcPlanner
from ..platform import PlatformLimiter
from ..platform3d import Platform3DLimits
from .base import Planner3D, VehicleInput3D, tilt_towards

__all__ = ["AXES3D", "Mpc3DParams", "Mpc3DPlanner", "contact_linear3"]

#: the tray coordinates the 6-DOF QP moves (rz2 is held outside it)
AXES3D = ("x2", "y2", "z2", "rx2", "ry2")
#: their columns in the 6-DOF coordinates (x, y, z, rx, ry, rz)
_COLS = np.arange(5)


@dataclass(frozen=True)
class Mpc3DParams(MpcParams):
    """The ``[planner.mpc3d]`` section: :class:`~firmware_py.planners.mpc.MpcParams`' keys with
    the per-axis tuples over (x2, y2, z2, rx2, ry2) (``pitch_lowpass_hz`` applies to all three
    body rates), plus:

    Attributes:
        friction_faces: faces of the polygon standing for the friction cone (>= 4, even).
        yaw_hold_hz: the PD law holding rz2 at 0 [Hz].
        quiet_gate_hz, quiet_gate_m_s2, quiet_band_hz, quiet_attack_s, quiet_release_s: the
            do-no-harm gate of :class:`~.fmpa3d.Fmpa3DParams` (the same keys and defaults; 0 Hz:
            off): a sustained band above quiet_gate_hz in f_z and in the rotation's push at the
            object, (h0 + dz) alpha1 about x and y, blends the whole input to its quiet_band_hz
            low band before the prediction sees it.
    """

    weight_jerk: tuple[float, float, float, float, float] = (1e-7, 1e-7, 1e-7, 1e-8, 1e-8)
    weight_acceleration: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    weight_position: tuple[float, float, float, float, float] = (0.05, 0.05, 0.05, 0.5, 0.5)
    weight_rate: tuple[float, float, float, float, float] = (3.0, 3.0, 3.0, 3.0, 3.0)
    weight_terminal_rate: tuple[float, float, float, float, float] = (0.1, 0.1, 0.1, 0.1, 0.1)
    block_steps: tuple[int, ...] = (1, 3, 6, 12, 24, 54)
    leg_knots: int = 2
    eps: float = 1e-3
    friction_faces: int = 6
    yaw_hold_hz: float = 2.0
    quiet_gate_hz: float = 4.0
    quiet_gate_m_s2: tuple[float, float] = (0.15, 0.3)
    quiet_band_hz: float = 0.1
    quiet_attack_s: float = 0.05
    quiet_release_s: float = 1.0

    SECTION: ClassVar[str] = "planner.mpc3d"
    N_AXES: ClassVar[int] = len(AXES3D)

    def __post_init__(self) -> None:
        super().__post_init__()
        f = self.friction_faces
        if isinstance(f, bool) or not isinstance(f, int) or f < 4 or f % 2:
            raise ValueError(f"{self.SECTION}.friction_faces must be an even integer >= 4, got {f!r}")
        if not (isinstance(self.yaw_hold_hz, (int, float)) and math.isfinite(self.yaw_hold_hz) and self.yaw_hold_hz > 0):
            raise ValueError(f"{self.SECTION}.yaw_hold_hz must be a positive number, got {self.yaw_hold_hz!r}")
        check_quiet_gate(self.SECTION, self.quiet_gate_hz, self.quiet_gate_m_s2, self.quiet_band_hz,
                         self.quiet_attack_s, self.quiet_release_s)


def _jacobian_columns(step: float):
    """The perturbations of :func:`contact_linear3`'s Jacobian: offsets (3, 6, n) of (q, qd,
    qdd) per coordinate for n evaluations (column 0 unperturbed), and per (derivative, axis)
    of :data:`AXES3D` (15, derivative-major) the columns (plus, minus) and 1 / their distance.

    The outputs are linear in every axis's qdd, in the translations' q and qd, and quadratic in
    the tilt rates (the vehicle form is a polynomial of degree 2 in the rates, of degree 1 in the
    accelerations, and the translations only shift the base point): a forward difference of the
    linear ones and a central one of the quadratic ones are exact for any step, so they take the
    step :data:`_EXACT_STEP` (1: no cancellation); only the tilt angles (sin, cos) need the
    small central ``step``. 20 evaluations instead of central differences' 31."""
    plans = []                                   # (derivative, axis, central, step)
    for v in range(3):
        for ax in range(5):
            if ax < 3 or v == 2:
                plans.append((v, ax, False, _EXACT_STEP))
            else:
                plans.append((v, ax, True, _EXACT_STEP if v == 1 else step))
    n = 1 + sum(2 if central else 1 for _, _, central, _ in plans)
    offsets = np.zeros((3, 6, n))
    plus, minus, inv = np.zeros(15, int), np.zeros(15, int), np.zeros(15)
    j = 1
    for i, (v, ax, central, h) in enumerate(plans):
        offsets[v, ax, j] = h
        plus[i] = j
        if central:
            offsets[v, ax, j + 1] = -h
            minus[i], inv[i] = j + 1, 0.5 / h
            j += 2
        else:
            minus[i], inv[i] = 0, 1.0 / h
            j += 1
    return offsets, plus, minus, inv


#: the step of the differences that are exact (linear and quadratic dependences)
_EXACT_STEP = 1.0
_COLUMNS: dict = {}


def contact_linear3(p: Object3DParams, veh: np.ndarray, q, qd, qdd, yaw_rad: float = 0.0,
                    jacobian: bool = True, step: float = 1e-5):
    """The object's outputs (f_tx, f_ty, f_n, m_x, m_y) at knots and their Jacobian with respect
    to the tray's (q, qd, qdd) on :data:`AXES3D`.

    ``veh`` (9, k): the vehicle's specific force at the base centre, omega1, alpha1 (vehicle
    axes); q, qd, qdd (k, 5) in :data:`AXES3D` order (rz2 = ``yaw_rad``, its rates 0). Returns
    (values (5, k), jac (5, k, 3, 5)) with jac[o, k, v, a] = d out_o / d (v-th derivative of
    axis a), by differences in one vectorised call (:func:`_jacobian_columns`): exact up to
    rounding but for the tilt angles' columns, central differences of ``step`` there (O(step^2));
    jac is None with ``jacobian=False``.
    """
    k = q.shape[0]
    f, w, a = veh[0:3], veh[3:6], veh[6:9]
    motion = np.zeros((3, 6, k))                        # (derivative, coordinate, knot)
    motion[0, :5], motion[1, :5], motion[2, :5] = q.T, qd.T, qdd.T
    motion[0, 5] = yaw_rad
    if not jacobian:
        # a few knots: the scalar form per knot is cheaper than the array form's call
        core = contact_outputs3_scalar_fn(p)
        vt, mt = veh.T.tolist(), motion.transpose(2, 0, 1).tolist()
        out = [core(v[0:3], v[3:6], v[6:9], m[0], m[1], m[2])[:5] for v, m in zip(vt, mt)]
        return np.array(out).T, None
    cols = _COLUMNS.get(step)
    if cols is None:
        cols = _COLUMNS[step] = _jacobian_columns(step)
    offsets, plus, minus, inv = cols
    n = offsets.shape[2]
    pert = motion[:, :, None, :] + offsets[:, :, :, None]             # (3, 6, n, k)
    fn = contact_outputs3_fn(p)
    out = np.array(fn(f[:, None, :], w[:, None, :], a[:, None, :], pert[0], pert[1], pert[2])[:5])  # (5, n, k)
    d = (out[:, plus] - out[:, minus]) * inv[None, :, None]            # (5, 15, k)
    jac = d.reshape(5, 3, 5, k).transpose(0, 3, 1, 2)                 # (5, k, 3, 5)
    return out[:, 0], np.ascontiguousarray(jac)


class Mpc3DPlanner(MpcPlanner, Planner3D):
    """The 6-DOF receding-horizon QP planner (module docstring); the QP's assembly, solve and
    fallback are :class:`MpcPlanner`'s, over :data:`AXES3D`."""

    name = "mpc3d"
    axes = AXES3D
    TILT_COLS = slice(3, 5)
    TANGENTIAL = (0, 1)
    N_OUT = 5
    REFRESH_TOL = (0.2, 0.2, 0.2, 0.05, 0.05, 0.05, 0.5, 0.5, 0.5)
    LEG_TOL = (0.002, 0.002, 0.002, 0.01, 0.01)
    LEG_COLS = slice(0, 5)
    SPREAD_REFRESH = True
    #: OSQP's Ruiz equilibration at 2 passes instead of its default 10: a matrix update redoes
    #: the scaling (a refresh's update_data_mat 117 -> 55 us), and on this problem the solves
    #: also converge in fewer iterations (ideal turn: 13.1 -> 9.7 on average, capped at max_iter
    #: 59 -> 19 of 710; 3 passes converge like 10, 0-1 passes take twice the iterations)
    OSQP_SETTINGS = {**MpcPlanner.OSQP_SETTINGS, "scaling": 2}

    def __init__(self, params: Mpc3DParams = Mpc3DParams(), model: Object3DParams = Object3DParams(),
                 limits: Platform3DLimits = Platform3DLimits(), geometry=None, leg_rate_max_m_s: float = 0.5):
        super().__init__(params, model, None, limits, geometry, leg_rate_max_m_s)
        nf = params.friction_faces
        angles = 2.0 * math.pi * np.arange(nf) / nf
        self._faces = np.stack((np.cos(angles), np.sin(angles)), axis=1)     # (nf, 2)
        self.OBJECT_ROWS = (tuple((f"fric_{i}", -1.0) for i in range(nf))
                            + (("f_n", 1.0), ("tip_x_pos", 1.0), ("tip_x_neg", 1.0),
                               ("tip_y_pos", 1.0), ("tip_y_neg", 1.0)))

    # ------------------------------------------------------------------ the hooks
    def _limit_arrays(self):
        L = self.limits
        s, t = (L.stroke_max_m, L.stroke_rate_max_m_s, L.stroke_acc_max_m_s2), \
            (L.tilt_max_rad, L.tilt_rate_max_rad_s, L.tilt_acc_max_rad_s2)
        return tuple(np.array([s[i], s[i], s[i], t[i], t[i]]) for i in range(3))

    def _tipping(self):
        return ((3, self.model.b_y), (4, self.model.b_x))

    def _axes_of(self, v) -> np.ndarray:
        return np.asarray(v, dtype=float)[_COLS]

    def _pose6(self, q0: np.ndarray) -> np.ndarray:
        return np.array([q0[0], q0[1], self.geometry.h0_m + q0[2], q0[3], q0[4], self._yaw])

    def _build_structure(self) -> None:
        """The planar layout, then the causal sparsity: a row at knot j (state, leg and object
        rows alike) cannot depend on a block after j, and those entries (exact zeros of the
        maps) are dropped from the fixed sparsity (about half the dense blocks' entries: a
        cheaper matrix update and factorisation)."""
        super()._build_structure()
        nb, nu, rows = self.nb, self.n_u, self.rows
        knot = np.full(self.n_con, -1)
        for name in ("q", "qd"):
            r = rows[name]
            knot[r] = np.tile(np.arange(nb), self.na)
        for name in ("leg", "legd"):
            knot[rows[name]] = np.tile(self.leg_idx, 6)
        for name in ("tilt_diag", "tiltd_diag", "tiltdd_diag"):
            knot[rows[name]] = np.tile(np.arange(nb), 2)
        for name, _ in self.OBJECT_ROWS:
            knot[rows[name]] = np.arange(nb)
        block = np.tile(np.arange(nb), self.na)                   # of each variable column
        future = (knot[:, None] >= 0) & (block[None, :] > knot[:, None])
        assert not np.any(self.A[:, :nu][future]), "a knot's row depends on a later block"
        self.A_mask[:, :nu] &= ~future
        self._A_mask_T = self.A_mask.T.copy()
        self._future = future
        nf = len(self._faces)
        r0, r1 = rows["fric_0"].start, rows[f"fric_{nf - 1}"].stop
        self._fric_rows = slice(r0, r1)
        self._lower_rows = slice(rows["f_n"].start, rows["tip_y_neg"].stop)
        self._obj_rows = slice(r0, rows["tip_y_neg"].stop)
        assert r1 == rows["f_n"].start and self._obj_rows.stop - r0 == (nf + 5) * nb, "object rows not contiguous"
        # the object rows over the outputs (f_tx, f_ty, f_n, m_x, m_y): the friction faces
        # n_j . f_t - m cos(pi / nf) f_n (<= 0), then f_n and the four edges (>= their minima)
        p, by, bx = self.params, self.model.b_y, self.model.b_x
        m = p.friction_share * self.model.mu_s * math.cos(math.pi / nf)
        comb = np.zeros((nf + 5, self.N_OUT))
        comb[:nf, 0], comb[:nf, 1], comb[:nf, 2] = self._faces[:, 0], self._faces[:, 1], -m
        comb[nf:, 2] = (1.0, 0.5, 0.5, 0.5, 0.5)
        comb[nf + 1:nf + 3, 3] = (-1.0 / by, 1.0 / by)
        comb[nf + 3:nf + 5, 4] = (-1.0 / bx, 1.0 / bx)
        self._obj_comb = comb
        self._obj_lower = np.array([p.f_n_min_m_s2] + [p.n_min_min_m_s2] * 4)

    def _extra_rows(self):
        """The tilt pair's diagonal faces of the octagons circumscribing the cone's norm limits:
        tilt and tilt rate at the state knots, tilt acceleration per block."""
        return tuple((name, 2 * self.nb) for name in ("tilt_diag", "tiltd_diag", "tiltdd_diag"))

    def _fill_extra_rows(self, mask, A, l, u) -> None:
        nb = self.nb
        rx, ry = slice(3 * nb, 4 * nb), slice(4 * nb, 5 * nb)
        for name, m_u in (("tilt_diag", self.Sq_u), ("tiltd_diag", self.Sqd_u), ("tiltdd_diag", np.eye(nb))):
            r = self.rows[name]
            for rows, sign in ((slice(r.start, r.start + nb), 1.0), (slice(r.start + nb, r.stop), -1.0)):
                mask[rows, rx] = True
                mask[rows, ry] = True
                A[rows, rx] = m_u
                A[rows, ry] = sign * m_u
        rq, rqd = self.rows["tilt_diag"], self.rows["tiltd_diag"]
        assert rq.stop == rqd.start
        self._diag_rows = slice(rq.start, rqd.stop)
        self._diag_lim = np.repeat([math.sqrt(2.0) * self._q_max[3], math.sqrt(2.0) * self._qd_max[3]], 2 * nb)
        self._both = np.empty(4 * nb)
        # the acceleration's octagon at the box's share of the limit (fixed bounds)
        lim = math.sqrt(2.0) * PlatformLimiter.BRAKE_SHARE * self._qdd_max[3]
        u[self.rows["tiltdd_diag"]] = lim
        l[self.rows["tiltdd_diag"]] = -lim

    def _extra_bounds(self, S_free_q: np.ndarray, S_free_qd: np.ndarray) -> None:
        # rows tilt_diag then tiltd_diag (adjacent): rx + ry, rx - ry of the free tilt, tilt rate
        nb = self.nb
        both = self._both
        np.add(S_free_q[:, 3], S_free_q[:, 4], out=both[:nb])
        np.subtract(S_free_q[:, 3], S_free_q[:, 4], out=both[nb:2 * nb])
        np.add(S_free_qd[:, 3], S_free_qd[:, 4], out=both[2 * nb:3 * nb])
        np.subtract(S_free_qd[:, 3], S_free_qd[:, 4], out=both[3 * nb:])
        r = self._diag_rows
        np.subtract(self._diag_lim, both, out=self.u[r])
        np.subtract(-self._diag_lim, both, out=self.l[r])

    def _reset_input(self) -> None:
        p, dt = self.params, self.dt_s
        fs = 1.0 / dt
        corner = min(p.input_lowpass_hz, 0.45 * fs)
        corner_rot = min(p.pitch_lowpass_hz, 0.45 * fs)
        corners = np.array([corner] * 3 + [corner_rot] * 6)          # f (3), omega1 (3), alpha1 (3)
        self.lowpass = [lowpass2(c, fs) for c in corners]
        lead = math.sqrt(2.0) / (2.0 * math.pi)
        self.lowpass_lead_s = lead / corners
        self.target_lowpass = [lowpass2(min(p.target_lowpass_hz, 0.45 * fs), fs) for _ in range(3)]
        self.rate_lowpass = [lowpass1(min(p.rate_lowpass_hz, 0.45 * fs), fs) for _ in range(9)]
        T = p.prediction_decay_s
        self._ramp_force = self.lowpass_lead_s[:, None] + T * (1.0 - np.exp(-self.tau_force / T))[None, :]
        self._low_prev = None
        self._yaw = 0.0
        self.quiet = QuietInput.from_params(p, fs, 9, 3)   # fmpa3d's quiet gate; None: off
        self._lever_m = self.model.h0 + self.model.dz

    def _predict_vehicle(self, u: VehicleInput3D):
        """Low band of (f, omega1, alpha1) extrapolated at the force knots (9, kf). The filters
        run on Python floats (numpy's scalars cost a few times more per operation; the same
        IEEE arithmetic)."""
        x = np.concatenate((np.asarray(u.f_vehicle, float), np.asarray(u.omega1_rad_s, float),
                            np.asarray(u.alpha1_rad_s2, float))).tolist()
        if self.quiet is not None:
            # do no harm (fmpa3d's quiet gate): a sustained fast band in f_z and in the
            # rotation's push at the object blends the input to its quiet low band
            _, x = self.quiet.step(x, x[2], self._lever_m * x[6], self._lever_m * x[7])
        if self._low_prev is None:
            for filt, x0 in zip(self.lowpass, x):
                filt.reset(x0)
            for filt, x0 in zip(self.target_lowpass, x[:3]):
                filt.reset(x0)
        target = [filt(v) for filt, v in zip(self.target_lowpass, x[:3])]
        self.tilt_target = np.array(tilt_towards(*target, self.limits.tilt_max_rad))
        low_l = [filt(v) for filt, v in zip(self.lowpass, x)]
        low = np.array(low_l)
        if self._low_prev is None:
            for filt in self.rate_lowpass:
                filt.reset(0.0)
            rate = np.zeros(9)
        else:
            dt = self.dt_s
            rate = np.array([filt((v - v0) / dt) for filt, v, v0 in zip(self.rate_lowpass, low_l, self._low_prev_l)])
        self._low_prev, self._low_prev_l = low, low_l
        pred = low[:, None] + rate[:, None] * self._ramp_force
        # the body rates integrate the body accelerations' low band (held)
        pred[3:6] = (low[3:6] + rate[3:6] * self.lowpass_lead_s[3:6])[:, None] + low[6:9, None] * self.tau_force
        return pred, None

    def _contact(self, veh, q, qd, qdd, jacobian: bool):
        return contact_linear3(self.model, veh, q, qd, qdd, self._yaw, jacobian=jacobian)

    def _object_bounds(self, c: np.ndarray, refresh: bool) -> None:
        """Friction polygon n_j . f_t <= m cos(pi / nf) f_n (inscribed in the share of the cone),
        f_n >= f_n_min, the four edges f_n / 2 -+ m_x / b_y, f_n / 2 -+ m_y / b_x >= n_min_min:
        every object row is a fixed combination (:attr:`_obj_comb`) of the five outputs, so the
        bounds (and, on a refresh, the rows) are one product with the outputs' parts."""
        nf = len(self._faces)
        comb_c = self._obj_comb @ c                                  # (nf + 5, kf)
        self.u[self._fric_rows] = -comb_c[:nf].reshape(-1)
        self.l[self._lower_rows] = (self._obj_lower[:, None] - comb_c[nf:]).reshape(-1)
        if refresh:
            nu = self.n_u
            self.A[self._obj_rows, :nu] = (self._obj_comb @ self.A_out.reshape(self.N_OUT, -1)).reshape(-1, nu)

    def diagnostics(self) -> dict:
        return {**super().diagnostics(),
                "quiet_gate_open_min": 1.0 if self.quiet is None else self.quiet.open_min}

    # ------------------------------------------------------------------ the step
    def step(self, u: VehicleInput3D, state: Motion6) -> np.ndarray:
        """(x2'', y2'', z2'', rx2'', ry2'', rz2'') for [t, t + dt): the QP's five, the yaw's PD."""
        self._yaw = float(state.q[5])
        cmd = super().step(u, state)
        w = 2.0 * math.pi * self.params.yaw_hold_hz
        yaw_acc = -(w * w) * self._yaw - 2.0 * w * float(state.qd[5])
        return np.array([cmd[0], cmd[1], cmd[2], cmd[3], cmd[4], yaw_acc])
