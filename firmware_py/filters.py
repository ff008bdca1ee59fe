"""Small discrete filters for the planners' band splits (no I/O, scalar per sample, allocation-free).

Second-order sections designed by the bilinear transform with pre-warping, so a corner given in Hz
stays at that frequency at any sample rate below Nyquist.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["Biquad", "BiquadChain", "shelf1", "lowpass2", "lowpass2_rate", "highpass2", "lowpass1", "highpass1", "bilinear2", "SpectralGate", "QuietInput", "soft_shrink",
           "SmallSignalShrink", "check_quiet_gate"]


class Biquad:
    """Direct form II transposed second-order section: y = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2)."""

    __slots__ = ("b0", "b1", "b2", "a1", "a2", "s1", "s2")

    def __init__(self, b0: float, b1: float, b2: float, a1: float, a2: float):
        self.b0, self.b1, self.b2, self.a1, self.a2 = b0, b1, b2, a1, a2
        self.s1 = self.s2 = 0.0

    def reset(self, x0: float = 0.0) -> None:
        """Set the state to the steady state for a constant input ``x0``."""
        dc = (self.b0 + self.b1 + self.b2) / (1.0 + self.a1 + self.a2)
        y0 = dc * x0
        self.s1 = y0 - self.b0 * x0
        self.s2 = self.b2 * x0 - self.a2 * y0

    def __call__(self, x: float) -> float:
        y = self.b0 * x + self.s1
        self.s1 = self.b1 * x - self.a1 * y + self.s2
        self.s2 = self.b2 * x - self.a2 * y
        return y

    def response(self, f_hz, fs_hz: float):
        """H(e^{j w / fs}) at ``f_hz`` (a float or an array) for sampling at ``fs_hz``."""
        z1 = np.exp(-2j * np.pi * np.asarray(f_hz, dtype=float) / fs_hz)
        return (self.b0 + self.b1 * z1 + self.b2 * z1 * z1) / (1.0 + self.a1 * z1 + self.a2 * z1 * z1)


class BiquadChain:
    """Biquads in series, called like one (``reset(x0)`` sets each to the steady state of a
    constant input ``x0``, carried through the DC gains of the sections before it). No I/O."""

    __slots__ = ("sections",)

    def __init__(self, *sections: Biquad):
        if not sections:
            raise ValueError("BiquadChain needs at least one section")
        self.sections = sections

    def reset(self, x0: float = 0.0) -> None:
        for b in self.sections:
            b.reset(x0)
            x0 *= (b.b0 + b.b1 + b.b2) / (1.0 + b.a1 + b.a2)

    def __call__(self, x: float) -> float:
        for b in self.sections:
            x = b(x)
        return x

    def response(self, f_hz, fs_hz: float):
        """The product of the sections' responses (:meth:`Biquad.response`)."""
        h = 1.0
        for b in self.sections:
            h = h * b.response(f_hz, fs_hz)
        return h


def _check(f_hz: float, fs_hz: float) -> float:
    if not (0.0 < f_hz < 0.5 * fs_hz):
        raise ValueError(f"corner frequency {f_hz!r} Hz must lie in (0, {0.5 * fs_hz}) Hz at {fs_hz} Hz sampling")
    return math.tan(math.pi * f_hz / fs_hz)


def lowpass2(f_hz: float, fs_hz: float, zeta: float = math.sqrt(0.5)) -> Biquad:
    """Second-order low-pass, damping ``zeta`` (0.707: Butterworth)."""
    k = _check(f_hz, fs_hz)
    norm = 1.0 + 2.0 * zeta * k + k * k
    return Biquad(k * k / norm, 2 * k * k / norm, k * k / norm, 2 * (k * k - 1) / norm, (1 - 2 * zeta * k + k * k) / norm)


def shelf1(pole_hz: float, zero_hz: float, fs_hz: float) -> Biquad:
    """First-order shelf ``(1 + s / w_zero) / (1 + s / w_pole)`` (bilinear, pre-warped at both
    corners): gain 1 at DC, ``pole_hz / zero_hz`` far above ``zero_hz``. With pole < zero it steps
    down between the corners and lags most at their geometric mean (29 deg for 2 / 5.7 Hz), far
    less than a low-pass that takes as much off. Raises ValueError for corners outside (0, fs/2)."""
    kp, kz = _check(pole_hz, fs_hz), _check(zero_hz, fs_hz)
    # s -> (1 - z^-1) / (1 + z^-1) in units where the pre-warped corners are kp, kz
    norm = 1.0 + 1.0 / kp
    return Biquad((1.0 + 1.0 / kz) / norm, (1.0 - 1.0 / kz) / norm, 0.0, (1.0 - 1.0 / kp) / norm, 0.0)


