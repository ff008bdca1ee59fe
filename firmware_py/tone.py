"""Cancelling a steady floor vibration (a tone) that the drives are too slow to follow as a
planner's command, with their response at that one frequency corrected on the measured legs.

Why. A machine on a suspended floor, or the vehicle's own suspension mode, shakes the vehicle at
one frequency (3-15 Hz), above the drives' ~3 Hz bandwidth. An online planner that chases it sees
the vibration late (the estimate's lag), and the drives answer with an amplitude and phase that
vary by a factor of three and +-35 degrees over the drives the firmware may meet, so their answer
adds to the shake as often as it removes it (the band-limited output stage and the supervisor
keep the planner out of that band: docs/SUPERVISOR.md). A *stationary* tone is different: it is
predictable (its future is its past shifted by whole periods), and its effect on the object
depends on the drives' response at that one frequency only, which the measured legs show while
it cancels. This is the narrow-band adaptive feedforward of active vibration control (filtered-x:
a complex weight per actuator adapted on the measurement through a model of the path from
command to measurement; here the firmware's drive model).

What it does (pure algorithm, no I/O; wired in ``firmware_py.app``; docs/TONE.md):

1. **Detect** (:class:`ToneDetector`): on the loop-rate flat-tray tangential force f_t [m/s^2]
   (the vehicle's estimate through the object model, tray at home), high-passed at 0.6 f_min,
   every ``detect_every_s``: the periodogram's peak in [``f_min_hz``, ``f_max_hz``] over the last
   ``detect_window_s``, its frequency refined by Gauss-Newton over at least ``detect_periods``
   of its periods, then the share of the variance a sinusoid there explains (its amplitude may
   change linearly: an onset). A tone is *locked* when that share is at least ``fit_on`` on
   ``confirm`` analyses in a row at frequencies within ``frequency_tolerance_hz``, and its
   amplitude over g is at least ``mu_floor``; it is released when the share falls under
   ``fit_off`` (or the amplitude under half the floor) ``release`` times in a row. An analysis
   runs in three stages over three cycles. White noise and a random multi-sine never lock
   (tested); a rough floor's narrow-band stretches do now and then, which step 4 keeps harmless.
2. **Demodulate** (:class:`SlidingPhasor`): each group of signals sampled together is followed by
   its phasors at the locked frequency, s(t) ~ c + Re(P e^{i phi(t)}), the mean of
   2 (s - mean) e^{-i phi} over the last period (the 2 omega term cancels; half a period of
   delay): the raw IMU readings (f_y, f_z at the IMU, omega_x; stamped with their measurement
   time), the measured legs (stamped with the SYNC they answer), the planner's input channels.
3. **Desired tray tone**: the object's tangential and normal specific force tones on the flat tray
   (F_t, F_n; the model's vehicle form, alpha1 = i omega times the gyro's phasor, carried from the
   IMU to the base centre) are cancelled by a tray translation Y2 = F_t / omega^2, Z2 = F_n /
   omega^2 (f_t gains y2'' = -omega^2 Y2; translating wins over tilting above ~2 Hz: g theta2 is
   small beside omega^2 y2), i.e. the leg tones D_i = J_y,i Y2 + J_z,i Z2 (the legs' Jacobian
   at home).
4. **Track the frequency**: the vehicle's phasor rotates at the frequency's error (measured over
   a whole period); a phase-locked loop (time constant ``track_periods`` periods) takes it out,
   and the authority rises only once the error has stayed under ``settle_hz`` for a period (it
   falls above three times that: a tone answered at the wrong frequency is harm; a random
   narrow-band stretch never stands still that long). The planner's input channels have the
   tone taken out (:meth:`ToneCanceller.without_tone`) as the authority rises.
5. **Adapt** per leg a complex weight W_i, the command's tone C_i = a W_i D_i (a: the authority,
   ramped over ``rise_s`` / ``fall_s``), by W_i += mu (D_i - M_i) / (G_i D_i), M_i the measured
   leg tone, G_i the drive model's response (bandwidth, damping, delay, one SYNC period), mu =
   cycle / max(``adapt_min_s``, ``adapt_periods`` periods): the measured leg tone converges on
   the desired one whatever the drives and the planner do at that frequency, while the model's
   phase is within 90 degrees of the drives'. The start W_i = ``initial_scale`` / G_i errs on
   the small side (drives twice the model's gain then do not overshoot on the rise).
6. **Do no harm**: after ``harm_periods`` periods of learning, a measured leg tone further from
   the desired one than no motion at all gives the tone up until tracking restarts.
7. **Limits**: the tone's leg speed stays under ``leg_speed_share`` of the setpoints' speed
   limit and its amplitude under ``leg_amplitude_max_m`` (all legs scaled together).

What can go wrong: a tone that changes frequency faster than the detector's window re-locks (the
weights restart, after the old tone has faded out); a tone beyond the drives' authority is capped
(partial cancellation); with wrongly stamped leg feedback the weights converge on the stamp's
phase error (a 5 ms error at 15 Hz leaves 45 % of the tone); a vibration's onset is met before
three periods are seen (the peak of a fading-in tone is not lowered). The 6-DOF firmware does not
run it yet.
"""
from __future__ import annotations

