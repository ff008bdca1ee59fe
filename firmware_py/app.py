"""The compensation firmware: one non-blocking read -> update -> write cycle on a CAN bus.

This is the one module of ``firmware_py`` that touches I/O: it wires the pure algorithms
(estimator, planner, platform limiter, kinematics, setpoint generator) to the hardware
abstraction (:mod:`hal.dispatch`, :mod:`hal.imu`, :mod:`hal.actuators`) and a clock
(:mod:`hal.clock`). It uses only what arrives on the bus; it never sees a scenario.

One cycle at ``t = clock.now()`` (:meth:`Firmware.cycle`, never sleeps), with the compute time
of each stage recorded in microseconds (:meth:`Firmware.stage_times`):

- ``decode``: drain the bus once (bounded), decode, feed the IMU source and the drives;
- ``estimate``: every new IMU reading into the Kalman filter, then the state predicted to
  ``t + lookahead`` (the extrapolation starts at the sample time, so it spans the IMU's
  measured latency, the reading's age and the look-ahead: drive transport delay + half a
  cycle), carried from the IMU to the base centre (rigid-body lever arm);
- ``plan``: VehicleInput (force, force rate, pitch rate, alpha1, alpha1 rate) -> planner.step
  with the fed-back reference state -> PlatformLimiter (tilt, stroke, rates, every leg); with the
  do-no-harm supervisor (planar and 6-DOF, ``[firmware.supervisor]``, :mod:`firmware_py.supervisor`) the
  planner steps its own shadow limiter and the limiter tracks k times that reference
  (:meth:`Firmware._supervise`);
- ``kinematics``: reference pose/velocity/acceleration -> leg lengths (IK), leg velocities
  (J qd) and accelerations (J qdd + second-order term), then the inverse of the drives'
  second-order lag (``LagCompensator``);
- ``trajectory``: Ruckig (jerk-limited) leg setpoint;
- ``encode_send``: RPDO1 per drive, SYNC, and FW_STATUS every ``status_period_s``.

Lifecycle (:mod:`firmware_py.lifecycle`): UNCONFIGURED -> ``configure()`` (with an SDO link:
NMT reset communication, then each drive's bring-up as it boots, :mod:`hal.drive_bringup`;
without: NMT start; sensors read, SYNC only) -> ``activate()`` (the measured legs checked,
:mod:`firmware_py.first_motion`, then the CiA 402 enable handshake; holds each leg where it is)
-> ACTIVE once all drives report "operation enabled" -> ``request_stop()`` (gentle ramp to
neutral, then the drives are disabled, back to CONFIGURED) -> ``shutdown()`` -> FINALIZED.
A refused or missing drive at bring-up, legs outside the stroke or far from neutral -> FAULT
before anything moved. A drive fault statusword, an EMCY, a lost heartbeat, lost drive
feedback, a following error (bit 13, or the actual outside the following window too long), a
drive ignoring its target (bit 12) or an internal error -> FAULT: every leg brakes within its jerk limit, then holds or ramps to
neutral (``safe_state``). A short IMU gap in ACTIVE is bridged: the planner keeps running on
the estimator's extrapolation (mode "coast") until the last reading is ``imu_coast_s`` old. A
stale IMU (older than that) is no fault either: the reference brakes to rest and holds for
``imu_hold_s``, then ramps to neutral; it resumes when fresh readings return.

The dependency rule of ARCHITECTURE.md (firmware_py imports only numpy/scipy/filterpy/ruckig)
holds for the algorithm modules; this application module also imports ``hal`` and ``bus``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, NamedTuple

import can
import numpy as np

from bus.codec import DEFAULT_CODEC, Codec
from bus.messages import DEFAULT_DRIVE_NODES, DEFAULT_IMU_SOURCE_ADDRESS, FirmwareState, build_table
from hal.actuators import ActuatorArray, ActuatorParams, DriveMode, HealthCode
from hal.dispatch import FrameDispatcher
from hal.drive_bringup import (BringupSequencer, DriveBringup, DriveBringupError,
                               DriveBringupParams, DrivesMissing, SdoSession, TpdoLayout)
from hal.imu import ImuParams, ImuSource

from .cost import CostParams
from .estimator import EstimatorParams, VehicleMotionEstimator, VehicleMotionEstimator3D
from .checks import is_finite_real
from .first_motion import first_motion_problems
from .imu_bias import CalibrationStatus, ImuBiasEstimator, ImuBiasParams
from .kinematics import (ForwardKinematicsError, GeometryParams, LegKinematics6, PlanarLegKinematics,
                         StewartGeometry, forward_kinematics, inverse_kinematics, jacobian, neutral_pose,
                         pose6_to_planar)
from .lifecycle import LegSafeStop, Lifecycle, LifecycleError
from .model import ObjectParams, PlanarMotion, contact_vehicle_scalar, contact_vehicle_scalar_fn
from .model3d import (Motion6, Object3DParams, base_specific_force3_rate_scalar, base_specific_force3_scalar,
                      contact_outputs3_scalar_fn, contact_vehicle3_scalar_fn)
from .planners import PlannerParams, VehicleInput, make_planner
from .planners3d import Fmpa3DParams, Mpc3DParams, VehicleInput3D, make_planner3d
from .platform import PlanarLegChecker, PlatformLimits, ScalarPlatformLimiter
from .platform3d import Platform3DLimits, ScalarLegChecker3D, ScalarPlatform3DLimiter
from .filters import BiquadChain, lowpass2, shelf1
from .identification import DrivePredictor
from .tone import ToneCanceller, ToneParams
from .supervisor import (AuthoritySupervisor, BandSplit, MeasuredRealisationError, SupervisorParams,
                         TrayRealisation, blend_target,
                         ease_in_target, fast_band_params)
from .trajectory import (BandLimitedInverse, DriveEqualizer, LagCompensator, LeadAdapter, LegLimits,
                         SetpointGenerator)

__all__ = ["FirmwareParams", "FirmwareConfig", "Firmware", "CycleReport", "FaultCode",
           "LoopReport", "run_fixed_rate", "STAGES", "LifecycleError"]

STAGES = ("decode", "estimate", "plan", "kinematics", "trajectory", "encode_send")
"""Names of the timed stages of one cycle, in order (plus "total" in stage_times())."""


class FaultCode:
    """FW_STATUS fault_code values (0 = none)."""

    NONE = 0
    DRIVE_FAULT = 1        # a drive's statusword reports FAULT / fault reaction active
    EMCY = 2               # an EMCY with error code != 0
    HEARTBEAT_LOST = 3
    FEEDBACK_LOST = 4      # no TPDO1 for feedback_timeout_s
    FOLLOWING_ERROR = 5    # statusword bit 13
    ENABLE_TIMEOUT = 6     # the enable handshake did not finish in enable_timeout_s
    INTERNAL = 7           # an exception in the cycle (a bug): see Firmware.last_exception
    DRIVES_REFUSED = 8     # bring-up: a drive failed its configuration / checks, or the legs
                           # are not where the first motion may start (outside the stroke ...)
    DRIVES_MISSING = 9     # bring-up: a drive never booted within drives.bringup_timeout_s
    TARGET_IGNORED = 10    # ACTIVE: statusword bit 12 clear (CSP target ignored)
    FOLLOWING_WINDOW = 11  # ACTIVE: actual outside the following window for too long
    IMU_MOUNT = 12         # bring-up: the IMU's standstill force is not gravity (wrong mount)
    NAMES = {0: "none", 1: "drive fault", 2: "emergency", 3: "heartbeat lost",
             4: "feedback lost", 5: "following error", 6: "enable timeout", 7: "internal error",
             8: "drives refused", 9: "drives missing", 10: "target ignored",
             11: "following window", 12: "IMU mount / gravity check"}


_HEALTH_TO_FAULT = {HealthCode.FAULT_STATUSWORD: FaultCode.DRIVE_FAULT,
                    HealthCode.EMCY: FaultCode.EMCY,
                    HealthCode.HEARTBEAT_LOST: FaultCode.HEARTBEAT_LOST,
                    HealthCode.FEEDBACK_LOST: FaultCode.FEEDBACK_LOST,
                    HealthCode.FOLLOWING_ERROR: FaultCode.FOLLOWING_ERROR,
                    HealthCode.TARGET_IGNORED: FaultCode.TARGET_IGNORED,
                    HealthCode.FOLLOWING_WINDOW: FaultCode.FOLLOWING_WINDOW}


@dataclass(frozen=True)
class FirmwareParams:
    """The ``[firmware]`` section (SI units).

    Timing: the IMU's latency (3 ms, measured per frame) is taken off when a sample is stamped;
    the estimate is predicted ``lookahead_s`` from now (None: half a cycle, the mean wait of a
    sample for its cycle); everything downstream of the planner (Ruckig's cycle, CSP
    interpolation, the drives' transport delay, the lag inverse's filtered acceleration terms) is
    covered on the output side by ``output_lead_s``. The defaults were calibrated in the HIL
    (``aac hil``, 3DOF-FMPA, seeds 0-2): without the output lead the legs' motion trailed the
    planner's reference by 7 cycles (best-fit shift), and the wave's mu_peak was 0.069; with
    lookahead 2.5 ms, lead 50 ms and a 5 Hz acceleration low-pass it was 0.036.
    """

    rate_hz: float = 200.0
    """Control rate [Hz]."""
    planner: str = "fmpa3"
    """Online planner name: a planar one (firmware_py.planners.PLANNER_NAMES) or, with
    ``motion = "3d"``, a 6-DOF one (firmware_py.planners3d.PLANNER3D_NAMES)."""
    motion: str = "auto"
    """"planar": the planar firmware (y2, z2, theta2; the IMU's f_y, f_z, omega_x); "3d": the
    6-DOF firmware (all six IMU channels, a 6-DOF planner, the 6-DOF limiter and the full
    inverse kinematics, docs/HIL3D.md); "auto": "3d" for a planner that only exists in 6-DOF
    (fmpa3d, mpc3d), else "planar". ``aac hil`` on a 3-D scenario sets "3d"."""
    imu_max_age_s: float = 0.02
    """An IMU reading older than this is late (3 ms latency + 3 lost samples): the firmware
    coasts on the estimator's extrapolation (mode "coast", counter ``imu_coast``) up to
    ``imu_coast_s``."""
    imu_coast_s: float = 0.1
    """An IMU reading older than this is stale: the reference brakes to rest and holds (mode
    "hold"). Between ``imu_max_age_s`` and this the planner keeps running on the estimate
    extrapolated from the last reading, so that a short gap in the frames (lost frames, a
    stalled gateway) neither jolts the tray to rest nor restarts the planner. HIL, seeds 5-7,
    30 ms gaps at five points of the manoeuvre, mean mu_peak: horizontal 0.124 -> 0.036, wave
    0.230 -> 0.036 (no gap 0.033 / 0.036; docs/IMU.md "Gaps in the frames").
    ``imu_coast_s = imu_max_age_s`` switches coasting off; must be >= ``imu_max_age_s``."""
    imu_hold_s: float = 0.5
    """With a late IMU (older than ``imu_max_age_s``) the platform coasts, then holds, this
    long in all (the coast is part of it: the ramp's start does not move with
    ``imu_coast_s``), then ramps to neutral."""
    imu_resume_s: float = 0.6
    """When tracking resumes after a hold or ramp (the IMU was stale), the tray is eased from
    where it stands onto the planner's reference over this long [s]
    (``supervisor.ease_in_target``; meanwhile the planner runs on its own reference, the
    shadow limiter, as it always does under the supervisor; 0: the planner drives the tray
    directly from the first cycle)."""
    heartbeat_timeout_s: float = 0.35
    """A drive heartbeat older than this is lost (3.5 heartbeat periods of 100 ms)."""
    feedback_timeout_s: float = 0.05
    """A drive's TPDO1 older than this (in ACTIVE) is lost feedback."""
    enable_timeout_s: float = 2.0
    """The enable handshake must finish within this, else FAULT."""
    safe_state: str = "neutral"
    """After braking in FAULT: "neutral" (ramp to the neutral legs) or "hold"."""
    lag_compensation: bool = True
    """Invert the drives' second-order lag (drive_bandwidth_hz, drive_damping)."""
    lookahead_s: float | None = None
    """Prediction of the estimate from now [s]; None: half a cycle."""
    output_lead_s: float = 0.02
    """Lead [s] given to the leg setpoints on top of the lag inverse: the setpoint aims at the
    reference ``output_lead_s + drive_delay_s`` ahead (x + v d + a d^2 / 2), covering the delays
    downstream of the planner (the setpoint's cycle, CSP interpolation; the drives' transport
    delay is ``drive_delay_s``). 46 ms while the setpoints' jerk limit was 1000 m/s^3 (LegLimits):
    that lead made up for the lag of Ruckig's excursions from the command. HIL, 3DOF-FMPA, seeds
    3-6, horizontal / wave mean mu_peak with 20000 m/s^3: 0 ms 0.027 / 0.045, 10 ms 0.026 / 0.038,
    20 ms 0.026 / 0.032, 30 ms 0.029 / 0.028, 46 ms 0.038 / 0.036."""
    lead_acceleration_hz: float = 0.0
    """Second-order low-pass [Hz] on the legs' reference acceleration where the lag inverse and
    Ruckig use it (0: none, the default since the shelf below). The planner's acceleration is
    piecewise constant and changes every cycle; through the lag inverse (x'' / w_n^2,
    2 zeta / w_n x'') each change becomes a step of the setpoint's velocity, which with the old
    200-1000 m/s^3 setpoint jerk limits Ruckig had to clip (the legs lagged the reference by 4
    cycles); 5 Hz was the default then, and is the 6-DOF firmware's (lead_acceleration_3d_hz)."""
    lead_acceleration_shelf_hz: tuple[float, ...] = (2.0, 5.7)
    """(pole_hz, zero_hz) of a first-order shelf on the same acceleration (before the low-pass):
    the acceleration's term of the lag inverse is whole below pole_hz and pole / zero (0.35) of it
    above zero_hz (0 < pole < zero); ``()``: none. With the 5 Hz low-pass instead, the command the
    drives realised was 2.3x the reference at 3 Hz and 2.5x at 4 Hz (3.6x / 4.9x with 4 Hz, 0.5
    drives): the low-pass lags the term by 53 deg at 3 Hz, where the term is 1.7 times the
    reference (k_a w^2), and the planner's fast answers to a floor came out doubled. With the
    shelf 1.7x / 1.6x (docs/OUTPUT_STAGE.md)."""
    lead_jerk_hz: float = 0.0
    """Low-pass [Hz] of the legs' reference jerk (the rate of the low-passed acceleration above):
    with it the command adds the jerk's term of the output lead through the lag inverse, k_j times
    the jerk with k_j = d^3 / 6 + k_v d^2 / 2 + k_a d (d = output lead + drive delay,
    ``LagCompensator.jerk_gain``), which the second-order command x + k_v x' + k_a x'' leaves out
    (0: left out, the planar default)."""
    output_lead_3d_s: float | None = 0.01
    """output_lead_s of the 6-DOF firmware (None: output_lead_s); see lead_jerk_3d_hz. HIL, fmpa3d,
    seeds 3-6, mean mu_peak turn / lane-change / slalom / brake-in-turn: 5 ms 0.025 / 0.046 /
    0.020 / 0.086, 10 ms 0.026 / 0.044 / 0.022 / 0.086, 20 ms 0.032 / 0.045 / 0.026 / 0.085, 46 ms
    0.048 / 0.072 / 0.047 / 0.098 (46 ms with the old 1000 m/s^3: 0.048 / 0.068 / 0.039 / 0.099)."""
    lead_acceleration_3d_hz: float | None = 5.0
    """lead_acceleration_hz of the 6-DOF firmware (None: lead_acceleration_hz)."""
    lead_acceleration_shelf_3d_hz: tuple[float, ...] | None = ()
    """lead_acceleration_shelf_hz of the 6-DOF firmware (None: lead_acceleration_shelf_hz; the
    default ``()``: none, the output stage its figures in docs/HIL3D.md were measured with; the
    shelf in place of its 5 Hz low-pass cost brake-in-turn, docs/OUTPUT_STAGE.md)."""
    lead_jerk_3d_hz: float | None = None
    """lead_jerk_hz of the 6-DOF firmware (None: lead_jerk_hz). The 6-DOF planners' tilt runs into
    the tilt-rate limit (brake-in-turn) and reverses within 0.1 s (the lane change's end); behind
    the planar output stage (46 ms lead, 5 Hz acceleration low-pass, no jerk term, whose command
    over the reference is 1.5x at 1.5 Hz, 2x at 2 Hz) the tray overshot those corners (2.2 rad/s
    against the 1.5 rad/s limit; docs/HIL3D.md)."""
    tilt_rate_share_3d: float = 1.0
    """Share (0, 1] of ``[platform.limits] tilt_rate_max_rad_s`` the 6-DOF firmware's fmpa3d
    plans its tilt rate to (the limiter keeps the whole limit; mpc3d and washout plan with the
    whole limit). 0.87 while the setpoints' jerk limit was 1000 m/s^3 (LegLimits): the output
    stage then made the tray overshoot the corners of the planner's rate plateau, and the lower
    plateau left it room (HIL brake-in-turn, fmpa3d, seeds 5-12: mu_peak mean 0.129 at 1.0, 0.100
    at 0.87). With 20000 m/s^3 the stage follows the plateau and the headroom only slows the tilt:
    seeds 3-6, brake-in-turn 0.086 at 0.87, 0.043 at 1.0; turn, lane change, slalom the same
    within 1 % (docs/HIL3D.md, "Tilt-rate headroom"). The planar firmware does not read it; nor
    does ``aac simulate``."""
    output_band_hz: float = 1.5
    """Corner [Hz] above which the lag inverse and output lead fade out
    (``firmware_py.trajectory.BandLimitedInverse``; 0: no fading). Above the drives' bandwidth
    the inverse + lead amplified the reference's fast content (x12 at 8 Hz) the drives cannot
    follow: on rough floors, sills and vibration 3DOF-FMPA was worse than the flat tray."""
    output_band_passthrough: float = 0.0
    """Share (0..1) of the reference above output_band_hz passed to the legs (0: none)."""
    output_gate_hz: float = 3.0
    """Spectral gate (0: off, always faded): one gate for all legs on the largest leg reference's
    velocity content above this corner [Hz] (power tracked with a 0.1 s attack, 0.5 s release):
    below output_gate_speed_m_s[0] rms the full unfaded inverse + lead is used, above
    output_gate_speed_m_s[1] the faded one (linear between). HIL, 3DOF-FMPA, seed 0: it peaked at
    15.5 mm/s on horizontal (the onset) and 10.8 on the wave; on vibration:100 and sill:100 it rose
    to 64 and 67 mm/s."""
    output_gate_speed_m_s: tuple[float, float] = (0.016, 0.022)
    """Thresholds [m/s] of the spectral gate (see output_gate_hz)."""
    output_gate_speed_3d_m_s: tuple[float, float] | None = (0.03, 0.045)
    """The gate's thresholds for the 6-DOF firmware (None: output_gate_speed_m_s). Wider: the
    6-DOF planners' references carry more leg velocity above the gate's corner (their tilt-rate
    jitter, and rolling moves the legs faster), which closed the planar thresholds' gate for most
    of a turn and made the legs trail by about 110 ms (HIL lane change, fmpa3d, seed 5: 0.152 ->
    0.073 with docs/hil3d.toml, docs/HIL3D.md)."""
    drive_bandwidth_hz: float = 3.0
    """Natural frequency of the drives' closed position loop [Hz] (the lag the firmware inverts;
    ``aac identify`` measures it, docs/IDENTIFY.md)."""
    drive_damping: float = 0.7
    """Damping ratio of the drives' position loop."""
    drive_delay_s: float = 0.004
    """The drives' transport delay [s] (target taken at SYNC -> loop acting on it), led by the
    output lead."""
    drive_leg_bandwidth_hz: tuple[float, ...] = ()
    """Per-leg bandwidths [Hz] in leg order (6 values) replacing drive_bandwidth_hz; empty: all
    legs take drive_bandwidth_hz (``aac identify`` writes both)."""
    drive_leg_damping: tuple[float, ...] = ()
    """Per-leg damping ratios (6 values) replacing drive_damping; empty: drive_damping."""
    drive_leg_delay_s: tuple[float, ...] = ()
    """Per-leg transport delays [s] (6 values) replacing drive_delay_s; empty: drive_delay_s."""
    output_reference_drive: tuple[float, ...] = (3.0, 0.7, 0.004)
    """(bandwidth_hz, damping, delay_s) of the drive the output stage (output_lead_s,
    lead_acceleration_hz, output_band_hz and the gate) was calibrated for. Legs whose model
    differs get this drive's lag inverse and lead, and a drive equaliser on the targets sent
    (``firmware_py.trajectory.DriveEqualizer``: G_ref / G_leg, and a delay up to the longest of the
    legs' and the reference's): they move as the reference drive with that delay would. The
    delay beyond the reference's is added to the output lead (it was the estimator's look-ahead:
    identified 2 / 5 Hz drives with 20 ms, HIL wave seeds 101-102 worst 0.113 -> 0.038). ``()``: each leg's own
    model inverted and its delay led on the output (identified 5 Hz drives then passed the
    commands' fast content the 3 Hz drive filters out: HIL horizontal / wave mu_peak up to
    0.072 / 0.084, seed 100; docs/IDENTIFY.md). Drives equal to the reference are unchanged."""
    lead_adaptation: bool = True
    """Tracking-error correction: learn an extra output lead online from the measured TPDO1
    positions against the drive model's prediction, so drives faster or slower than the model
    move as the model would (``firmware_py.trajectory.LeadAdapter``)."""
    lead_adaptation_window_s: float = 1.0
    """Forgetting time [s] (of motion) of the least-squares estimate of the drives' shift."""
    lead_adaptation_bounds_s: tuple[float, float] = (-0.06, 0.08)
    """Range [s] of the learnt extra lead."""
    lead_adaptation_kappa: bool = False
    """Also learn the acceleration-gain correction kappa (a second regressor). Off: on the wave
    its early, noisy estimates cost more than it gained (4 Hz / 0.9: 0.064 with, 0.05 without)."""
    lead_cautious_scale: tuple[float, float] = (0.8, 0.3)
    """Scales of the velocity and acceleration gains of the lag inverse + lead used until the
    tracking-error correction has seen the drives move (then blended to the corrected model's
    over a quarter window). The model's own gains over-drive a drive faster or less damped than the
    model at the first onset (3 -> 4 Hz, damping 0.7 -> 0.5: mu_peak 0.099 at the onset of
    horizontal, seed 100; (0.9, 0.45) left 0.045-0.070 over seeds 101-103, (0.8, 0.3) 0.045-0.058
    at no cost on the wave), see docs/IDENTIFY.md. ``aac identify`` writes (1, 1): the model is
    measured. Without lead_adaptation the model's gains are used throughout."""
    r_imu_vehicle_m: tuple[float, ...] = (0.2, -0.1)
    """IMU mount point relative to the base centre, vehicle frame: (y, z) or (x, y, z) [m] (the
    planar firmware uses y, z; the HIL's default IMU sits there too: set yours)."""
    lever_arm_alpha_rate: bool = False
    """Carry the force RATE to the base centre with the alpha1' J r term too. Off: alpha1' is
    the filter's noisiest state (a third derivative of the pitch); through a 0.22 m lever arm it
    shook the planner's input prediction (HIL wave, 3DOF-FMPA, realistic IMU, seeds 100-102:
    mu_peak 0.043 / 0.033 / 0.046 with the term, 0.042 / 0.035 / 0.035 without). The force
    itself keeps its alpha1 and omega1^2 terms."""
    node_ids: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
    """CANopen node ids of the six legs, in leg order."""
    status_period_s: float = 0.1
    """FW_STATUS period [s] (its table cycle time)."""
    max_frames_per_cycle: int = 256
    """Bound on frames drained per cycle (a flood cannot stall the loop). 256 keeps up with ten
    times the bus's normal load (~160 frames per cycle at 200 Hz) while bounding the drain to
    well under a period; a smaller bound lets a flood back the queue up until the drives'
    feedback is late and the firmware goes safe (``aac faults`` shows both)."""
    stop_ramp_hz: float = 0.5
    """Natural frequency of the critically damped ramp to neutral (stop, stale IMU) [Hz]."""
    stop_timeout_s: float = 10.0
    """The context manager's exit waits at most this for the stop ramp."""
    fault_on_following_error: bool = True
    sync_when_configured: bool = True
    """Send SYNC in CONFIGURED so the drives report (no RPDO is sent)."""
    timing_capacity: int = 65536
    """Cycles kept in the stage-time ring."""
    imu: ImuParams = field(default_factory=ImuParams)
    drives: DriveBringupParams = field(default_factory=DriveBringupParams)
    """The ``[firmware.drives]`` section: the drives' bring-up (hal.drive_bringup)."""
    imu_bias: ImuBiasParams = field(default_factory=ImuBiasParams)
    """IMU offsets: bring-up calibration at standstill and ZUPT (firmware_py.imu_bias)."""
    supervisor: SupervisorParams = field(default_factory=SupervisorParams)
    """The ``[firmware.supervisor]`` section: the do-no-harm authority monitor
    (firmware_py.supervisor, docs/SUPERVISOR.md; planar and 6-DOF firmware)."""
    tone: ToneParams = field(default_factory=ToneParams)
    """The ``[firmware.tone]`` section: the steady-vibration canceller (firmware_py.tone,
    docs/TONE.md; planar firmware)."""

    def __post_init__(self) -> None:
        positive = ("rate_hz", "imu_max_age_s", "imu_hold_s", "heartbeat_timeout_s",
                    "feedback_timeout_s", "enable_timeout_s", "drive_bandwidth_hz",
                    "drive_damping", "status_period_s", "stop_ramp_hz", "stop_timeout_s")
        for name in positive:
            value = getattr(self, name)
            if not (is_finite_real(value) and value > 0):
                raise ValueError(f"firmware.{name} must be a finite number > 0, got {value!r}")
        r = self.imu_resume_s
        if not (is_finite_real(r) and r >= 0):
            raise ValueError(f"firmware.imu_resume_s must be a finite number >= 0, got {r!r}")
        c = self.imu_coast_s
        if not (is_finite_real(c) and c >= self.imu_max_age_s):
            raise ValueError("firmware.imu_coast_s must be a finite number >= imu_max_age_s "
                             f"({self.imu_max_age_s!r}), got {c!r}")
        for name in ("lead_adaptation_window_s",):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"firmware.{name} must be a finite number > 0, got {value!r}")
        if len(self.lead_cautious_scale) != 2 or not all(
                math.isfinite(v) and 0.0 <= v <= 1.5 for v in self.lead_cautious_scale):
            raise ValueError(f"firmware.lead_cautious_scale must be two numbers in [0, 1.5], "
                             f"got {self.lead_cautious_scale!r}")
        ref = self.output_reference_drive
        if ref and (len(ref) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                             and math.isfinite(v) for v in ref)
                    or not (ref[0] > 0 and ref[1] > 0 and 0 <= ref[2] <= 0.2)):
            raise ValueError(f"firmware.output_reference_drive must be empty or [bandwidth_hz > 0, "
                             f"damping > 0, delay_s in [0, 0.2]], got {ref!r}")
        lo, hi = self.lead_adaptation_bounds_s
        if not (math.isfinite(lo) and math.isfinite(hi) and -0.5 <= lo <= 0.0 <= hi <= 0.5):
            raise ValueError(f"firmware.lead_adaptation_bounds_s must be [lo, hi] with "
                             f"-0.5 <= lo <= 0 <= hi <= 0.5 s, got {self.lead_adaptation_bounds_s!r}")
        for name, low in (("drive_leg_bandwidth_hz", 0.0), ("drive_leg_damping", 0.0),
                          ("drive_leg_delay_s", None)):
            values = getattr(self, name)
            if values and (len(values) != 6 or not all(
                    isinstance(v, (int, float)) and math.isfinite(v)
                    and (v >= 0.0 if low is None else v > low) for v in values)):
                raise ValueError(f"firmware.{name} must be empty or 6 finite numbers "
                                 f"{'>= 0' if low is None else '> 0'}, got {values!r}")
        if not (math.isfinite(self.drive_delay_s) and 0.0 <= self.drive_delay_s <= 0.2):
            raise ValueError(f"firmware.drive_delay_s must lie in [0, 0.2] s, got {self.drive_delay_s!r}")
        if not (isinstance(self.tilt_rate_share_3d, (int, float)) and math.isfinite(self.tilt_rate_share_3d)
                and 0.0 < self.tilt_rate_share_3d <= 1.0):
            raise ValueError(f"firmware.tilt_rate_share_3d must lie in (0, 1], got {self.tilt_rate_share_3d!r}")
        for name in ("output_lead_s",) + (("lookahead_s",) if self.lookahead_s is not None else ()):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 0.5):
                raise ValueError(f"firmware.{name} must lie in [0, 0.5] s, got {value!r}")
        if self.output_lead_3d_s is not None and not (math.isfinite(self.output_lead_3d_s)
                                                      and 0.0 <= self.output_lead_3d_s <= 0.5):
            raise ValueError(f"firmware.output_lead_3d_s must lie in [0, 0.5] s, got {self.output_lead_3d_s!r}")
        for name in ("lead_acceleration_shelf_hz", "lead_acceleration_shelf_3d_hz"):
            shelf = getattr(self, name)
            if shelf is None and name.endswith("3d_hz"):
                continue
            if not (len(shelf) == 0 or (len(shelf) == 2 and all(isinstance(v, (int, float)) and math.isfinite(v)
                                                                   for v in shelf)
                                        and 0.0 < shelf[0] < shelf[1] < 0.5 * self.rate_hz)):
                raise ValueError(f"firmware.{name} must be [] or [pole_hz, zero_hz] with 0 < pole_hz < "
                                 f"zero_hz < {0.5 * self.rate_hz} (half the rate), got {list(shelf)!r}")
        for name in ("lead_acceleration_hz", "lead_jerk_hz", "lead_acceleration_3d_hz", "lead_jerk_3d_hz"):
            value = getattr(self, name)
            if value is None and name.endswith("3d_hz"):
                continue
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"firmware.{name} must be >= 0, got {value!r}")
        if not (math.isfinite(self.output_band_hz) and 0.0 <= self.output_band_hz < 0.5 * self.rate_hz):
            raise ValueError(f"firmware.output_band_hz must lie in [0, rate_hz / 2) Hz, "
                             f"got {self.output_band_hz!r}")
        if not (math.isfinite(self.output_band_passthrough) and 0.0 <= self.output_band_passthrough <= 1.0):
            raise ValueError(f"firmware.output_band_passthrough must lie in [0, 1], "
                             f"got {self.output_band_passthrough!r}")
        if not (math.isfinite(self.output_gate_hz) and 0.0 <= self.output_gate_hz < 0.5 * self.rate_hz):
            raise ValueError(f"firmware.output_gate_hz must lie in [0, rate_hz / 2) Hz, "
                             f"got {self.output_gate_hz!r}")
        for name in ("output_gate_speed_m_s", "output_gate_speed_3d_m_s"):
            gate = getattr(self, name)
            if gate is None and name.endswith("3d_m_s"):
                continue
            if len(gate) != 2 or not all(math.isfinite(v) for v in gate) or not 0.0 <= gate[0] < gate[1]:
                raise ValueError(f"firmware.{name} must be [lo, hi] m/s with 0 <= lo < hi, got {gate!r}")
        if self.safe_state not in ("neutral", "hold"):
            raise ValueError(f"firmware.safe_state must be 'neutral' or 'hold', got {self.safe_state!r}")
        if len(self.r_imu_vehicle_m) not in (2, 3) or not all(math.isfinite(v) for v in self.r_imu_vehicle_m):
            raise ValueError("firmware.r_imu_vehicle_m must be 2 (y, z) or 3 (x, y, z) finite numbers, "
                             f"got {self.r_imu_vehicle_m!r}")
        if len(self.node_ids) != 6 or len(set(self.node_ids)) != 6 \
                or not all(isinstance(n, int) and 1 <= n <= 127 for n in self.node_ids):
            raise ValueError(f"firmware.node_ids must be 6 distinct ids in 1..127, got {self.node_ids!r}")
        if self.drives.firmware_node_id in self.node_ids:
            raise ValueError(f"firmware.drives.firmware_node_id {self.drives.firmware_node_id} is "
                             f"also a drive's node id ({list(self.node_ids)})")
        for name in ("max_frames_per_cycle", "timing_capacity"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"firmware.{name} must be an integer >= 1, got {value!r}")
        if self.motion not in ("auto", "planar", "3d"):
            raise ValueError(f"firmware.motion must be 'auto', 'planar' or '3d', got {self.motion!r}")
        from .planners import PLANNER_NAMES
        from .planners3d import PLANNER3D_NAMES
        if self.is_3d:
            if self.planner not in PLANNER3D_NAMES:
                raise ValueError(f"firmware.planner {self.planner!r} has no 6-DOF form (firmware.motion "
                                 f"'3d'): choose one of {', '.join(PLANNER3D_NAMES)}")
        elif self.planner not in PLANNER_NAMES:
            hint = " (a 6-DOF planner: set firmware.motion = '3d')" if self.planner in PLANNER3D_NAMES else ""
            raise ValueError(f"firmware.planner {self.planner!r} unknown: choose one of "
                             f"{', '.join(PLANNER_NAMES)}{hint}")

    def output_lead_terms(self) -> tuple[float, float, float]:
        """(output lead [s], the acceleration's low-pass [Hz], the jerk's [Hz]) of the output stage
        of the form that runs: the 6-DOF firmware's ``*_3d`` values where set."""
        return (self.of_form(self.output_lead_s, self.output_lead_3d_s),
                self.of_form(self.lead_acceleration_hz, self.lead_acceleration_3d_hz),
                self.of_form(self.lead_jerk_hz, self.lead_jerk_3d_hz))

    def of_form(self, planar, value_3d):
        """The value of a key for the form that runs: the 6-DOF firmware's ``*_3d`` value where it
        runs and the value is set (not None), else the planar key's."""
        return value_3d if self.is_3d and value_3d is not None else planar

    def lead_acceleration_filter(self):
        """A factory of the output stage's filter on the legs' reference acceleration, for the form
        that runs: ``make() -> Biquad | BiquadChain`` (the shelf, then the second-order low-pass;
        each call a fresh filter), or None when neither is set. The firmware's legs and the
        supervisor's model of them (``TrayRealisation``) take theirs from here."""
        acc_hz = self.output_lead_terms()[1]
        shelf = self.of_form(self.lead_acceleration_shelf_hz, self.lead_acceleration_shelf_3d_hz)
        fs = self.rate_hz
        if not shelf and not acc_hz > 0.0:
            return None

        def make():
            parts = ([shelf1(shelf[0], shelf[1], fs)] if shelf else []) + \
                    ([lowpass2(min(acc_hz, 0.45 * fs), fs)] if acc_hz > 0.0 else [])
            return parts[0] if len(parts) == 1 else BiquadChain(*parts)
        return make

    @property
    def is_3d(self) -> bool:
        """Whether the 6-DOF firmware runs (see ``motion``)."""
        if self.motion == "auto":
            from .planners import PLANNER_NAMES
            from .planners3d import PLANNER3D_NAMES
            return self.planner not in PLANNER_NAMES and self.planner in PLANNER3D_NAMES
        return self.motion == "3d"

    @property
    def r_imu_vehicle_3d_m(self) -> tuple[float, float, float]:
        """The IMU's mount point (x, y, z) [m] (x = 0 when only (y, z) is given)."""
        r = tuple(float(v) for v in self.r_imu_vehicle_m)
        return r if len(r) == 3 else (0.0,) + r

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def drive_models(self) -> list[tuple[float, float, float]]:
        """(bandwidth_hz, damping, delay_s) of each of the six legs' drives."""
        return [(self.drive_leg_bandwidth_hz[i] if self.drive_leg_bandwidth_hz else self.drive_bandwidth_hz,
                 self.drive_leg_damping[i] if self.drive_leg_damping else self.drive_damping,
                 self.drive_leg_delay_s[i] if self.drive_leg_delay_s else self.drive_delay_s)
                for i in range(6)]

    @property
    def effective_lookahead_s(self) -> float:
        if self.lookahead_s is not None:
            return float(self.lookahead_s)
        return 0.5 / self.rate_hz