def lowpass2_rate(f_hz: float, fs_hz: float, zeta: float = math.sqrt(0.5)) -> Biquad:
    """The time derivative of :func:`lowpass2`'s output [input unit / s]: the same poles, the
    bilinear s = 2 fs (1 - z^-1) / (1 + z^-1) times the low-pass (numerator 2 fs k^2 (1 - z^-2)).
    Its DC gain is 0, so ``reset(x0)`` starts it at rest on a constant ``x0``. Fed a signal's
    integral (a rate gyro's omega), it gives the low band of the signal itself (alpha) without
    differencing it."""
    k = _check(f_hz, fs_hz)
    norm = 1.0 + 2.0 * zeta * k + k * k
    g = 2.0 * fs_hz * k * k / norm
    return Biquad(g, 0.0, -g, 2 * (k * k - 1) / norm, (1 - 2 * zeta * k + k * k) / norm)


def highpass2(f_hz: float, fs_hz: float, zeta: float = math.sqrt(0.5)) -> Biquad:
    """Second-order high-pass, damping ``zeta``."""
    k = _check(f_hz, fs_hz)
    norm = 1.0 + 2.0 * zeta * k + k * k
    return Biquad(1 / norm, -2 / norm, 1 / norm, 2 * (k * k - 1) / norm, (1 - 2 * zeta * k + k * k) / norm)


def lowpass1(f_hz: float, fs_hz: float) -> Biquad:
    """First-order low-pass as a degenerate biquad."""
    k = _check(f_hz, fs_hz)
    return Biquad(k / (1 + k), k / (1 + k), 0.0, (k - 1) / (1 + k), 0.0)


def highpass1(f_hz: float, fs_hz: float) -> Biquad:
    """First-order high-pass as a degenerate biquad."""
    k = _check(f_hz, fs_hz)
    return Biquad(1 / (1 + k), -1 / (1 + k), 0.0, (k - 1) / (1 + k), 0.0)


def bilinear2(num, den, fs_hz: float) -> Biquad:
    """The biquad of a continuous second-order section ``(n2 s^2 + n1 s + n0) / (d2 s^2 + d1 s +
    d0)`` (``num = (n2, n1, n0)``, ``den = (d2, d1, d0)``, s in rad/s) by the bilinear transform
    at ``fs_hz`` (no pre-warping: for sections whose corners lie well below Nyquist).
    ``den`` must give a nonzero z^0 coefficient (``d2 c^2 + d1 c + d0 != 0``, c = 2 fs)."""
    c = 2.0 * float(fs_hz)
    if not (math.isfinite(c) and c > 0.0):
        raise ValueError(f"bilinear2: fs_hz must be a finite number > 0, got {fs_hz!r}")
    (n2, n1, n0), (d2, d1, d0) = num, den
    cc = c * c
    b = (n2 * cc + n1 * c + n0, 2.0 * (n0 - n2 * cc), n2 * cc - n1 * c + n0)
    a = (d2 * cc + d1 * c + d0, 2.0 * (d0 - d2 * cc), d2 * cc - d1 * c + d0)
    if not (math.isfinite(a[0]) and a[0] != 0.0):
        raise ValueError(f"bilinear2: denominator {den!r} has no z^0 term at {fs_hz} Hz")
    return Biquad(b[0] / a[0], b[1] / a[0], b[2] / a[0], a[1] / a[0], a[2] / a[0])