import cmath
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from .checks import is_finite_real
from .filters import highpass2

__all__ = ["ToneParams", "ToneDetector", "SlidingPhasor", "ToneCanceller", "drive_response"]


@dataclass(frozen=True)
class ToneParams:
    """The ``[firmware.tone]`` section (see the module docstring for what each step does).

    Attributes:
        enabled: run the canceller (planar firmware).
        planners: the planners it runs beside (the firmware's planner name; never the
            unactuated tray, which is the rigid tray every ratio is taken against).
        f_min_hz / f_max_hz: the band searched for a tone [Hz]; below f_min the planner's own
            band is (the drives follow it).
        detect_window_s: the detector's shortest window [s] (its periodogram's).
        detect_periods: a candidate's fit window holds at least this many of its periods (a
            band-limited random signal fits one sinusoid over a period or so).
        detect_every_s: time between analyses [s].
        fit_on / fit_off: share of the band's variance a sinusoid must explain to lock / to stay.
        confirm / release: consecutive analyses needed to lock / to release.
        frequency_tolerance_hz: a locked tone whose frequency moves further re-locks.
        frequency_refine: share of each later analysis's frequency taken into the locked one
            (within the tolerance; 0: the canceller's phase-locked loop alone refines it).
        track_periods: the phase-locked loop's time constant in periods of the tone: the
            vehicle's phasor rotates at the frequency's error, which moves the frequency on.
        settle_hz: the authority rises only once the frequency's error (that rotation, over a
            period) has stayed below this for a whole period; above three times it, it falls (a
            tone answered at the wrong frequency is harm).
        mu_floor: the smallest tone, as its tangential force's amplitude over g, worth locking.
        adapt_periods / adapt_min_s: the weights' time constant, in periods of the tone and at
            least this [s] (longer than the phasors' half-period delay by a margin).
        harm_periods: after this many periods of learning, a measured leg tone further from the
            desired one than the desired one is from zero (the tray worse than flat: the drive
            model's phase is off by more than the loop can take) gives the tone up.
        initial_scale: the weights' start as a share of the model's inverse.
        rise_s / fall_s: the authority's ramps at lock and release [s].
        leg_speed_share: the tone's leg speed bound as a share of the setpoints' speed limit.
        leg_amplitude_max_m: the tone's largest leg amplitude [m].
        heave: cancel the normal force's tone too (False: the tangential one only).
        planner_input: take the tone out of the planner's input (False: the planner sees it).
    """

    enabled: bool = True
    planners: tuple[str, ...] = ("fmpa3",)
    f_min_hz: float = 2.5
    f_max_hz: float = 20.0
    detect_window_s: float = 0.4
    detect_every_s: float = 0.025
    detect_periods: float = 3.0
    fit_on: float = 0.8
    fit_off: float = 0.5
    confirm: int = 3
    release: int = 4
    frequency_tolerance_hz: float = 0.4
    frequency_refine: float = 0.3
    track_periods: float = 1.5
    settle_hz: float = 0.25
    mu_floor: float = 0.015
    adapt_periods: float = 4.0
    adapt_min_s: float = 0.12
    harm_periods: float = 6.0
    initial_scale: float = 0.5
    rise_s: float = 0.3
    fall_s: float = 0.3
    leg_speed_share: float = 0.4
    leg_amplitude_max_m: float = 0.004
    heave: bool = True
    planner_input: bool = True

    def runs_with(self, planner: str) -> bool:
        """Whether the firmware running ``planner`` runs the canceller."""
        return self.enabled and planner in self.planners and planner != "unactuated"

    def __post_init__(self) -> None:
        if not isinstance(self.planners, (tuple, list)) or not all(isinstance(n, str) for n in self.planners):
            raise ValueError(f"firmware.tone.planners must be a list of planner names, got {self.planners!r}")
        if not all(isinstance(v, bool) for v in (self.enabled, self.heave, self.planner_input)):
            raise ValueError("firmware.tone.enabled, heave and planner_input must be true or false")
        for name in ("f_min_hz", "f_max_hz", "detect_window_s", "detect_every_s", "frequency_tolerance_hz",
                     "track_periods", "settle_hz", "detect_periods", "harm_periods",
                     "adapt_periods", "adapt_min_s", "rise_s", "fall_s", "leg_amplitude_max_m"):
            value = getattr(self, name)
            if not (is_finite_real(value) and value > 0):
                raise ValueError(f"firmware.tone.{name} must be a finite number > 0, got {value!r}")
        if self.f_max_hz <= self.f_min_hz:
            raise ValueError(f"firmware.tone.f_max_hz ({self.f_max_hz!r}) must exceed f_min_hz ({self.f_min_hz!r})")
        for name in ("fit_on", "fit_off", "frequency_refine", "initial_scale", "leg_speed_share", "mu_floor"):
            value = getattr(self, name)
            if not (is_finite_real(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"firmware.tone.{name} must lie in [0, 1], got {value!r}")
        if self.fit_off > self.fit_on:
            raise ValueError(f"firmware.tone.fit_off ({self.fit_off!r}) must not exceed fit_on ({self.fit_on!r})")
        for name in ("confirm", "release"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"firmware.tone.{name} must be an integer >= 1, got {value!r}")


def drive_response(omega_rad_s: float, bandwidth_hz: float, damping: float, delay_s: float) -> complex:
    """The drive model's response at omega [rad/s]: the closed position loop w_n^2 / (w_n^2 -
    omega^2 + 2 i zeta w_n omega) times the pure delay e^{-i omega delay_s} (the model of
    ``hil.drive_model``, without its interpolation and limits)."""
    wn = 2.0 * math.pi * bandwidth_hz
    return wn * wn / complex(wn * wn - omega_rad_s * omega_rad_s, 2.0 * damping * wn * omega_rad_s) \
        * cmath.exp(-1j * omega_rad_s * delay_s)


def _least_squares(basis: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, float]:
    """Coefficients and residual sum of squares of x on the columns of ``basis``, by the normal
    equations (a few well-conditioned columns: a tenth of ``np.linalg.lstsq``'s time, which
    matters once per analysis in the control cycle). Singular: zeros and x's own sum."""
    gram = basis.T @ basis
    rhs = basis.T @ x
    try:
        coef = np.linalg.solve(gram, rhs)
    except np.linalg.LinAlgError:
        return np.zeros(basis.shape[1]), float(x @ x)
    return coef, max(0.0, float(x @ x - coef @ rhs))


class ToneDetector:
    """Finds a steady tone in a signal sampled at a fixed period (see the module docstring, step 1).

    :meth:`push` one sample per cycle; :attr:`locked`, :attr:`frequency_hz`, :attr:`amplitude`
    (of the signal's tone, its own units) and :attr:`fit` (the last analysis's share of variance
    explained) describe the state. Pure numpy; an analysis costs a 512-point FFT and a few small
    least-squares fits, in three stages over three cycles.
    """

    NFFT = 512
    REFINE_STEPS = 2
    FIT_SAMPLES = 120
    SLOW_FACTOR = 4
    """While the canceller acts, the analyses come this many times less often (they then only
    watch for a moved or vanished tone; the canceller's own residual check is faster)."""
    QUIET_SHARE = 1.0 / 12.0
    """An analysis is skipped while nothing is locked and the short window's mean square (after
    the high-pass) is under this share of (mu_floor g)^2: a tone of that end amplitude has a mean
    square of 1/2 of it, 1/6 when it grows from nothing over the window (an onset), so half of the
    smallest is left as margin. On a quiet floor it saves the analysis's cost (150 us a cycle on
    HIL horizontal); its decisions are unchanged (checked bit for bit on the campaign worlds)."""

    def __init__(self, params: ToneParams, dt_s: float, g: float = 9.81) -> None:
        self.p = params
        self.dt_s = float(dt_s)
        self.g = float(g)
        self.n = max(8, int(round(params.detect_window_s / self.dt_s)))
        # a candidate must hold ``periods`` periods in its fit window: the buffer keeps the
        # longest window (at f_min), the fit takes the last max(detect_window_s, periods / f)
        self.n_max = max(self.n, int(math.ceil(params.detect_periods / params.f_min_hz / self.dt_s)))
        self._every = max(1, int(round(params.detect_every_s / self.dt_s)))
        self._quiet_energy = self.n * self.QUIET_SHARE * (params.mu_floor * self.g) ** 2
        nyquist = 0.5 / self.dt_s
        self._f_max = min(params.f_max_hz, 0.9 * nyquist)
        self._window = np.hanning(self.n)
        freqs = np.fft.rfftfreq(self.NFFT, self.dt_s)
        self._band = np.nonzero((freqs >= params.f_min_hz) & (freqs <= self._f_max))[0]
        self._df = freqs[1]
        # the band only: a braking, a ramp or a wave is no evidence of a tone
        self._highpass = highpass2(0.6 * params.f_min_hz, 1.0 / self.dt_s)
        self.reset()

    def reset(self) -> None:
        self._buf = np.zeros(self.n_max)
        self._job = None
        self._highpass.reset(0.0)
        self._count = 0
        self._since = 0
        self.locked = False
        self.frequency_hz = 0.0
        self.amplitude = 0.0
        self.fit = 0.0
        self._streak = 0
        self._misses = 0
        self._candidate = 0.0

    @property
    def samples(self) -> int:
        """Samples pushed since the last reset."""
        return self._count

    def push(self, x: float, slow: bool = False) -> bool:
        """Add one sample; True when the lock changed (locked, released or moved) this call.
        ``slow``: analyse ``SLOW_FACTOR`` times less often."""
        if x != x or x in (math.inf, -math.inf):
            x = 0.0
        if self._count == 0:
            self._highpass.reset(x)
        x = self._highpass(x)
        buf = self._buf
        buf[:-1] = buf[1:]
        buf[-1] = x
        self._count += 1
        self._since += 1
        job = self._job
        if job is not None:   # an analysis runs one stage per cycle (a third of its time each)
            try:
                next(job)
            except StopIteration as done:
                self._job = None
                return bool(done.value)
            return False
        if self._count < self.n or self._since < (self._every * self.SLOW_FACTOR if slow else self._every):
            return False
        self._since = 0
        if not self.locked:
            # too little in the band for any tone that could lock: the analysis would find no
            # candidate (its end amplitude under mu_floor g), so it is not run (see QUIET_SHARE)
            tail = buf[-self.n:]
            tail = tail - tail.mean()
            if float(tail @ tail) < self._quiet_energy:
                self._streak = 0
                self.fit = 0.0
                return False
        self._job = self._analysis(self._buf.copy(), self._count)
        next(self._job)
        return False

    def _analysis(self, buf: np.ndarray, count: int):
        """One analysis of the samples ``buf`` (a copy), in three stages (a generator: the
        periodogram, the frequency's refinement, the fit and the decision); returns whether
        the lock changed."""
        p = self.p
        short = buf[-self.n:]
        spec = np.abs(np.fft.rfft((short - short.mean()) * self._window, self.NFFT)) ** 2
        band = self._band
        k = int(band[int(np.argmax(spec[band]))])
        if 0 < k < spec.size - 1:
            a, b, c = np.log(spec[k - 1:k + 2] + 1e-300)
            den = a - 2.0 * b + c
            shift = 0.5 * (a - c) / den if den < 0 else 0.0
        else:
            shift = 0.0
        f = (k + max(-0.5, min(0.5, shift))) * self._df
        w = 2.0 * math.pi * f
        # the fit over at least ``detect_periods`` periods of the candidate
        yield
        n = min(count, self.n_max, max(self.n, int(math.ceil(p.detect_periods / f / self.dt_s))))
        # at most FIT_SAMPLES samples (a long window at a low frequency is decimated: at 2.5 Hz
        # every second sample still gives 40 per period)
        stride = -(-n // self.FIT_SAMPLES)
        x = buf[len(buf) - 1 - (n - 1) // stride * stride::stride]
        n = x.size
        x = x - x.mean()
        tt = (np.arange(n) - 0.5 * (n - 1)) * (self.dt_s * stride)
        x = x - tt * (float(tt @ x) / float(tt @ tt))   # a straight line (a braking, a ramp) is no tone
        long_enough = n * stride * self.dt_s * f >= 0.95 * p.detect_periods
        # the frequency refined by Gauss-Newton on one sinusoid of constant amplitude (the short
        # periodogram's peak is off by up to a fifth at an onset); not on a modulated one: t cos
        # and t sin are the frequency's own derivative directions
        ones = np.ones(n)
        for i in range(self.REFINE_STEPS + 1):
            e = np.exp(1j * w * tt)
            c, s = e.real, e.imag
            basis = np.column_stack((c, s, ones))
            coef, _ = _least_squares(basis, x)
            if i == self.REFINE_STEPS:
                break
            dx_dw = tt * (coef[1] * c - coef[0] * s)
            den = float(dx_dw @ dx_dw)
            if den <= 0.0:
                break
            step = float(dx_dw @ (x - basis @ coef)) / den
            limit = 0.5 * math.pi / (n * stride * self.dt_s)   # a quarter of the window's resolution
            w += max(-limit, min(limit, step))
        f = w / (2.0 * math.pi)
        yield
        # the evidence: the share of the variance a sinusoid at that frequency explains when its
        # amplitude may change linearly over the window (an onset); the canceller then waits
        # for its phasor to stand still (ToneCanceller.step) before it acts
        basis = np.column_stack((c, s, tt * c, tt * s, ones))
        coef, rss = _least_squares(basis, x)
        total = float(x @ x)
        fit = 1.0 - rss / total if total > 0 else 0.0
        end = float(tt[-1])   # the amplitude at the window's end
        amp = math.hypot(float(coef[0] + end * coef[2]), float(coef[1] + end * coef[3]))
        self.fit = fit
        big = amp >= p.mu_floor * self.g and long_enough
        if not self.locked:
            if fit >= p.fit_on and big and (self._streak == 0
                                            or abs(f - self._candidate) <= p.frequency_tolerance_hz):
                self._streak += 1
                self._candidate = f
            else:
                self._streak = 1 if (fit >= p.fit_on and big) else 0
                self._candidate = f
            if self._streak >= p.confirm:
                self.locked, self.frequency_hz, self.amplitude = True, f, amp
                self._misses = 0
                return True
            return False
        self.amplitude = amp
        if fit < p.fit_off or amp < 0.5 * p.mu_floor * self.g:
            self._misses += 1
            if self._misses >= p.release:
                self.locked = False
                self._streak = 0
                return True
            return False
        self._misses = 0
        if fit >= p.fit_on:
            if abs(f - self.frequency_hz) > p.frequency_tolerance_hz:
                self.frequency_hz = f    # the tone moved: a new lock
                return True
            # within the tolerance: the estimate is refined (an onset's window biases the first)
            self.frequency_hz += p.frequency_refine * (f - self.frequency_hz)
        return False


class SlidingPhasor:
    """The phasors P_k of ``n`` signals sampled together, at one frequency, s_k(t) ~ c_k +
    Re(P_k e^{i phi(t)}): over the last ``window_s`` (one period: the 2 omega term cancels;
    delay half a window), the mean of 2 (s_k - s_k,mean) e^{-i phi}, s_k,mean the window's own
    mean (a leg's 0.4 m or gravity's 9.8 m/s^2 would leak through a window that is not a whole
    number of samples). Samples may come at any times (IMU readings between cycles). One
    e^{-i phi} per sample serves all the channels."""

    __slots__ = ("window_s", "n", "_buf", "_sx", "_se", "_sxe", "_x0")

    def __init__(self, window_s: float = 1.0, n: int = 1) -> None:
        self.window_s = float(window_s)
        self.n = int(n)
        self._buf: deque = deque()
        self.reset()

    def reset(self, window_s: float | None = None) -> None:
        if window_s is not None:
            self.window_s = float(window_s)
        self._buf.clear()
        self._sx = [0.0] * self.n
        self._se = 0j
        self._sxe = [0j] * self.n
        self._x0 = None

    def push(self, t_s: float, values, phase_rad: float) -> None:
        """One sample of the ``n`` signals (a sequence) at t_s, phase phi(t_s)."""
        x0 = self._x0
        if x0 is None:
            x0 = self._x0 = list(values)   # sums about the first sample: small numbers
        e = complex(math.cos(phase_rad), -math.sin(phase_rad))
        xs = [v - o for v, o in zip(values, x0)]
        sx, sxe = self._sx, self._sxe
        for k, x in enumerate(xs):
            sx[k] += x
            sxe[k] += x * e
        self._se += e
        buf = self._buf
        buf.append((t_s, e, xs))
        t0 = t_s - self.window_s
        while buf[0][0] <= t0:
            _, eo, xo = buf.popleft()
            self._se -= eo
            for k, x in enumerate(xo):
                sx[k] -= x
                sxe[k] -= x * eo

    @property
    def ready(self) -> bool:
        """Whether the samples span (nearly) a whole window."""
        buf = self._buf
        return len(buf) > 2 and buf[-1][0] - buf[0][0] >= 0.8 * self.window_s

    def mean(self, k: int = 0) -> float:
        """The window's mean of signal k."""
        m = len(self._buf)
        return (self._x0[k] + self._sx[k] / m) if m else 0.0

    def value(self, k: int = 0) -> complex:
        """The phasor of signal k (0 before any sample)."""
        m = len(self._buf)
        return 2.0 * (self._sxe[k] - (self._sx[k] / m) * self._se) / m if m else 0j

    def values(self) -> list:
        """All ``n`` phasors."""
        m = len(self._buf)
        if not m:
            return [0j] * self.n
        se = self._se
        return [2.0 * (sxe - (sx / m) * se) / m for sx, sxe in zip(self._sx, self._sxe)]


class ToneCanceller:
    """The canceller's state and its per-cycle step (module docstring, steps 2-7).

    Args:
        params: the ``[firmware.tone]`` section.
        dt_s: the control period [s].
        leg_jacobian: (J_y, J_z), each six d(leg length)/d(y2), d(leg)/d(z2) at home [m/m].
        drive_models: six (bandwidth_hz, damping, delay_s), the firmware's drive models.
        flat_tray_forces: fn(f_y, f_z, alpha1) -> (f_t, f_n) of the object on the flat tray at
            home for a vehicle at the base centre, linear (no omega^2 term): the object model's
            vehicle form, bound by the caller.
        r_imu_m: the IMU's mount point (y, z) relative to the base centre [m].
        leg_speed_max_m_s: the setpoints' speed limit [m/s].
        g: gravity [m/s^2].

    Use per cycle: :meth:`push_imu` for each IMU reading, then :meth:`step` (the detector's sample
    and the measured legs) which returns whether the tone is active; :meth:`offsets` the tone's
    leg targets (position, velocity, acceleration) to add at the cycle's time. :meth:`reset`
    when tracking stops.
    """

    N_INPUTS = 7
    """The planner's input channels :meth:`without_tone` takes the tone out of (f_y, f_z, omega1,
    alpha1, f_y', f_z', alpha1')."""
    STOP_RESIDUAL = 0.7
    """The IMU's residual rms about the tone's reconstruction, as a share of the tone's rms, above
    which the tone counts as stopped, on every channel that shows it (f_y, f_z and the gyro; the
    authority then falls, at ``fall_s``, and the frequency loop holds). Judged on every channel
    because a weak one is mostly noise: a 0.46 mrad pitch at 3.5 Hz is 0.01 rad/s on the gyro,
    near its noise, and the gyro alone called that tone stopped in its first second."""

    def __init__(self, params: ToneParams, dt_s: float, leg_jacobian, drive_models, flat_tray_forces,
                 r_imu_m=(0.0, 0.0), leg_speed_max_m_s: float = 0.5, g: float = 9.81) -> None:
        self.p = params
        self.dt_s = float(dt_s)
        self.detector = ToneDetector(params, dt_s, g)
        self.jy = [float(v) for v in leg_jacobian[0]]
        self.jz = [float(v) for v in leg_jacobian[1]] if params.heave else [0.0] * 6
        self.drive_models = [tuple(float(v) for v in m) for m in drive_models]
        self.flat_tray_forces = flat_tray_forces
        self.r_y, self.r_z = float(r_imu_m[0]), float(r_imu_m[1])
        self.leg_speed_max = float(leg_speed_max_m_s)
        self._imu = SlidingPhasor(n=3)        # f_y, f_z at the IMU; omega_x
        self._measured = SlidingPhasor(n=6)
        # the last period's inputs at the longest period searched: replayed into the phasors at
        # a lock, so that the tone is answered at once rather than a period later
        self._history_s = 1.0 / params.f_min_hz
        self._hist_imu: deque = deque()
        self._hist_measured: deque = deque()
        # the planner's input channels (their own phasors: the estimate's lag at the tone is theirs)
        self._inputs = SlidingPhasor(n=self.N_INPUTS)
        self._hist_inputs: deque = deque()
        self.cycles_active = 0
        self.harm_releases = 0
        self.given_up_hz = 0.0
        self.locks = 0
        self.last_frequency_hz = 0.0
        self.reset()

    @staticmethod
    def _remember(hist: deque, entry: tuple, keep_s: float) -> None:
        hist.append(entry)
        t0 = entry[0] - keep_s
        while hist[0][0] < t0:
            hist.popleft()

    # ---- state
    def reset(self) -> None:
        """Forget the tone (tracking stopped or restarted): no output until a new lock."""
        self.detector.reset()
        self.given_up_hz = 0.0
        self._hist_imu.clear()
        self._hist_measured.clear()
        self._hist_inputs.clear()
        self._unlock()

    def _unlock(self) -> None:
        self.omega = 0.0
        self._t0 = None
        self._pending_hz = 0.0
        self.authority = 0.0
        self._target_authority = 0.0
        self.path = [0j] * 6
        self.weight = [0j] * 6
        self.command = [0j] * 6
        self.desired = [0j] * 6
        self._restart_frequency_loop()
        self._restart_judgement()
        self._t_residual = 0.0
        for ph in (self._imu, self._measured, self._inputs):
            ph.reset()

    def _lock(self, f_hz: float, now: float) -> None:
        """Lock on f_hz at zero authority (its callers: a first lock, or a new frequency once the
        old tone has faded out): the phasors restart from the history, the weights from the
        model's inverse."""
        self.locks += 1
        self._pending_hz = 0.0
        old_phase = self.phase(now) if self._t0 is not None else 0.0
        self.omega = w = 2.0 * math.pi * f_hz
        # the phase runs on continuously through a change of frequency
        self._t0 = now - old_phase / w
        period = 1.0 / f_hz
        for ph in (self._imu, self._measured, self._inputs):
            ph.reset(period)
        for t, fy, fz, wx in self._hist_imu:
            self._push_imu(t, fy, fz, wx)
        for hist, phasors in ((self._hist_measured, self._measured), (self._hist_inputs, self._inputs)):
            for t, values in hist:
                phasors.push(t, values, self.phase(t))
        dt = self.dt_s
        self.path = [drive_response(w, b, z, d + dt) for b, z, d in self.drive_models]
        self.weight = [self.p.initial_scale / g for g in self.path]
        self.command = [0j] * 6
        self._target_authority = 1.0
        self._restart_frequency_loop()
        self._restart_judgement()

    def _restart_judgement(self) -> None:
        """What the canceller has judged of the tone starts afresh (the measured legs' error ratio and
        how long it has learnt, the gyro's residual about the reconstruction): at a lock, including
        a new frequency locked after the old tone faded out, and when the tone is forgotten. Kept
        over a re-lock, an old tone's hours of learning let a new one be given up at once."""
        self.error_ratio = 1.0
        self._learnt_s = 0.0
        # per IMU channel (f_y, f_z, omega_x): the residual's and the tone's mean squares
        self._residual2 = [0.0, 0.0, 0.0]
        self._tone2 = [0.0, 0.0, 0.0]

    def _restart_frequency_loop(self) -> None:
        """The phase-locked loop's state starts afresh (no rotation measured, not settled): at a
        lock and when the tone is forgotten."""
        self._rotation_measured = False
        self._vehicle_hist: deque = deque()
        self.rotation = 0.0
        self._settled_s = 0.0

    def _retune(self, f_hz: float, now: float) -> None:
        """A refined frequency: the phase runs on continuously, the phasors keep their samples."""
        phase = self.phase(now)
        self.omega = 2.0 * math.pi * f_hz
        self._t0 = now - phase / self.omega

    def phase(self, t_s: float) -> float:
        """The tone's phase [rad] at t (0 before the first lock)."""
        return 0.0 if self._t0 is None else self.omega * (t_s - self._t0)

    @property
    def untouched(self) -> bool:
        """Whether no cycle has been stepped since the last :meth:`reset` (a reset would change
        nothing the cycles use)."""
        return self.detector.samples == 0

    # ---- inputs
    def push_imu(self, t_sample_s: float, f_y: float, f_z: float, omega_x: float) -> None:
        """One bias-corrected IMU reading (specific force at the IMU [m/s^2], pitch rate [rad/s],
        vehicle frame), stamped with its measurement time."""
        self._remember(self._hist_imu, (t_sample_s, f_y, f_z, omega_x), self._history_s)
        if self._t0 is not None:
            self._push_imu(t_sample_s, f_y, f_z, omega_x)

    def _push_imu(self, t_sample_s: float, f_y: float, f_z: float, omega_x: float) -> None:
        ph = self.phase(t_sample_s)
        imu = self._imu
        # the readings against the tone's reconstruction: when the tone stops (a machine switched
        # off) the reconstruction runs on for a period; the residual says so within a quarter.
        # Measured whenever the tone is locked, not only while it is applied: a stop called while
        # the authority fell must be able to clear (it used to stay called for the whole run)
        if imu.ready:
            rot = cmath.exp(1j * ph)
            k = min(1.0, 4.0 * (t_sample_s - self._t_residual) * self.omega / (2.0 * math.pi))
            res2, tone2 = self._residual2, self._tone2
            for c, v in enumerate((f_y, f_z, omega_x)):
                p_c = imu.value(c)
                r = v - (imu.mean(c) + (p_c * rot).real)
                res2[c] += (r * r - res2[c]) * k
                tone2[c] += (0.5 * (p_c * p_c.conjugate()).real - tone2[c]) * k
        self._t_residual = t_sample_s
        imu.push(t_sample_s, (f_y, f_z, omega_x), ph)

    @property
    def tone_stopped(self) -> bool:
        """Whether on every IMU channel the residual about the tone's reconstruction is nearly as
        large as the tone (``STOP_RESIDUAL``; False before any channel has been measured)."""
        share2 = self.STOP_RESIDUAL ** 2
        seen = False
        for r2, t2 in zip(self._residual2, self._tone2):
            if t2 > 0.0:
                if r2 <= share2 * t2:
                    return False
                seen = True
        return seen

    def step(self, now: float, f_t_flat: float, measured_legs, t_measured_s: float) -> bool:
        """One cycle: the detector's sample (the flat tray's tangential force [m/s^2] from the
        estimate), the measured leg lengths [m] stamped ``t_measured_s`` (the SYNC they answer);
        True while the tone is applied."""
        det = self.detector
        legs = list(measured_legs)
        if all(x == x for x in legs):
            self._remember(self._hist_measured, (t_measured_s, legs), self._history_s)
        else:
            legs = None
        if det.push(f_t_flat, slow=self.authority >= 1.0):
            if det.locked and self.authority == 0.0:
                self._lock(det.frequency_hz, now)
            elif det.locked:   # a new frequency: fade the old tone out first (see the fall below)
                self._pending_hz = det.frequency_hz
                self._target_authority = 0.0
            else:
                self._target_authority = 0.0
                self._pending_hz = 0.0
        if self.given_up_hz and self._t0 is not None and \
                abs(self.omega / (2.0 * math.pi) - self.given_up_hz) <= self.p.frequency_tolerance_hz:
            self._target_authority = 0.0   # not that tone again (until tracking restarts)
        elif det.locked and self._t0 is not None and self.p.frequency_refine > 0.0 and \
                not self._pending_hz and det.frequency_hz != self.omega / (2.0 * math.pi):
            # a refined frequency of the same tone; a new tone (pending) waits for the old one's fade
            self._retune(det.frequency_hz, now)
        if self._t0 is None:
            return False
        p = self.p
        dt = self.dt_s
        if legs is not None:
            self._measured.push(t_measured_s, legs, self.phase(t_measured_s))
        # the vehicle's tone at the object on the flat tray (step 3), and its rotation: the
        # frequency's error, which the phase-locked loop takes out
        ready = self._imu.ready
        w = self.omega
        if ready:
            fy, fz, wx = self._imu.values()
            alpha = 1j * w * wx
            fy_base = fy + alpha * self.r_z          # f_O = f_P - (alpha J r), J r = (-r_z, r_y)
            fz_base = fz - alpha * self.r_y
            ft_re, fn_re = self.flat_tray_forces(fy_base.real, fz_base.real, alpha.real)
            ft_im, fn_im = self.flat_tray_forces(fy_base.imag, fz_base.imag, alpha.imag)
            f_t = complex(ft_re, ft_im)
            # the rotation over the last whole period: the phasor's ripple at 2 omega (a window
            # that is not a whole number of samples) cancels in it
            hist = self._vehicle_hist
            hist.append((now, f_t))
            while now - hist[0][0] > 2.0 * math.pi / w:
                hist.popleft()
            t_old, f_old = hist[0]
            span = now - t_old
            if span >= 0.9 * 2.0 * math.pi / w and f_old != 0j and f_t != 0j and not self.tone_stopped:
                self.rotation = cmath.phase(f_t / f_old) / span
                self._rotation_measured = True
                # the loop: d omega / dt = rotation / tau
                step_w = self.rotation * dt / (p.track_periods * 2.0 * math.pi / w)
                self._retune((w + step_w) / (2.0 * math.pi), now)
                self.detector.frequency_hz = self.omega / (2.0 * math.pi)
                w = self.omega
        error_hz = abs(self.rotation) / (2.0 * math.pi)
        # settled: the frequency's error measured under settle_hz for a whole period
        if ready and error_hz <= p.settle_hz and self._rotation_measured:
            self._settled_s += dt
        else:
            self._settled_s = 0.0
        settled = self._settled_s * w >= 2.0 * math.pi
        target = self._target_authority
        if target > 0.0 and not settled:
            target = self.authority if error_hz < 3.0 * p.settle_hz else 0.0
        stopped = self.tone_stopped
        if stopped:
            target = 0.0
        goal = target if ready or target == 0.0 else 0.0
        if self.authority < goal:
            self.authority = min(goal, self.authority + dt / p.rise_s)
        elif self.authority > goal:
            # never faster: the command is the tone divided by the drives' gain (ten times the
            # leg's motion at 8 Hz), and cut short it is a step the drives ring on
            self.authority = max(goal, self.authority - dt / p.fall_s)
            if self.authority == 0.0 and self._target_authority == 0.0:
                if self._pending_hz:
                    self._lock(self._pending_hz, now)
                else:
                    self._unlock()
                return False
        if not ready:
            return self.authority > 0.0
        w2 = w * w
        y2, z2 = f_t / w2, complex(fn_re, fn_im) / w2
        jy, jz = self.jy, self.jz
        desired = self.desired = [jy[i] * y2 + jz[i] * z2 for i in range(6)]
        # adapt the weights on the measured legs (the filtered-x step, the path the model's)
        period = 2.0 * math.pi / w
        mu = dt / max(p.adapt_min_s, p.adapt_periods * period)
        learn = self.authority >= 1.0 and settled and self._measured.ready
        scale = max(abs(d) for d in desired) or 1.0
        err2 = ref2 = 0.0
        measured = self._measured.values()
        for i in range(6):
            m = measured[i]
            d = desired[i]
            e = d - m
            err2 += (e * e.conjugate()).real
            ref2 += (d * d.conjugate()).real
            if learn and abs(d) > 0.05 * scale:
                self.weight[i] += mu * e / (self.path[i] * d)
            self.command[i] = self.authority * self.weight[i] * d
        # do no harm: a measured leg tone further from the desired one than no motion at all is
        # (the model's phase off by more than the loop can take) makes the tray worse than flat
        if learn and ref2 > 0.0:
            ratio = math.sqrt(err2 / ref2)
            self.error_ratio += (ratio - self.error_ratio) * min(1.0, dt / period)
            self._learnt_s += dt
            if self._learnt_s > p.harm_periods * period and self.error_ratio > 1.0:
                self.given_up_hz = w / (2.0 * math.pi)
                self.harm_releases += 1
                self._target_authority = 0.0
        # the limits (step 6)
        peak = max(abs(c) for c in self.command)
        if peak > 0.0:
            cap = min(self.p.leg_amplitude_max_m, p.leg_speed_share * self.leg_speed_max / w) / peak
            if cap < 1.0:
                self.command = [c * cap for c in self.command]
        if self.authority > 0.0:
            self.cycles_active += 1
            self.last_frequency_hz = w / (2.0 * math.pi)
        return True

    def without_tone(self, now: float, values: list) -> list:
        """The planner's input channels (``N_INPUTS`` floats, see there) with the tone taken out
        as the authority lets (each channel's own phasor reconstructed at ``now``): the planner
        leaves the tone to the canceller instead of chasing it with the drives' lag. The values
        are the raw ones while no tone is locked."""
        self._remember(self._hist_inputs, (now, list(values)), self._history_s)
        if self._t0 is None:
            return values
        ph = self.phase(now)
        self._inputs.push(now, values, ph)
        a = self.authority
        if a <= 0.0 or not self.p.planner_input or not self._inputs.ready:
            return values
        e = cmath.exp(1j * ph)
        return [x - a * (p_k * e).real for p_k, x in zip(self._inputs.values(), values)]

    def offsets(self, now: float):
        """The tone's leg targets at ``now``: three lists of six (position [m], velocity [m/s],
        acceleration [m/s^2]) to add to the legs' targets (zeros while inactive)."""
        if self.authority <= 0.0 or self._t0 is None:
            z = [0.0] * 6
            return z, z, z
        w = self.omega
        e = cmath.exp(1j * self.phase(now))
        pos, vel, acc = [], [], []
        for c in self.command:
            z = c * e
            pos.append(z.real)
            vel.append(-w * z.imag)
            acc.append(-w * w * z.real)
        return pos, vel, acc