@dataclass(frozen=True)
class FirmwareConfig:
    """Everything the firmware needs; :meth:`from_config` reads a ``tools.config.Config``."""

    firmware: FirmwareParams = field(default_factory=FirmwareParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    actuator: LegLimits = field(default_factory=LegLimits)
    planner: PlannerParams = field(default_factory=PlannerParams)
    cost: CostParams = field(default_factory=CostParams)
    model: ObjectParams = field(default_factory=ObjectParams)
    limits: PlatformLimits = field(default_factory=PlatformLimits)
    geometry: GeometryParams = field(default_factory=GeometryParams)
    leg_rate_max_m_s: float = 0.5
    model3d: Object3DParams | None = None
    """The 3-D object (None: the planar object's 3-D form, Object3DParams.from_planar)."""
    limits3d: Platform3DLimits | None = None
    """The 6-DOF limits (None: the planar limits' 6-DOF form, Platform3DLimits.from_planar)."""
    fmpa3d: Fmpa3DParams = field(default_factory=Fmpa3DParams)
    mpc3d: Mpc3DParams = field(default_factory=Mpc3DParams)

    @classmethod
    def from_config(cls, config: Any) -> "FirmwareConfig":
        """From a tools.config.Config-like object (missing sections take their defaults)."""
        if config is None:
            return cls()
        if isinstance(config, FirmwareConfig):
            return config
        platform = getattr(config, "platform", None)
        model = config.model_params() if hasattr(config, "model_params") else ObjectParams()
        return cls(
            firmware=getattr(config, "firmware", None) or FirmwareParams(),
            estimator=getattr(config, "estimator", None) or EstimatorParams(),
            actuator=getattr(config, "actuator", None) or LegLimits(),
            planner=getattr(config, "planner", None) or PlannerParams(),
            cost=getattr(config, "cost", None) or CostParams(),
            model=model,
            limits=getattr(platform, "limits", None) or PlatformLimits(),
            geometry=getattr(platform, "geometry", None) or GeometryParams(),
            leg_rate_max_m_s=getattr(platform, "leg_rate_max_m_s", 0.5),
            model3d=config.model3d_params() if hasattr(config, "model3d_params") else None,
            limits3d=config.limits3d() if hasattr(config, "limits3d") else None,
            fmpa3d=getattr(getattr(config, "planner", None), "fmpa3d", None) or Fmpa3DParams(),
            mpc3d=getattr(getattr(config, "planner", None), "mpc3d", None) or Mpc3DParams())

    def object3d(self) -> Object3DParams:
        return self.model3d if self.model3d is not None else Object3DParams.from_planar(self.model)

    def platform3d_limits(self) -> Platform3DLimits:
        return self.limits3d if self.limits3d is not None else Platform3DLimits.from_planar(self.limits)


# ---------------------------------------------------------------------------------------------
# The firmware
# ---------------------------------------------------------------------------------------------

class CycleReport(NamedTuple):
    """What one cycle did.

    mode: "unconfigured", "configured", "activating", "track", "coast" (tracking on the
    extrapolated estimate through a short IMU gap), "hold" (stale IMU, reference braked),
    "ramp" (stale IMU, ramp to neutral), "stopping", "safe" (FAULT motion),
    "finalized". setpoint_m: the leg positions sent this cycle (None if no RPDO was sent).
    reference_q2: the planar reference (y2, z2, theta2) (None outside ACTIVE).
    """

    t_s: float
    state: FirmwareState
    mode: str
    fault_code: int
    imu_fresh: bool
    frames: int
    setpoint_m: np.ndarray | None
    reference_q2: tuple[float, float, float] | None
    compute_us: float


class Firmware:
    """The compensation firmware on ``bus`` with ``clock`` (see the module docstring).

    ``config``: a tools.config.Config (sections firmware, estimator, actuator, planner, cost,
    platform, object/world), a :class:`FirmwareConfig`, or None (all defaults).
    """

    def __init__(self, config: Any, bus: can.BusABC, clock: Any, *, codec: Codec | None = None,
                 sdo_session: SdoSession | None = None):
        cfg = FirmwareConfig.from_config(config)
        self.config = cfg
        p = self.params = cfg.firmware
        self.bus = bus
        self.clock = clock
        if codec is None:  # the message table of the configured node ids and IMU address
            default_table = (tuple(p.node_ids) == DEFAULT_DRIVE_NODES
                             and p.drives.firmware_node_id == DriveBringupParams().firmware_node_id
                             and p.imu.source_address == DEFAULT_IMU_SOURCE_ADDRESS)
            codec = DEFAULT_CODEC if default_table else self._configured_codec()
        self.codec = codec
        self.dt_s = p.period_s
        self.lookahead_s = p.effective_lookahead_s
        self.geometry = StewartGeometry.from_params(cfg.geometry)
        self.neutral_legs = inverse_kinematics(self.geometry, neutral_pose(self.geometry))
        self.dispatcher = FrameDispatcher(bus, clock, codec, p.max_frames_per_cycle)
        self.imu = ImuSource(self.dispatcher, clock, p.imu)
        self._imu_assumed_latency_s = float(p.imu.assumed_latency_s)
        d = p.drives
        self.actuators = ActuatorArray(
            bus, p.node_ids, clock,
            ActuatorParams(heartbeat_timeout_s=p.heartbeat_timeout_s,
                           feedback_timeout_s=p.feedback_timeout_s,
                           following_window_m=d.following_error_window_m,
                           following_window_timeout_s=max(d.following_error_timeout_ms, 1) * 1e-3,
                           firmware_heartbeat_period_s=d.firmware_heartbeat_ms * 1e-3),
            codec, stroke_m=(self.geometry.leg_min_m, self.geometry.leg_max_m))
        # drive bring-up over SDO (None: no SDO link, e.g. scripted test drives: skipped; the
        # safe-first-motion checks run in every case)
        self.sdo_session = sdo_session
        self.bringup = DriveBringup(d, p.node_ids, (self.geometry.leg_min_m, self.geometry.leg_max_m),
                                    p.period_s)
        self.sequencer: BringupSequencer | None = None
        self._tpdo_layouts: dict[int, tuple[int, int, int]] = {}
        self._t_enable = math.nan
        self.dispatcher.attach(self.actuators)
        self.imu_bias = ImuBiasEstimator(p.imu_bias, cfg.model.g, cfg.estimator.sample_rate_hz)
        self.is_3d = p.is_3d
        if self.is_3d:
            # the 6-DOF firmware: the same stages on all six IMU channels and six coordinates
            self.model3d = cfg.object3d()
            limits3d = cfg.platform3d_limits()
            self.estimator = VehicleMotionEstimator3D(cfg.estimator)
            # fmpa3d plans within a share of the tilt-rate limit: headroom for the output stage
            planner_limits3d = limits3d if p.planner != "fmpa3d" else dataclasses.replace(
                limits3d, tilt_rate_max_rad_s=p.tilt_rate_share_3d * limits3d.tilt_rate_max_rad_s)
            self.planner = make_planner3d(p.planner, self.model3d, planner_limits3d, cfg.planner.washout,
                                          cfg.fmpa3d, cfg.mpc3d, self.geometry, cfg.leg_rate_max_m_s)
            self.kin = LegKinematics6(self.geometry)
            self.limiter = ScalarPlatform3DLimiter(
                limits3d, ScalarLegChecker3D(self.geometry, cfg.leg_rate_max_m_s, limits3d.leg_margin_m))
            self._qdd_max = self.limiter._acc_max
            self._contact3 = contact_vehicle3_scalar_fn(self.model3d)
            self._r_imu3 = p.r_imu_vehicle_3d_m
        else:
            self.estimator = VehicleMotionEstimator(cfg.estimator)
            self.planner = make_planner(p.planner, cfg.planner, cfg.model, cfg.cost, cfg.limits,
                                        self.geometry, cfg.leg_rate_max_m_s)
            self.kin = PlanarLegKinematics(self.geometry)
            self.limiter = ScalarPlatformLimiter(
                cfg.limits, PlanarLegChecker(self.geometry, cfg.leg_rate_max_m_s, cfg.limits.leg_margin_m),
                translates=self.planner.translates)
            self._qdd_max = self.limiter.qdd_max
        self.planner.reset(self.dt_s)
        self.setpoints = SetpointGenerator(cfg.actuator, self.dt_s, 6)
        self.lag = LagCompensator(p.drive_bandwidth_hz, p.drive_damping)
        # the lag inverse of the reference drive, and the equaliser making each leg move like it
        # with the longest of the legs' and the reference's delays (None: every leg is the
        # reference, or output_reference_drive = (): each leg's own model); the delay beyond the
        # reference's is led on the output with the rest (it was the estimator's look-ahead:
        # identified 20 ms drives, wave 0.113 -> 0.038, docs/IDENTIFY.md)
        lead_s, _, jerk_hz = p.output_lead_terms()   # the planar or the 6-DOF firmware's
        ref = tuple(p.output_reference_drive) if p.lag_compensation else ()
        models = p.drive_models()
        delay_shift = 0.0
        if ref:
            delay_common = max(ref[2], max(d for _, _, d in models))
            delay_shift = delay_common - ref[2]
            models_eq = [(f, z, delay_common - d) for f, z, d in models]
            self.lags = [LagCompensator(ref[0], ref[1], lead_s + ref[2] + delay_shift) for _ in models]
        else:
            self.lags = [LagCompensator(f, z, lead_s + d) for f, z, d in models]
        self.delay_shift_s = delay_shift
        eq = DriveEqualizer(models_eq, ref[:2], p.rate_hz,
                            (cfg.actuator.length_min_m, cfg.actuator.length_max_m)) if ref else None
        self.equalizer = eq if eq is not None and eq.active else None
        self.lead_adapter = (LeadAdapter(self.dt_s, p.lead_adaptation_window_s,
                                         p.lead_adaptation_bounds_s) if p.lead_adaptation else None)
        self.drive_predictor = DrivePredictor(p.drive_models(), self.dt_s) if p.lead_adaptation else None
        self._predicting = False  # the predictor follows the targets sent since the last reset
        self._lead_applied = (0.0, 0.0)   # the learnt (tau [s], kappa [s^2]) the last commands carried
        self.band_inverse = BandLimitedInverse(p.output_band_hz, p.rate_hz, p.output_band_passthrough,
                                               p.output_gate_hz,
                                               tuple(p.of_form(p.output_gate_speed_m_s, p.output_gate_speed_3d_m_s)))
        make_acc_filter = p.lead_acceleration_filter()
        self._lead_filters = [make_acc_filter() for _ in range(6)] if make_acc_filter is not None else None
        self.safe_stop = LegSafeStop(self.setpoints, self.neutral_legs, p.safe_state)
        self.lifecycle = Lifecycle()
        self.model = cfg.model
        self._r_y, self._r_z = (float(v) for v in p.r_imu_vehicle_m[-2:])
        self._lever_alpha_rate = bool(p.lever_arm_alpha_rate)
        # preallocated work lists (no per-cycle array allocation on the kinematics path)
        self._legs = [0.0] * 6
        self._leg_v = [0.0] * 6
        self._leg_a = [0.0] * 6
        self._u_l = [0.0] * 6
        self._u_v = [0.0] * 6
        self._qdd = np.zeros(6 if self.is_3d else 3)
        # per leg: inverse lag of the reference d ahead (d = output lead + the drive's delay):
        # x(t+d) + k_v x'(t+d) + k_a x''(t+d), to second order (LagCompensator.feedforward_gains)
        gains = [lag.feedforward_gains(p.lag_compensation) for lag in self.lags]
        self._k_v_legs = [g[0] for g in gains]
        self._k_a_legs = [g[1] for g in gains]
        # the jerk's term of the lead (lead_jerk_hz): k_j, the jerk's low-pass, the last acceleration
        self._k_j_legs = [lag.jerk_gain(p.lag_compensation) for lag in self.lags] if jerk_hz > 0 else None
        self._jerk_filters = ([lowpass2(min(jerk_hz, 0.45 * p.rate_hz), p.rate_hz) for _ in range(6)]
                              if jerk_hz > 0 else None)
        self._a_prev = [None] * 6
        self._k_v = self._k_v_legs[0]   # (kept for readers of the common gains)
        self._k_a = self._k_a_legs[0]
        # do-no-harm supervisor: the planner runs on its own reference (the shadow limiter,
        # 3 or 6 coordinates); the limiter below tracks k times it (firmware_py.supervisor)
        sp = p.supervisor
        self.supervisor = None
        self.fast_supervisor = None
        self.band_split = None
        self.shadow_limiter = None
        self.realisation = None
        self.measured_error = None
        supervised = sp.supervises(p.planner)
        if supervised or p.imu_resume_s > 0.0:   # the eased restart needs the shadow too
            if self.is_3d:
                self.shadow_limiter = ScalarPlatform3DLimiter(limits3d, self.limiter.leg_checker)
            else:
                self.shadow_limiter = ScalarPlatformLimiter(cfg.limits, self.limiter.leg_checker,
                                                            translates=self.planner.translates)
        if supervised:
            self.supervisor = AuthoritySupervisor(sp, self.dt_s)
            if self.is_3d:
                self._contact3_forces = contact_outputs3_scalar_fn(self.model3d)
            if sp.split_hz > 0.0:   # authority per band: the fast band's own supervisor
                self.fast_supervisor = AuthoritySupervisor(fast_band_params(sp), self.dt_s)
                self.band_split = BandSplit(6 if self.is_3d else 3, sp.split_hz, p.rate_hz)
            if sp.realise_drives:
                drive = ref[:2] if ref else models[0][:2]
                self.realisation = TrayRealisation(
                    self._qdd.shape[0], p.rate_hz, p.output_band_hz, p.output_band_passthrough, self._k_v, self._k_a,
                    drive[0], drive[1], lead_s + (ref[2] if ref else models[0][2]),
                    make_acc_filter)   # the output stage of the form that runs
            if sp.measured_error_gain > 0.0 and self.drive_predictor is not None:
                # legs -> pose rows of the Jacobian's inverse at neutral, in the firmware's pose order
                legs_to_pose = np.linalg.pinv(jacobian(self.geometry, neutral_pose(self.geometry)))
                rows = legs_to_pose if self.is_3d else legs_to_pose[1:4]   # (y, z, rx) planar
                self.measured_error = MeasuredRealisationError(rows.tolist(), self.dt_s, sp.measured_error_hz)
        self._sup_gate = 1.0
        # the steady-vibration canceller (planar firmware): the legs' Jacobian at home for a
        # tray translation, the object model's flat-tray forces (linear: no omega^2 term)
        self.tone = None
        if p.tone.runs_with(p.planner) and not self.is_3d:
            zero = [0.0] * 3
            jac = []
            for unit in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)):
                legs0, rates, acc0 = [0.0] * 6, [0.0] * 6, [0.0] * 6
                self.kin.full(zero, list(unit), zero, legs0, rates, acc0)
                jac.append(rates)
            contact = contact_vehicle_scalar_fn(cfg.model)

            def flat_tray_forces(f_y, f_z, alpha1):
                out = contact(f_y, f_z, 0.0, alpha1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                return out[0], out[1]

            self._contact_flat = contact
            self.tone = ToneCanceller(p.tone, self.dt_s, jac, p.drive_models(), flat_tray_forces,
                                      (self._r_y, self._r_z), cfg.actuator.v_max_m_s, cfg.model.g)
        self._wn_stop = 2.0 * math.pi * p.stop_ramp_hz
        # timing ring: rows = STAGES + total, microseconds
        self._times = np.zeros((len(STAGES) + 1, p.timing_capacity))
        self._n_timed = 0
        # state
        self._mode = "unconfigured"
        self._activating = False
        self._t_activate = math.nan
        self._stop_requested = False
        self._stop_final = False
        self._t_stale_since: float | None = None
        self._t_late_since: float | None = None   # first cycle of the current coast
        self._resume: tuple[float, list, list] | None = None   # a restart being eased in: (time, q, qd)
        self._was_tracking = False
        self._last_estimate = None
        self._last_f_base = (0.0, 0.0)
        self._t_next_status = -math.inf
        self.fault_code = FaultCode.NONE
        self.fault_node: int | None = None
        self.fault_reason = ""
        self.last_exception: BaseException | None = None
        self.cycles = 0
        self.overruns = 0
        self.skipped_deadlines = 0
        self.stale_cycles = 0
        self.coast_cycles = 0
        self._coasting = False
        self.imu_out_of_order = 0
        self.planner_errors = 0
        self.cycle_exceptions = 0
        self.status_frames = 0
        self.faults = 0
        self._backlog_cycles = 0   # consecutive cycles whose drain hit max_frames_per_cycle
        self.backlog_cycles = 0

    # ------------------------------------------------------------------ lifecycle
    @property
    def state(self) -> FirmwareState:
        return self.lifecycle.state

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def activating(self) -> bool:
        return self._activating

    @property
    def bring_up_ready(self) -> bool:
        """The IMU's bring-up calibration is no longer pending (done, failed or disabled)."""
        return self.imu_bias.status != CalibrationStatus.CALIBRATING

    @property
    def stopping(self) -> bool:
        """A requested stop has not finished yet."""
        return self._stop_requested

    def configure(self) -> None:
        """UNCONFIGURED -> CONFIGURED: from now on sensors are read, no commands.

        With an SDO link: NMT reset communication; each drive is brought up (hal.drive_bringup)
        once its boot-up message arrives, then started (NMT start) -- in the cycles that follow,
        before any command. Without one: NMT start at once."""
        now = self.clock.now()
        self.lifecycle.transition(FirmwareState.CONFIGURED, now, "configure")
        if self.sdo_session is None:
            self.actuators.start()
        else:
            self.sequencer = BringupSequencer(self.bringup, self.actuators, self.sdo_session,
                                              self.clock)
            self.sequencer.start(now)
        self._mode = "configured"

    @property
    def bringup_complete(self) -> bool:
        """Every drive has been configured, checked and started (or there is no SDO link)."""
        return self.sequencer is None or self.sequencer.complete

    def _bringup_cycle(self, now: float) -> None:
        """One step of the drives' bring-up (hal.drive_bringup.BringupSequencer); a refusal or
        a missing drive is a fault naming it."""
        try:
            reports = self.sequencer.step(now)
        except DriveBringupError as exc:
            self._enter_fault(FaultCode.DRIVES_REFUSED, exc.node, str(exc), now)
            return
        except DrivesMissing as exc:
            self._enter_fault(FaultCode.DRIVES_MISSING, exc.nodes[0] if exc.nodes else None,
                              str(exc), now)
            return
        d = self.params.drives
        for report in reports:
            # derived from the drive's producer time, never below heartbeat_timeout_s
            self.actuators.set_heartbeat_timeout(report.node, max(
                self.params.heartbeat_timeout_s,
                d.heartbeat_timeout_factor * report.heartbeat_producer_ms * 1e-3))
            if report.tpdo_layout != TpdoLayout.standard():  # decode TPDO1 as it is mapped
                self._tpdo_layouts[report.node] = tuple(report.tpdo_layout)
                self._use_codec(self._configured_codec(self._tpdo_layouts))

    def _configured_codec(self, tpdo1_layouts: dict | None = None) -> Codec:
        """The message table of the configured drive and firmware node ids, IMU source address
        and (once read at bring-up) the drives' TPDO1 layouts."""
        p = self.params
        return Codec(build_table(drive_nodes=p.node_ids, firmware_node_id=p.drives.firmware_node_id,
                                 imu_source_address=p.imu.source_address,
                                 tpdo1_layouts=tpdo1_layouts))

    def _use_codec(self, codec: Codec) -> None:
        self.codec = codec
        self.dispatcher.codec = codec
        self.actuators.codec = codec

    def activate(self) -> None:
        """Start the enable handshake; the state becomes ACTIVE when all drives are enabled."""
        if self.state is not FirmwareState.CONFIGURED:
            raise LifecycleError(f"activate() needs CONFIGURED, the firmware is {self.state.name}")
        if self._activating:
            return
        status = self.imu_bias.end_bring_up()
        if status == CalibrationStatus.GRAVITY_MISMATCH:
            f = self.imu_bias.mean_force_at_calibration
            self._enter_fault(FaultCode.IMU_MOUNT, None, (
                "IMU gravity check failed at bring-up: the standstill force (vehicle frame, "
                f"mount {self.params.imu.axes!r}) is ({f[0]:.2f}, {f[1]:.2f}, {f[2]:.2f}) m/s^2, "
                f"{self.imu_bias.gravity_error_m_s2:.2f} m/s^2 from the expected gravity: "
                "check firmware.imu.axes"), self.clock.now())
            return
        self._activating = True
        self._t_activate = self.clock.now()
        self._t_enable = math.nan  # the enable handshake starts once the first motion is safe
        self._stop_requested = False
        self._mode = "activating"

    def request_stop(self) -> None:
        """Ramp gently to neutral within every limit, then disable the drives (-> CONFIGURED).

        Outside ACTIVE: an activation is abandoned and the drives are disabled at once; in FAULT
        the safe motion goes on to neutral and the drives are disabled once it is there.
        """
        state = self.state
        if state is FirmwareState.ACTIVE:
            self._stop_requested = True
            self._stop_final = False
        elif state is FirmwareState.FAULT:
            self.safe_stop.safe_state = "neutral"
            if self.safe_stop.phase == "holding":
                self.safe_stop.phase = "braking"
            self._stop_requested = True
        else:
            self._activating = False
            if state is FirmwareState.CONFIGURED:
                self._mode = "configured"
            if self.actuators.mode != DriveMode.IDLE:
                self.actuators.disable()

    def shutdown(self) -> None:
        """Disable the drives and go to FINALIZED (terminal)."""
        if self.state is FirmwareState.FINALIZED:
            return
        self.actuators.disable()
        self._activating = False
        self._stop_requested = False
        self.lifecycle.transition(FirmwareState.FINALIZED, self.clock.now(), "shutdown")
        self._mode = "finalized"

    def recover(self) -> None:
        """FAULT -> CONFIGURED: drives disabled, latched EMCYs forgotten; activate() again."""
        if self.state is not FirmwareState.FAULT:
            raise LifecycleError(f"recover() needs FAULT, the firmware is {self.state.name}")
        self.actuators.disable()
        self.actuators.clear_faults()
        self.lifecycle.transition(FirmwareState.CONFIGURED, self.clock.now(), "recover")
        self.fault_code, self.fault_node, self.fault_reason = FaultCode.NONE, None, ""
        self._stop_requested = False
        self._mode = "configured"

    def _enter_fault(self, code: int, node: int | None, reason: str, now: float) -> None:
        self.faults += 1
        self._predicting = False
        self.fault_code, self.fault_node = code, node
        self.fault_reason = reason or FaultCode.NAMES.get(code, str(code))
        was_active = self.state is FirmwareState.ACTIVE
        self.lifecycle.transition(FirmwareState.FAULT, now, self.fault_reason)
        self._activating = False
        self._stop_requested = False
        self._mode = "safe"
        if was_active and self.setpoints.is_initialised:
            self.actuators.keep_enabled()
            self.safe_stop.safe_state = self.params.safe_state
            self.safe_stop.start()
        else:
            self.actuators.disable()

    @contextlib.contextmanager
    def running(self, on_cycle: Callable | None = None) -> Iterator["Firmware"]:
        """``with firmware.running():`` -- on any exit (exception, KeyboardInterrupt) request the
        safe stop, run it at the loop rate for at most ``stop_timeout_s``, then disable the drives
        and finalize (ODrive style: the axes go idle whatever happened)."""
        try:
            yield self
        finally:
            self.safe_shutdown(on_cycle=on_cycle)

    def safe_shutdown(self, on_cycle: Callable | None = None) -> None:
        """Stop gently if moving (bounded by stop_timeout_s), then disable and finalize."""
        try:
            if self.state in (FirmwareState.ACTIVE, FirmwareState.FAULT) and self.setpoints.is_initialised:
                self.request_stop()
                t_end = self.clock.now() + self.params.stop_timeout_s
                run_fixed_rate(self, self.clock, self.dt_s, until=lambda fw: (
                    fw._stop_finished(t_end)), on_cycle=on_cycle)
        finally:
            try:
                self.actuators.disable()
            finally:
                if self.state is not FirmwareState.FINALIZED:
                    self.lifecycle.transition(FirmwareState.FINALIZED, self.clock.now(), "safe shutdown")
                self._mode = "finalized"

    def _stop_finished(self, t_end: float) -> bool:
        """safe_shutdown's loop condition. A fault during the stop ramp clears the stop request
        (``_enter_fault``); without a new request the loop would end at once and disable the
        drives mid-motion, so the stop is requested again: the fault's safe motion (brake
        within the jerk limit, then ramp) goes on to neutral."""
        if self.clock.now() >= t_end:
            return True
        if self.state is FirmwareState.FAULT and not self._stop_requested \
                and self.setpoints.is_initialised and self.actuators.mode != DriveMode.DISABLE:
            self.request_stop()
        return not self._stop_requested

    # ------------------------------------------------------------------ the cycle
    def record_overrun(self, skipped: int = 0) -> None:
        """Called by the loop when a cycle missed its deadline (``skipped`` deadlines dropped)."""
        self.overruns += 1
        self.skipped_deadlines += skipped

    def cycle(self) -> CycleReport:
        """One non-blocking read -> update -> write at ``clock.now()``."""
        perf = time.perf_counter_ns
        t0 = perf()
        now = self.clock.now()
        state = self.lifecycle.state
        frames = self.dispatcher.poll()
        # A drain that hit its bound left frames queued: the frames taken now may have waited
        # up to about that many cycles, but are stamped with now (the drain time), so their age
        # is unknown by that much. _estimate and _active_cycle add it to the ages they check.
        if frames >= self.dispatcher.max_frames:
            self._backlog_cycles += 1
            self.backlog_cycles += 1
        else:
            self._backlog_cycles = 0
        t1 = perf()
        fresh = self._estimate(now)
        t2 = perf()
        setpoint = None
        reference = None
        tk = [t2, t2, t2]  # end of plan, kinematics, trajectory
        if state is FirmwareState.ACTIVE:
            try:
                setpoint, reference = self._active_cycle(now, fresh, tk)
            except Exception as exc:  # noqa: BLE001 - a bug must end in the safe state
                self.cycle_exceptions += 1
                self.last_exception = exc
                self._enter_fault(FaultCode.INTERNAL, None, f"{type(exc).__name__}: {exc}", now)
                tk = [perf()] * 3
        elif state is FirmwareState.CONFIGURED:
            if self._activating:
                self._activation_cycle(now)
            else:
                if not self.bringup_complete:
                    self._bringup_cycle(now)
                if self.params.sync_when_configured and self.state is FirmwareState.CONFIGURED:
                    self.actuators.sync()
            tk = [perf()] * 3
        elif state is FirmwareState.FAULT:
            setpoint = self._fault_cycle(now)
            tk = [perf()] * 3
        if state is not FirmwareState.UNCONFIGURED and state is not FirmwareState.FINALIZED:
            if now >= self._t_next_status:
                self._send_status(now, fresh)
            self.actuators.produce_heartbeat(now)
        t6 = perf()
        self.cycles += 1
        j = self._n_timed % self._times.shape[1]
        times = self._times
        times[0, j] = (t1 - t0) * 1e-3
        times[1, j] = (t2 - t1) * 1e-3
        times[2, j] = (tk[0] - t2) * 1e-3
        times[3, j] = (tk[1] - tk[0]) * 1e-3
        times[4, j] = (tk[2] - tk[1]) * 1e-3
        times[5, j] = (t6 - tk[2]) * 1e-3
        total = (t6 - t0) * 1e-3
        times[6, j] = total
        self._n_timed += 1
        return CycleReport(now, self.lifecycle.state, self._mode, self.fault_code, fresh, frames,
                           setpoint, reference, total)

    def _estimate(self, now: float) -> bool:
        """Fuse new IMU readings; True when an estimate for now + lookahead is available: from a
        reading at most ``imu_max_age_s`` old, or (``self._coasting``) extrapolated from one at
        most ``imu_coast_s`` old."""
        est = self.estimator
        bias = self.imu_bias
        if self.imu.has_new():
            for r in self.imu.take_new():
                if est.is_initialised and r.t_sample_s < est.t_filter_s:
                    self.imu_out_of_order += 1
                    continue
                f3, w3 = r.f_imu_vehicle_3d, r.omega_vehicle_3d
                was_calibrated = bias.calibrated
                bias.update(r.t_sample_s, f3, w3)
                if not bias.usable:
                    continue
                fc, wc = bias.correct(f3, w3)
                if self.is_3d:
                    if bias.calibrated and not was_calibrated:
                        est.shift([fc[i] - f3[i] for i in range(3)], [wc[i] - w3[i] for i in range(3)])
                    est.update(r.t_sample_s, fc, wc)
                    continue
                if bias.calibrated and not was_calibrated:
                    # the correction starts now: move the filter onto the corrected readings
                    est.shift(fc[1] - f3[1], fc[2] - f3[2], wc[0] - w3[0])
                est.update(r.t_sample_s, (fc[1], fc[2]), wc[0])
                if self.tone is not None:
                    self.tone.push_imu(r.t_sample_s, fc[1], fc[2], wc[0])
        latest = self.imu.latest
        fresh = False
        self._coasting = False
        if latest is not None and est.is_initialised and bias.usable:
            t_age = now + self._backlog_cycles * self.dt_s
            # a unit whose frames say it measures with more latency than assumed is not late for
            # that: its readings are as old as it is slow (capped, see IMU_LATENCY_EXCESS_MAX_S)
            excess = latest.t_received_s - latest.t_sample_s - self._imu_assumed_latency_s
            if excess > 0.0:
                t_age -= excess if excess < self.IMU_LATENCY_EXCESS_MAX_S else self.IMU_LATENCY_EXCESS_MAX_S
            if not latest.is_stale(t_age, self.params.imu_max_age_s):
                fresh = True
            elif not latest.is_stale(t_age, self.params.imu_coast_s):
                fresh = self._coasting = True
                self.coast_cycles += self.lifecycle.state is FirmwareState.ACTIVE
        if fresh and self.is_3d:
            t_pred = max(now + self.lookahead_s, est.t_filter_s)
            e = est.estimate_at(t_pred)
            self._last_estimate = e
            # carried from the IMU to the base centre (rigid body: alpha x r + omega x (omega x r))
            w3, a3 = e.omega1_rad_s.tolist(), e.alpha1_rad_s2.tolist()
            self._last_f_base = base_specific_force3_scalar(e.f_imu_vehicle.tolist(), w3, a3, self._r_imu3)
            # its rate (alpha1' only with lever_arm_alpha_rate, as for the planar firmware)
            self._last_f_base_rate = base_specific_force3_rate_scalar(
                e.f_imu_rate_vehicle.tolist(), w3, a3,
                e.alpha1_rate_rad_s3.tolist() if self._lever_alpha_rate else (0.0, 0.0, 0.0), self._r_imu3)
        elif fresh:
            t_pred = now + self.lookahead_s
            if t_pred < est.t_filter_s:
                t_pred = est.t_filter_s
            e = est.estimate_at(t_pred)
            self._last_estimate = e
            # carry to the base centre: f_O = f_P - (alpha1 J r - omega1^2 r), J r = (-r_z, r_y)
            # (model.base_specific_force, inlined on floats; its rate likewise)
            ry, rz = self._r_y, self._r_z
            w, a, da = e.omega1_rad_s, e.alpha1_rad_s2, e.alpha1_rate_rad_s3
            f = e.f_imu_vehicle
            df = e.f_imu_rate_vehicle
            w2 = w * w
            self._last_f_base = (float(f[0]) - (-a * rz - w2 * ry), float(f[1]) - (a * ry - w2 * rz))
            if not self._lever_alpha_rate:
                da = 0.0   # see FirmwareParams.lever_arm_alpha_rate
            self._last_f_base_rate = (float(df[0]) - (-da * rz - 2.0 * w * a * ry),
                                      float(df[1]) - (da * ry - 2.0 * w * a * rz))
        else:
            self.stale_cycles += self.lifecycle.state is not FirmwareState.UNCONFIGURED
        return fresh

    def _activation_cycle(self, now: float) -> None:
        act = self.actuators
        if not self.bringup_complete:
            self._bringup_cycle(now)
            if self.state is FirmwareState.CONFIGURED:
                act.sync()
            return
        if self._t_enable != self._t_enable:  # nan: the first motion is not checked yet
            if not act.has_feedback():
                if now - self._t_enable > self.params.enable_timeout_s:
                    silent = [n for n, x in zip(self.params.node_ids, act.positions_m) if x != x]
                    self._enter_fault(FaultCode.ENABLE_TIMEOUT, silent[0] if silent else None,
                                      f"no position from drives {silent} within "
                                      f"{self.params.enable_timeout_s:g} s", now)
                else:
                    act.sync()
                return
            d = self.params.drives
            problems = first_motion_problems(self.geometry, act.positions_m, self.params.node_ids,
                                             d.max_start_distance_m, d.max_start_tilt_rad)
            if problems:
                bad = [n for n in self.params.node_ids if f"(node {n})" in problems[0]]
                self._enter_fault(FaultCode.DRIVES_REFUSED, bad[0] if bad else None,
                                  "refusing to enable: " + "; ".join(problems), now)
                return
            self._t_enable = now
            act.enable()
        code, node = act.health_code(now, check_feedback=False, check_following_error=False)
        if code != HealthCode.OK and code != HealthCode.FAULT_STATUSWORD:
            # a faulted drive is what the handshake's fault reset is for; EMCY / heartbeat are not
            self._enter_fault(_HEALTH_TO_FAULT[code], node, f"{HealthCode.NAMES[code]} (node {node})"
                              " during activation", now)
            return
        if act.has_feedback() and act.all_operation_enabled():
            self._start_active(now)
            return
        if now - self._t_enable > self.params.enable_timeout_s:
            self._enter_fault(FaultCode.ENABLE_TIMEOUT, None, "enable handshake timed out "
                              f"(states {[s.value for s in act.states]})", now)
            return
        act.write(act.hold_targets(self.neutral_legs))

    def _start_active(self, now: float) -> None:
        legs = self.actuators.positions_m.copy()
        self.setpoints.reset(legs)
        if self.is_3d:   # the 6-DOF reference starts at the pose the legs hold
            q0 = np.zeros(6)
            try:
                q0 = forward_kinematics(self.geometry, legs) - neutral_pose(self.geometry)
            except ForwardKinematicsError:
                pass
            self.limiter.reset(Motion6(q0, np.zeros(6), np.zeros(6)))
        else:
            q0 = np.zeros(3)
            try:
                pose = forward_kinematics(self.geometry, legs)
                q0 = pose6_to_planar(pose, self.geometry.h0_m)
                if not self.planner.translates:
                    q0[:2] = 0.0
            except ForwardKinematicsError:
                pass
            self.limiter.reset(PlanarMotion(q0, np.zeros(3), np.zeros(3)))
        self.planner.reset(self.dt_s)
        self._predicting = False
        self._activating = False
        self._t_stale_since = None
        self._t_late_since = None
        self._was_tracking = False
        self.lifecycle.transition(FirmwareState.ACTIVE, now, "all drives operation enabled")
        self._mode = "hold"
        # this cycle: hold where the legs are (first RPDO of ACTIVE)
        self.actuators.write(legs)

    def _active_cycle(self, now: float, fresh: bool, tk: list) -> tuple:
        perf = time.perf_counter_ns
        p = self.params
        act = self.actuators
        code, node = act.health_code(now, True, p.fault_on_following_error, True)
        if code == HealthCode.OK and self._backlog_cycles * self.dt_s > p.feedback_timeout_s:
            code = HealthCode.FEEDBACK_LOST   # a receive backlog: the feedback's age is unknown
        if code != HealthCode.OK:
            self._enter_fault(_HEALTH_TO_FAULT[code], node, f"{HealthCode.NAMES[code]} (node {node})"
                              + (" (receive backlog)" if self._backlog_cycles else ""), now)
            sp = self._fault_cycle(now)
            t = perf()
            tk[0] = tk[1] = tk[2] = t
            return sp, None
        dt = self.dt_s
        lim = self.limiter
        state = lim.state
        qdd = self._qdd
        tracking = False
        # ---- plan
        if self._stop_requested:
            self._mode = "stopping"
            if self._stop_final:
                return self._finish_stop(now, tk)
            self._ramp_command(state, qdd)
        elif fresh:
            if not self._was_tracking:
                # back from a hold or ramp: ease the tray onto the planner's reference
                self._resume = (now, state.q.tolist(), state.qd.tolist()) if (
                    self._t_stale_since is not None and p.imu_resume_s > 0.0) else None
                if self.supervisor is not None or self._resume is not None:
                    self.shadow_limiter.reset(state)   # the planner's reference starts where the tray is
                self.planner.reset(dt)
                for lead_filter in self._lead_filters or ():
                    lead_filter.reset(0.0)  # forget the hold or ramp motion: tracking starts afresh
                self._a_prev = [None] * 6
                for jerk_filter in self._jerk_filters or ():
                    jerk_filter.reset(0.0)
                if self.supervisor is not None:
                    self.supervisor.reset(p.supervisor.start_authority)
                    if self.band_split is not None:
                        self.fast_supervisor.reset()
                        self.band_split.reset(state.q.tolist())
                    if self.realisation is not None:
                        self.realisation.reset(state.q.tolist())
                    if self.measured_error is not None:
                        self.measured_error.reset()
                self._was_tracking = True
            tracking = True
            if self._coasting:   # the hold's time counts from the first late reading
                if self._t_late_since is None:
                    self._t_late_since = now
                self._mode = "coast"
            else:
                self._t_late_since = None
                self._mode = "track"
            self._t_stale_since = None
            e = self._last_estimate
            # the planner's fed-back state: its own reference under the supervisor or while a
            # restart is eased in, else the limiter's
            own = self.supervisor is not None or self._resume is not None
            if self.is_3d:
                u3 = VehicleInput3D(e.t_s, np.array(self._last_f_base), e.omega1_rad_s, e.alpha1_rad_s2,
                                    np.array(self._last_f_base_rate), e.alpha1_rate_rad_s3)
                command = self.planner.step(u3, self.shadow_limiter.state if own else state)
                finite = np.shape(command) == (6,) and bool(np.all(np.isfinite(command)))
            else:
                if self.tone is not None:   # the planner leaves a locked tone to the canceller
                    (fy, fz), (dfy, dfz) = self._last_f_base, self._last_f_base_rate
                    fy, fz, w1, a1, dfy, dfz, da1 = self.tone.without_tone(
                        now, [fy, fz, e.omega1_rad_s, e.alpha1_rad_s2, dfy, dfz, e.alpha1_rate_rad_s3])
                    u = VehicleInput(e.t_s, np.array((fy, fz)), w1, a1, np.array((dfy, dfz)), da1)
                else:
                    u = VehicleInput(e.t_s, np.array(self._last_f_base), e.omega1_rad_s, e.alpha1_rad_s2,
                                     np.array(self._last_f_base_rate), e.alpha1_rate_rad_s3)
                command = self.planner.step(u, self.shadow_limiter.state if own else state)
                if command.__class__ is np.ndarray and command.dtype == np.float64 \
                        and command.shape == (3,):
                    c0, c1, c2 = command.tolist()
                    finite = c0 - c0 == 0.0 and c1 - c1 == 0.0 and c2 - c2 == 0.0  # no nan / inf
                else:
                    finite = command.shape == (3,) and bool(np.all(np.isfinite(command)))
            if not finite:
                self.planner_errors += 1
                command = np.zeros(qdd.shape[0])
            if self.supervisor is not None:
                command = self._supervise(command, state, e, now)
            elif self._resume is not None:
                planned = self.shadow_limiter.step(command, dt)
                command = self._track(self._eased(now, planned.q.tolist(), planned.qd.tolist(),
                                                  planned.qdd.tolist()), state)
            qdd[:] = command
        else:
            self._was_tracking = False
            if self._t_stale_since is None:
                self._t_stale_since = now if self._t_late_since is None else self._t_late_since
                self._t_late_since = None
            if now - self._t_stale_since < p.imu_hold_s:
                self._mode = "hold"
                np.clip(-state.qd / dt, -self._qdd_max, self._qdd_max, out=qdd)
            else:
                self._mode = "ramp"
                self._ramp_command(state, qdd)
        ref = lim.step(qdd, dt)
        if self._stop_requested and not self._stop_final:
            qn, qdn = lim.state.q, lim.state.qd
            if float(np.max(np.abs(qn))) < 1e-4 and float(np.max(np.abs(qdn))) < 1e-3:
                self._stop_final = True
        t3 = perf()
        tk[0] = t3
        # ---- kinematics
        legs, leg_v, leg_a, u_l, u_v = self._legs, self._leg_v, self._leg_a, self._u_l, self._u_v
        self.kin.full(ref.q.tolist(), ref.qd.tolist(), ref.qdd.tolist(), legs, leg_v, leg_a)
        k_v_legs, k_a_legs = self._k_v_legs, self._k_a_legs
        extra = kappa = 0.0
        adapter = self.lead_adapter
        if adapter is not None:
            predictor = self.drive_predictor
            if self._predicting:  # the model's position at the last SYNC vs the drives' report
                adapter.update(predictor.position, predictor.velocity, act.positions_m.tolist(),
                               predictor.acceleration if p.lead_adaptation_kappa else None)
            w = adapter.confidence
            extra, kappa = w * adapter.lead_s, w * adapter.kappa_s2
            self._lead_applied = (extra, kappa)
            c_v, c_a = self.params.lead_cautious_scale
            scale_v, scale_a = c_v + w * (1.0 - c_v), c_a + w * (1.0 - c_a)
        else:
            scale_v = scale_a = 1.0
        filters = self._lead_filters
        band = self.band_inverse
        k_j_legs, jerk_filters, a_prev = self._k_j_legs, self._jerk_filters, self._a_prev
        for i in range(6):
            v = leg_v[i]
            a = leg_a[i] if filters is None else filters[i](leg_a[i])
            leg_a[i] = a
            k_v = scale_v * k_v_legs[i] + extra  # the learnt correction tau u' + kappa u''
            k_a = scale_a * k_a_legs[i] + extra * k_v_legs[i] + kappa
            if k_j_legs is None:
                u_l[i], u_v[i] = band.step(i, legs[i], v, a, k_v, k_a)
            else:
                jerk = jerk_filters[i](0.0 if a_prev[i] is None else (a - a_prev[i]) / dt)
                a_prev[i] = a
                k_j = scale_a * k_j_legs[i] + extra * k_a_legs[i]   # the learnt tau's share, as k_a's
                u_l[i], u_v[i] = band.step(i, legs[i], v, a, k_v, k_a, jerk, k_j)
        tone = self.tone
        if tone is not None:
            if tracking:
                self._tone_cycle(now, u_l, u_v, leg_a)
            elif not tone.untouched:   # hold, ramp or stop: the tone is forgotten
                tone.reset()
        t4 = perf()
        tk[1] = t4
        # ---- trajectory
        sp = self.setpoints.step(u_l, u_v, leg_a)
        if self.equalizer is not None:   # the drives behind it move as the reference drive would
            sp = dataclasses.replace(sp, position=self.equalizer.apply(sp.position.tolist()))
        tk[2] = perf()
        act.write(sp.position)
        if adapter is not None:
            if not self._predicting:
                self.drive_predictor.reset(act.positions_m.tolist())
                self._predicting = True
                if self.measured_error is not None:
                    self.measured_error.reset()
            self.drive_predictor.push(sp.position.tolist())
        q = ref.q
        if self.is_3d:   # the planar part (y2, z2, rx2)
            return sp.position, (float(q[1]), float(q[2]), float(q[3]))
        return sp.position, (float(q[0]), float(q[1]), float(q[2]))

    def _tone_cycle(self, now: float, u_l: list, u_v: list, leg_a: list) -> None:
        """The steady-vibration canceller's cycle (firmware_py.tone): its detector reads the flat
        tray's tangential force from the estimate, its weights the legs measured at the last SYNC;
        its leg tone is added to the targets (position, velocity, acceleration) before the
        setpoint generator."""
        tone = self.tone
        e = self._last_estimate
        fy, fz = self._last_f_base
        f_t = self._contact_flat(fy, fz, e.omega1_rad_s, e.alpha1_rad_s2,
                                 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)[0]
        act = self.actuators
        t_sync = act.t_sync_s   # the TPDO1 positions answer the last SYNC sent (the last cycle's)
        if tone.step(now, f_t, act.positions_m.tolist(), t_sync if t_sync == t_sync else now - self.dt_s):
            pos, vel, acc = tone.offsets(now)
            for i in range(6):
                u_l[i] += pos[i]
                u_v[i] += vel[i]
                leg_a[i] += acc[i]

    IMU_LATENCY_EXCESS_MAX_S = 0.05
    """The most [s] of an IMU's reported measurement latency beyond ``[firmware.imu]
    assumed_latency_s`` that moves the lateness thresholds (``imu_max_age_s``, ``imu_coast_s``)
    on: with a 20 ms unit every reading was 'late' and the firmware coasted for ever (mode
    "coast", counter ``imu_coast``; the hold after a gap then counted from the first reading)."""

    SUPERVISOR_TRACK_HZ = 8.0
    """Bandwidth [Hz] of the PD with which the limiter's reference tracks k times the planner's
    (the remainder the product's exact derivatives leave: integration, clamping)."""

    def _supervise(self, command: np.ndarray, state: PlanarMotion | Motion6, e: Any,
                   now: float) -> np.ndarray:
        """The do-no-harm supervisor's cycle (planar or 6-DOF): the planner's command moves its
        own reference (the shadow limiter); mu on that reference as the drives will realise it
        and on the flat tray (the planar vehicle form, or the 3-D one's |f_t| / f_n) set the
        authority k; returns the acceleration that makes the limiter's reference follow k times
        the planner's."""
        dt = self.dt_s
        planned = self.shadow_limiter.step(command, dt)   # (q, qd at t; qdd over [t, t + dt))
        q_s, qd_s, qdd_s = planned.q.tolist(), planned.qd.tolist(), planned.qdd.tolist()
        sup, fast = self.supervisor, self.fast_supervisor
        if sup.k >= 0.999 and (fast is None or fast.k >= 0.999):
            # the output gate as it is while the planner's motion goes out whole
            self._sup_gate = self.band_inverse.gate[-1]
        if self.realisation is not None:
            q_r, qd_r, qdd_r = self.realisation.step(q_s, qd_s, qdd_s, self._sup_gate)
        else:
            q_r, qd_r, qdd_r = q_s, qd_s, qdd_s
        err = None   # the drives' pose error against the model's, at the last SYNC
        if self.measured_error is not None and self._predicting:
            # against the model on the commands without the learnt correction: prediction (a)'s
            err = self.measured_error.step(self.drive_predictor.without_correction(*self._lead_applied),
                                           self.actuators.positions_m.tolist())
        if self.is_3d:
            f_base, w3, a3 = self._last_f_base, e.omega1_rad_s.tolist(), e.alpha1_rad_s2.tolist()
            forces = self._contact3_forces
            comp = forces(f_base, w3, a3, q_r, qd_r, qdd_r)
            zeros = (0.0,) * 6
            flat = forces(f_base, w3, a3, zeros, zeros, zeros)
            f_err = 0.0
            if err is not None:   # the force the drives' pose error changes, same model
                dq, dqd, dqdd = err
                off = forces(f_base, w3, a3, [a + b for a, b in zip(q_r, dq)],
                             [a + b for a, b in zip(qd_r, dqd)], [a + b for a, b in zip(qdd_r, dqdd)])
                f_err = math.hypot(off[0] - comp[0], off[1] - comp[1])
            # the measured error is charged on the fast band where there is one: the slow band
            # (braking, ramps) still helps when late (docs/SUPERVISOR.md, "Drives unlike the model")
            k = sup.step_forces3(comp[0], comp[1], comp[2], flat[0], flat[1], flat[2],
                                 f_err if fast is None else 0.0)
            k_f = None if fast is None else fast.step_forces3(comp[0], comp[1], comp[2],
                                                              flat[0], flat[1], flat[2], f_err)
        else:
            fy, fz = self._last_f_base
            w, a = float(e.omega1_rad_s), float(e.alpha1_rad_s2)
            model = self.model
            comp = contact_vehicle_scalar(fy, fz, w, a, q_r[0], q_r[1], q_r[2], qd_r[0], qd_r[1], qd_r[2],
                                          qdd_r[0], qdd_r[1], qdd_r[2], model)
            flat = contact_vehicle_scalar(fy, fz, w, a, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, model)
            f_err = 0.0
            if err is not None:   # the force the drives' pose error changes, same model
                (ey, ez, et), (vy, vz, vt), (ay, az, at) = err
                off = contact_vehicle_scalar(fy, fz, w, a, q_r[0] + ey, q_r[1] + ez, q_r[2] + et,
                                             qd_r[0] + vy, qd_r[1] + vz, qd_r[2] + vt,
                                             qdd_r[0] + ay, qdd_r[1] + az, qdd_r[2] + at, model)
                f_err = abs(off[0] - comp[0])
            k = sup.step_forces(comp[0], comp[1], flat[0], flat[1], f_err if fast is None else 0.0)   # as above
            k_f = None if fast is None else fast.step_forces(comp[0], comp[1], flat[0], flat[1], f_err)
        if fast is None:
            full = k == 1.0 and sup.k_rate == 0.0 and sup.k_acc == 0.0
        else:   # authority per band: k on the slow band, the fast supervisor's on the rest
            x, xd, xdd = self.band_split.step(q_s)
            full = k == 1.0 and sup.k_rate == 0.0 and sup.k_acc == 0.0 \
                and k_f == 1.0 and fast.k_rate == 0.0 and fast.k_acc == 0.0
        if full and self._resume is None and state.q.tolist() == q_s and state.qd.tolist() == qd_s:
            return command   # full authority, on the planner's reference: exactly its command
        if fast is None:
            tq, tqd, tqdd = blend_target(k, sup.k_rate, sup.k_acc, q_s, qd_s, qdd_s)
        else:
            sq, sqd, sqdd = blend_target(k, sup.k_rate, sup.k_acc, x, xd, xdd)
            # the fast band never has more authority than the slow one: k k_f and its derivatives
            k_e = k * k_f
            ke_rate = sup.k_rate * k_f + k * fast.k_rate
            ke_acc = sup.k_acc * k_f + 2.0 * sup.k_rate * fast.k_rate + k * fast.k_acc
            fq, fqd, fqdd = blend_target(k_e, ke_rate, ke_acc,
                                         [a - b for a, b in zip(q_s, x)], [a - b for a, b in zip(qd_s, xd)],
                                         [a - b for a, b in zip(qdd_s, xdd)])
            tq = [a + b for a, b in zip(sq, fq)]
            tqd = [a + b for a, b in zip(sqd, fqd)]
            tqdd = [a + b for a, b in zip(sqdd, fqdd)]
        return self._track(self._eased(now, tq, tqd, tqdd), state)

    def _eased(self, now: float, tq: list, tqd: list, tqdd: list) -> tuple[list, list, list]:
        """The target (tq, tqd, tqdd), eased in from the tray's motion at the restart while a
        restart after an IMU hold is being eased in (for ``imu_resume_s``,
        :func:`firmware_py.supervisor.ease_in_target`); the target itself otherwise."""
        if self._resume is None:
            return tq, tqd, tqdd
        t_resume, q0, qd0 = self._resume
        elapsed = now - t_resume
        if elapsed >= self.params.imu_resume_s:
            self._resume = None   # from the next cycle the planner runs on the limiter again
            return tq, tqd, tqdd
        return ease_in_target(elapsed, self.params.imu_resume_s, q0, qd0, tq, tqd, tqdd)

    def _track(self, target: tuple[list, list, list], state) -> np.ndarray:
        """The acceleration that makes the limiter's reference follow ``target`` (q, qd, qdd):
        its acceleration and a PD at ``SUPERVISOR_TRACK_HZ`` on what integration and clamping
        leave."""
        tq, tqd, tqdd = target
        wn = 2.0 * math.pi * self.SUPERVISOR_TRACK_HZ
        q, qd = state.q.tolist(), state.qd.tolist()
        return np.array([tqdd[i] + wn * wn * (tq[i] - q[i]) + 2.0 * wn * (tqd[i] - qd[i])
                         for i in range(len(q))])

    def _ramp_command(self, state: PlanarMotion, out: np.ndarray) -> None:
        """Critically damped ramp to neutral (limited by the limiter downstream)."""
        w = self._wn_stop
        np.clip(-w * w * state.q - 2.0 * w * state.qd, -self._qdd_max, self._qdd_max, out=out)

    def _finish_stop(self, now: float, tk: list) -> tuple:
        """Last part of a stop: the legs to rest at neutral (leg space), then disable."""
        sp = self.setpoints.ramp_to(self.neutral_legs)
        self._predicting = False  # targets outside the predictor's view
        self.band_inverse.reset()
        if self.equalizer is not None:
            self.equalizer.reset()
        t = time.perf_counter_ns()
        tk[0] = tk[1] = tk[2] = t
        self.actuators.write(sp.position)
        if np.all(np.abs(sp.velocity) < 1e-6) and np.allclose(sp.position, self.neutral_legs,
                                                              atol=1e-7, rtol=0.0):
            self._complete_stop(now)
        return sp.position, (0.0, 0.0, 0.0)

    def _complete_stop(self, now: float) -> None:
        self.actuators.disable()
        self._stop_requested = False
        self._stop_final = False
        if self.state is FirmwareState.ACTIVE:
            self.lifecycle.transition(FirmwareState.CONFIGURED, now, "stopped")
            self._mode = "configured"
        else:
            self._mode = "safe"

    def _fault_cycle(self, now: float) -> np.ndarray | None:
        if not self.setpoints.is_initialised or self.actuators.mode == DriveMode.DISABLE:
            self.actuators.sync()
            return None
        sp = self.safe_stop.step()
        self.actuators.write(sp.position)
        if self._stop_requested and self.safe_stop.phase == "done":
            self._complete_stop(now)
        return sp.position

    def _send_status(self, now: float, fresh: bool) -> None:
        period = self.params.status_period_s
        self._t_next_status = now + period if self._t_next_status == -math.inf or \
            now - self._t_next_status > period else self._t_next_status + period
        mu = None
        if fresh and self.state is FirmwareState.ACTIVE and self._mode in ("track", "coast") and self.is_3d:
            s = self.limiter.state
            e = self._last_estimate
            c = self._contact3(self._last_f_base, e.omega1_rad_s.tolist(), e.alpha1_rad_s2.tolist(),
                               s.q.tolist(), s.qd.tolist(), (0.0,) * 6)
            if math.isfinite(c[3]) and c[2] > 0.0:
                mu = min(c[3], 65.534)
        elif fresh and self.state is FirmwareState.ACTIVE and self._mode in ("track", "coast"):
            s = self.limiter.state
            e = self._last_estimate
            fy, fz = self._last_f_base
            _, f_n, _, mu_value, _ = contact_vehicle_scalar(
                fy, fz, e.omega1_rad_s, e.alpha1_rad_s2, float(s.q[0]), float(s.q[1]),
                float(s.q[2]), float(s.qd[0]), float(s.qd[1]), float(s.qd[2]),
                0.0, 0.0, 0.0, self.model)
            if math.isfinite(mu_value) and f_n > 0.0:
                mu = min(mu_value, 65.534)
        values = {"lifecycle_state": int(self.state), "fault_code": int(self.fault_code) & 0xFF,
                  "cycle_counter": self.cycles % 65536,
                  "overrun_count": min(self.overruns, 65535), "mu_estimate": mu}
        try:
            msg = self.codec.encode("FW_STATUS", values)
        except ValueError:
            return
        if self.actuators._send(msg):
            self.status_frames += 1

    # ------------------------------------------------------------------ diagnostics
    @property
    def counters(self) -> dict[str, int]:
        """Every counter of the firmware and its parts (a fresh dict; not for the hot path)."""
        d = self.dispatcher.counters()
        out = {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "skipped_deadlines": self.skipped_deadlines,
            "stale": self.stale_cycles,
            "imu_coast": self.coast_cycles,
            "imu_rejected": self.imu.rejected,
            "imu_out_of_order": self.imu_out_of_order,
            "estimator_gated": self.estimator.rejected_count,
            "estimator_reinitialised": self.estimator.reinitialised_count,
            # the IMU's sample rate as measured, and the one the estimator's noise is set for
            "imu_sample_rate_hz": int(round(self.estimator.measured_sample_rate_hz)),
            "estimator_noise_rate_hz": int(round(self.estimator.sample_rate_hz)),
            "unknown_frames": d["unknown_frames"],
            "malformed_frames": d["malformed_frames"],
            "send_failures": self.actuators.send_failures,
            "ruckig_errors": self.setpoints.error_count,
            "ruckig_clamps": self.setpoints.clamp_count,
            "ruckig_unsafe_outputs": self.setpoints.unsafe_output_count,
            "ruckig_degenerate_targets": self.setpoints.degenerate_count,
            "limiter_clamped_steps": self.limiter.clamped_steps,
            "limiter_leg_interventions": self.limiter.leg_interventions,
            "planner_errors": self.planner_errors,
            "supervisor_reduced_cycles": 0 if self.supervisor is None else self.supervisor.reduced_cycles,
            "supervisor_releases": 0 if self.supervisor is None else self.supervisor.releases,
            "supervisor_k_min_permille": 1000 if self.supervisor is None else int(1000 * self.supervisor.k_min),
            # the steady-vibration canceller: tones locked, cycles it acted (authority > 0), tones
            # given up by its harm guard, the frequency of the last tone it acted on
            "tone_locks": 0 if self.tone is None else self.tone.locks,
            "tone_active_cycles": 0 if self.tone is None else self.tone.cycles_active,
            "tone_harm_releases": 0 if self.tone is None else self.tone.harm_releases,
            "tone_frequency_centihz": 0 if self.tone is None else int(round(100 * self.tone.last_frequency_hz)),
            "cycle_exceptions": self.cycle_exceptions,
            "faults": self.faults,
            "receive_backlog_cycles": self.backlog_cycles,
            "status_frames": self.status_frames,
            "imu_calibrated": int(self.imu_bias.calibrated),
            "imu_zupt_updates": self.imu_bias.zupt_updates,
            "imu_zupt_rejected": self.imu_bias.zupt_rejected,
            "frame_clock_trusted": int(self.dispatcher.frame_clock.trusted),
            "frame_clock_clamped": self.dispatcher.frame_clock.clamped,
            # the drives against the firmware's drive model (TPDO1 vs DrivePredictor), 0 without
            # lead_adaptation: large figures say the configured model is not the drives'
            "drive_model_error_rms_um": 0 if self.lead_adapter is None else
            int(round(1e6 * self.lead_adapter.residual_rms_m)),
            "drive_model_error_peak_um": 0 if self.lead_adapter is None else
            int(round(1e6 * self.lead_adapter.residual_peak_m)),
        }
        out.update({k: v for k, v in d.items() if k not in out})
        out.update({k: v for k, v in self.imu.counters().items() if k not in out})
        out.update({k: v for k, v in self.actuators.counters().items() if k not in out})
        return out

    def stage_times(self) -> dict[str, np.ndarray]:
        """Compute time per stage [us] of the recorded cycles, oldest first (copies).

        Keys: the :data:`STAGES` and "total"; at most ``timing_capacity`` cycles.
        """
        cap = self._times.shape[1]
        n = min(self._n_timed, cap)
        if self._n_timed <= cap:
            block = self._times[:, :n]
        else:
            j = self._n_timed % cap
            block = np.concatenate((self._times[:, j:], self._times[:, :j]), axis=1)
        return {name: block[i].copy() for i, name in enumerate(STAGES + ("total",))}

    def reset_stage_times(self) -> None:
        self._n_timed = 0


# ---------------------------------------------------------------------------------------------
# Fixed-rate loop
# ---------------------------------------------------------------------------------------------

@dataclass
class LoopReport:
    """What :func:`run_fixed_rate` did: cycles run, overruns (cycles that ended after the next
    deadline), deadlines skipped to catch up, and the start lateness [s] of each cycle
    (now - deadline at the start of the cycle; the last ``lateness_capacity`` cycles)."""

    cycles: int = 0
    overruns: int = 0
    skipped_deadlines: int = 0
    t0_s: float = math.nan
    lateness_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    max_lateness_s: float = 0.0


def run_fixed_rate(firmware: Any, clock: Any, period_s: float, until: float | Callable | None = None,
                   n_cycles: int | None = None, on_cycle: Callable | None = None,
                   lateness_capacity: int = 100_000) -> LoopReport:
    """Call ``firmware.cycle()`` at absolute deadlines t_k = t0 + k period_s (t0 = clock.now()).

    The deadlines never drift: lateness does not accumulate. A cycle that ends after the next
    deadline is an overrun (counted here and via ``firmware.record_overrun``); the loop then
    skips to the first deadline still ahead instead of running a burst of late cycles.
    Stops after ``n_cycles`` cycles, when ``until`` is reached (a time on ``clock``: no cycle
    starts at or after it; or a callable ``until(firmware) -> bool`` checked after each cycle),
    or when the firmware is FINALIZED. ``on_cycle(report, k)`` runs after each cycle (tests
    and the HIL step the emulated world there). Works with SimulatedClock and MonotonicClock.
    """
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ValueError(f"period_s must be > 0, got {period_s!r}")
    if until is None and n_cycles is None:
        raise ValueError("give until= or n_cycles= (the loop must end)")
    stop_time = float(until) if isinstance(until, (int, float)) else None
    stop_test = until if callable(until) else None
    cap = max(1, int(lateness_capacity if n_cycles is None else min(n_cycles, lateness_capacity)))
    lateness = np.zeros(cap)
    report = LoopReport(t0_s=clock.now())
    t0 = report.t0_s
    k = 0
    record = getattr(firmware, "record_overrun", None)
    while True:
        if n_cycles is not None and report.cycles >= n_cycles:
            break
        deadline = t0 + k * period_s
        if stop_time is not None and deadline >= stop_time:
            break
        if clock.now() < deadline:
            clock.sleep_until(deadline)
        late = clock.now() - deadline
        lateness[report.cycles % cap] = late
        if late > report.max_lateness_s:
            report.max_lateness_s = late
        result = firmware.cycle()
        report.cycles += 1
        if on_cycle is not None:
            on_cycle(result, report.cycles - 1)
        k += 1
        now = clock.now()
        next_deadline = t0 + k * period_s
        if now > next_deadline:  # overrun: this cycle ended after the next one should start
            k_next = int(math.floor((now - t0) / period_s)) + 1
            skipped = k_next - k
            report.overruns += 1
            report.skipped_deadlines += skipped
            if record is not None:
                record(skipped)
            k = k_next
        if stop_test is not None and stop_test(firmware):
            break
        if getattr(firmware, "state", None) is FirmwareState.FINALIZED:
            break
    n = min(report.cycles, cap)
    if report.cycles <= cap:
        report.lateness_s = lateness[:n].copy()
    else:
        j = report.cycles % cap
        report.lateness_s = np.concatenate((lateness[j:], lateness[:j]))
    return report