class SpectralGate:
    """A weight in [0, 1] from the power of some signals above a corner: 1 (open) while their
    combined rms above ``corner_hz`` stays below ``rms_lo``, 0 (closed) above ``rms_hi``, linear
    between. Each channel goes through a second-order high-pass; the squared outputs are summed
    and tracked by a first-order average that rises with ``attack_s`` and falls with
    ``release_s`` (a short burst barely moves it, a sustained band closes it within ~attack_s).

    Units of ``rms_lo`` / ``rms_hi`` are the channels' own (all channels alike). No I/O, scalar
    per sample. Raises ValueError for a corner outside (0, fs/2) or thresholds not 0 <= lo < hi.
    """

    __slots__ = ("_filters", "_attack", "_release", "_lo2", "_hi2", "power", "weight", "_primed")

    def __init__(self, corner_hz: float, fs_hz: float, rms_lo: float, rms_hi: float,
                 attack_s: float = 0.1, release_s: float = 1.0, n_channels: int = 1) -> None:
        if not (math.isfinite(rms_lo) and math.isfinite(rms_hi) and 0.0 <= rms_lo < rms_hi):
            raise ValueError(f"gate thresholds must be 0 <= lo < hi, got ({rms_lo!r}, {rms_hi!r})")
        for name, v in (("attack_s", attack_s), ("release_s", release_s)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"gate {name} must be > 0, got {v!r}")
        if not (isinstance(n_channels, int) and n_channels >= 1):
            raise ValueError(f"gate n_channels must be an int >= 1, got {n_channels!r}")
        self._filters = [highpass2(corner_hz, fs_hz) for _ in range(n_channels)]
        dt = 1.0 / fs_hz
        self._attack = min(1.0, dt / attack_s)
        self._release = min(1.0, dt / release_s)
        self._lo2, self._hi2 = rms_lo * rms_lo, rms_hi * rms_hi
        self.reset()

    def reset(self) -> None:
        """Forget the history: open, and the next sample primes the high-passes (no start-up step)."""
        self.power = 0.0
        self.weight = 1.0
        self._primed = False

    def step(self, *values: float) -> float:
        """Feed one sample of every channel; returns the new weight."""
        filters = self._filters
        if not self._primed:
            for filt, v in zip(filters, values):
                filt.reset(v)
            self._primed = True
        p = 0.0
        for filt, v in zip(filters, values):
            y = filt(v)
            p += y * y
        power = self.power
        power += (self._attack if p > power else self._release) * (p - power)
        self.power = power
        lo2, hi2 = self._lo2, self._hi2
        if power <= lo2:
            self.weight = 1.0
        elif power >= hi2:
            self.weight = 0.0
        else:
            rms = math.sqrt(power)
            self.weight = (hi2 ** 0.5 - rms) / (hi2 ** 0.5 - lo2 ** 0.5)
        return self.weight


def soft_shrink(e: float, delta: float) -> tuple[float, float]:
    """(e^3 / (e^2 + delta^2), its slope d/de) for a deviation ``e`` and a scale ``delta`` >= 0
    (same units): a smooth shrink that passes large deviations (|e| = 10 delta: 0.99 of them) and
    takes small ones away (delta: a half; delta / 3: a tenth); slope 0 at e = 0, 9/8 at most (at
    sqrt(3) delta), 1 far out. ``delta`` = 0: the identity, (e, 1)."""
    if delta == 0.0:
        return e, 1.0
    ee, dd = e * e, delta * delta
    den = ee + dd
    return e * ee / den, ee * (ee + 3.0 * dd) / (den * den)


class SmallSignalShrink:
    """Do no harm on small motion: each channel's deviation from its slow baseline (a second-order
    low-pass at ``baseline_hz``, started at the first input) goes through :func:`soft_shrink` with
    the channel's scale (0: passed as it is). A planner behind it ignores what is small against
    the scale at any frequency (estimate noise, a weak floor, a vibration's first cycles or its
    residue behind a shut quiet gate) and sees what is large (a start, braking, a sill) nearly as
    it is. Unlike a low-pass it adds no lag: what passes passes at once. ``gain`` holds each
    channel's slope of the last step, the factor on its rate. Units are the channels' own; no I/O.
    Raises ValueError for no scales or a scale that is not a finite number >= 0."""

    __slots__ = ("_base", "_scales", "_primed", "gain")

    def __init__(self, scales, baseline_hz: float, fs_hz: float) -> None:
        scales = tuple(float(d) for d in scales)
        if not scales or not all(math.isfinite(d) and d >= 0.0 for d in scales):
            raise ValueError(f"small-signal scales must be numbers >= 0, got {scales!r}")
        self._scales = scales
        # a baseline only where a channel is shrunk (scale 0: passed as it is, nothing to track)
        self._base = [lowpass2(min(baseline_hz, 0.45 * fs_hz), fs_hz) if d > 0.0 else None for d in scales]
        self.gain = [1.0] * len(scales)
        self._primed = False

    def step(self, x) -> list[float]:
        """The shrunk sample of ``x`` (one float per channel)."""
        base = self._base
        if not self._primed:
            for filt, x0 in zip(base, x):
                if filt is not None:
                    filt.reset(x0)
            self._primed = True
        out, gain = [], self.gain
        for i, (filt, v, d) in enumerate(zip(base, x, self._scales)):
            if filt is None:
                out.append(v)
                continue
            b = filt(v)
            e, gain[i] = soft_shrink(v - b, d)
            out.append(b + e)
        return out


class QuietInput:
    """A planner's quiet gate on its input (do no harm; fmpa3, and the 6-DOF planners fmpa3d and
    mpc3d): a :class:`SpectralGate` on the given gate signals blends the input vector from itself (open,
    weight 1) to its low band (``band_hz``, second-order low-passes; shut, weight 0). The
    low-passes start at the first input (no start-up step). ``open`` is the last weight,
    ``open_min`` the smallest so far. Units are the input's own; no I/O.

    ``derived_channels``: indices of inputs that are the time derivative of a signal the caller
    also has, given to :meth:`step` as ``integrals`` (one per index, in the same order): their
    low band is the derivative of that signal's low band (:func:`lowpass2_rate`), not a low-pass
    of the input. For a derivative that an estimator differences out of a measured rate (alpha1
    out of the gyro's omega1, re-initialised at 0 when an outlier gate trips) the low band then
    integrates to the measured rate's change, and a shock leaves no false steady push behind.
    Raises ValueError for an index outside the input."""

    __slots__ = ("_low", "_derived", "gate", "open", "open_min", "_primed")

    def __init__(self, n_inputs: int, band_hz: float, gate_hz: float, rms_lo_hi, attack_s: float,
                 release_s: float, fs_hz: float, n_gate_channels: int, derived_channels=()) -> None:
        derived = tuple(derived_channels)
        if not all(isinstance(i, int) and 0 <= i < n_inputs for i in derived) or len(set(derived)) != len(derived):
            raise ValueError(f"derived_channels must be distinct input indices in [0, {n_inputs}), got {derived!r}")
        band = min(band_hz, 0.45 * fs_hz)
        self._low = [None if i in derived else lowpass2(band, fs_hz) for i in range(n_inputs)]
        self._derived = [(i, lowpass2_rate(band, fs_hz)) for i in derived]
        self.gate = SpectralGate(min(gate_hz, 0.45 * fs_hz), fs_hz, *rms_lo_hi, attack_s=attack_s,
                                 release_s=release_s, n_channels=n_gate_channels)
        self.open = self.open_min = 1.0
        self._primed = False

    @classmethod
    def from_params(cls, p, fs_hz: float, n_inputs: int, n_gate_channels: int,
                    derived_channels=()) -> "QuietInput | None":
        """From a planner section's ``quiet_*`` keys (checked by :func:`check_quiet_gate`); None
        when ``quiet_gate_hz`` is 0 (off)."""
        if not p.quiet_gate_hz > 0.0:
            return None
        return cls(n_inputs, p.quiet_band_hz, p.quiet_gate_hz, p.quiet_gate_m_s2, p.quiet_attack_s,
                   p.quiet_release_s, fs_hz, n_gate_channels, derived_channels)

    def step(self, x, *gate_signals: float, integrals=()):
        """(weight, the input blended towards its low band) for one sample ``x`` (a sequence of
        floats; returned unchanged while the gate is fully open). ``integrals``: this sample of
        the signal behind each of ``derived_channels``, in their order."""
        low, derived = self._low, self._derived
        if len(integrals) != len(derived):
            raise ValueError(f"QuietInput.step needs {len(derived)} integrals, got {len(integrals)}")
        if not self._primed:
            for filt, x0 in zip(low, x):
                if filt is not None:
                    filt.reset(x0)
            for (_, filt), v0 in zip(derived, integrals):
                filt.reset(v0)
            self._primed = True
        quiet = [0.0 if filt is None else filt(v) for filt, v in zip(low, x)]
        for (i, filt), v in zip(derived, integrals):
            quiet[i] = filt(v)
        w = self.open = self.gate.step(*gate_signals)
        if w < self.open_min:
            self.open_min = w
        if w < 1.0:
            x = [lo + w * (v - lo) for lo, v in zip(quiet, x)]
        return w, x


def check_quiet_gate(section: str, corner_hz: float, rms_m_s2, band_hz: float, attack_s: float,
                     release_s: float) -> None:
    """Validate a planner's quiet-gate keys (``quiet_gate_hz`` >= 0, 0: off; ``quiet_gate_m_s2`` =
    [lo, hi] with 0 <= lo < hi; ``quiet_band_hz``, ``quiet_attack_s``, ``quiet_release_s`` > 0);
    the ValueError names ``section.key``."""
    if not (math.isfinite(corner_hz) and corner_hz >= 0.0):
        raise ValueError(f"{section}.quiet_gate_hz must be >= 0 (0: no gate), got {corner_hz!r}")
    lo, hi = rms_m_s2
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi):
        raise ValueError(f"{section}.quiet_gate_m_s2 must be [lo, hi] with 0 <= lo < hi, got {rms_m_s2!r}")
    for name, value in (("quiet_band_hz", band_hz), ("quiet_attack_s", attack_s), ("quiet_release_s", release_s)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{section}.{name} must be a positive number, got {value!r}")
