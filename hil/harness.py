"""Hardware in the loop: the firmware against the emulated IMU, drives and plant, over a CAN bus.

By default everything runs in ONE process on an in-process lockstep bus (``hil.bus_interface``:
``lockstep``, hil/lockstep_bus.py, or python-can's ``virtual`` interface): two (three) Bus
objects on one unique channel, one for the firmware, one for the HIL world, and one that captures
every frame for ``bus.log``. All buses keep the timestamps the sender gave
(``preserve_timestamps=True``) and every frame is stamped with simulated time, so a run is
deterministic per seed: the same seed gives the same trajectory and a byte-identical capture.

One control step at HIL time t (a :class:`SimulatedClock`, starting at 0):

1. the world advances to t: drive mechanics, plant (FK + contact forces), IMU samples whose publish
   time has come, heartbeats and TPDO1s that are due; these frames are sent in time order, each
   stamped with its due time;
2. ``firmware.cycle()`` (one non-blocking read -> update -> write at ``clock.now() == t``);
3. the world handles the frames the firmware sent (NMT, RPDO1 controlwords and targets, SYNC: the
   drives latch the targets at t and queue their TPDO1s for just after t);
4. t += period.

Bring-up: the scenario's motion starts after ``bringup_s`` of HIL time in which the vehicle holds
its initial state (at rest for the built-in horizontal scenario; steady driving on the level for a
trajectory that starts moving); the firmware's configure/activate handshake (NMT start, CiA 402
enable) runs in it. The outputs drop the bring-up: their time axis is the scenario's.

``realtime=True`` runs the same loop on a :class:`MonotonicClock` (offset so that HIL time starts
at 0) with absolute deadlines; the world still advances on the nominal grid, so physics stays
the same, and the wake-up lateness of each cycle is reported (never asserted: docs/CONTRACTS.md).
"""
from __future__ import annotations

import dataclasses
import math
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import can
import numpy as np

from bus.codec import DEFAULT_CODEC
from firmware_py.kinematics import inverse_kinematics, neutral_pose
from firmware_py.model import PlanarMotion
from firmware_py.model3d import Motion6, specific_force_vehicle3, vehicle_body_rates
from hal.clock import SimulatedClock, ZeroedMonotonicClock
from hil.drive_model import DriveModelParams
from hil.drive_node import DriveBank, DriveNodeParams, Outbox
from hil.imu_model import ImuModelParams
from hil.imu_node import ImuNode
from hil.lockstep_bus import LockstepChannel
from hil.plant import Plant, PlantRecord
from hil.scenarios3d import VehicleTrajectory3D
from hil.scoring import score, score3d, trajectory_columns, trajectory_columns3d

__all__ = ["HilParams", "HilResult", "HilWorld", "run_hil", "hil_metrics", "percentiles_us",
           "BusCapture", "connect_sdo", "ImuVariationParams"]


@dataclass(frozen=True)
class ImuVariationParams:
    """The ``[hil.imu_variation]`` section: how one IMU unit and its mounting differ from the
    datasheet, drawn per seed (uniformly in +-max, each axis on its own) on top of ``hil.imu``.

    The defaults are the IMU "as it is" (issue 9): a free-running clock up to 1 % off its
    nominal rate, at any phase; constant biases of a MEMS unit (0.1 m/s^2 = 10 mg, 0.3 deg/s);
    a mount tilt of up to 0.5 deg about each axis that the firmware is not told of.
    ``ImuVariationParams.none()`` switches all of it off.
    """

    clock_rate_offset_max: float = 0.01
    random_clock_phase: bool = True
    accel_bias_max_m_s2: float = 0.1
    gyro_bias_max_rad_s: float = math.radians(0.3)
    mount_tilt_max_rad: float = math.radians(0.5)

    def __post_init__(self) -> None:
        for name in ("clock_rate_offset_max", "accel_bias_max_m_s2", "gyro_bias_max_rad_s",
                     "mount_tilt_max_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"hil.imu_variation.{name} must be a finite number >= 0, got {v!r}")
        if self.clock_rate_offset_max >= 0.05:
            raise ValueError("hil.imu_variation.clock_rate_offset_max must be < 0.05, got "
                             f"{self.clock_rate_offset_max!r}")
        if self.mount_tilt_max_rad > 0.1:
            raise ValueError("hil.imu_variation.mount_tilt_max_rad must be <= 0.1 rad, got "
                             f"{self.mount_tilt_max_rad!r}")

    @classmethod
    def none(cls) -> "ImuVariationParams":
        return cls(0.0, False, 0.0, 0.0, 0.0)

    def draw(self, imu: ImuModelParams, seed: int) -> tuple[ImuModelParams, np.ndarray]:
        """(the unit's model parameters, its unknown mount tilt (3,) [rad]) for ``seed``. The
        draws come from their own stream, so the sensor noise of a seed does not change."""
        rng = np.random.default_rng([int(seed), 0x1A0])
        u = rng.uniform(-1.0, 1.0, 10)
        offset = imu.clock_rate_offset + self.clock_rate_offset_max * u[0]
        rate = imu.rate_hz * (1.0 + offset)
        phase = imu.clock_phase_s + ((0.5 * (u[1] + 1.0)) / rate if self.random_clock_phase else 0.0)
        accel = np.array(imu.accel_bias_3d_m_s2) + self.accel_bias_max_m_s2 * u[2:5]
        gyro = np.array(imu.gyro_bias_3d_rad_s) + self.gyro_bias_max_rad_s * u[5:8]
        tilt = self.mount_tilt_max_rad * np.array([u[8], u[9], 0.5 * (u[8] - u[9])])
        unit = dataclasses.replace(imu, clock_rate_offset=float(offset), clock_phase_s=float(phase),
                                   accel_bias_m_s2=tuple(float(v) for v in accel),
                                   gyro_bias_rad_s=tuple(float(v) for v in gyro))
        return unit.validate(), tilt


@dataclass(frozen=True)
class HilParams:
    """The ``[hil]`` section: the emulated world of ``aac hil``.

    seed: seeds the IMU's noise (``--seed`` overrides it).
    control_rate_hz: the firmware's cycle rate, which is also the HIL's step (200 Hz as on the bus).
    duration_s: run length override [s] (0 or omitted: the scenario's own duration).
    bringup_s: HIL time before the scenario starts, for the firmware's handshake [s]; rounded to
        whole control periods.
    shutdown_s: HIL time after the scenario for ``request_stop`` to take effect (not recorded) [s].
    imu_lever_arm_m: the IMU's mount point relative to the base centre, vehicle frame (y, z) or
        (x, y, z) [m] (the default equals the firmware's default ``r_imu_vehicle_m``; the planar
        HIL uses y, z, the 3-D HIL all three, x = 0 when two are given).
    imu / drive / drives: the sensor model, the actuator mechanics and the drives' bus behaviour.
    imu_variation: the unit's clock, biases and unknown mount tilt, drawn per seed.
    imu_axes, imu_source_address: the emulated IMU's mount mapping and J1939 source address;
        "" and -1: the firmware's (``firmware.imu.axes`` / ``source_address``: the emulator takes
        the same configuration); set them to emulate a mismatch. imu_priority: its J1939 priority.
    log_channel: the channel name that bus.log gives every frame (candump style).
    realtime_spin_s: busy-wait before each deadline with ``--realtime`` [s].
    bus_interface: "lockstep" (hil/lockstep_bus.py: the same frames in the same order, without
        the thread-safe queues and deep copies of python-can's virtual bus) or "virtual".
    """

    seed: int = 0
    control_rate_hz: float = 200.0
    duration_s: float = 0.0
    bringup_s: float = 1.0
    shutdown_s: float = 0.1
    imu_lever_arm_m: tuple[float, ...] = (0.2, -0.1)
    imu: ImuModelParams = field(default_factory=ImuModelParams)
    imu_variation: ImuVariationParams = field(default_factory=ImuVariationParams)
    imu_axes: str = ""
    imu_source_address: int = -1
    imu_priority: int = 2
    drive: DriveModelParams = field(default_factory=DriveModelParams)
    drives: DriveNodeParams = field(default_factory=DriveNodeParams)
    log_channel: str = "vcan0"
    realtime_spin_s: float = 0.0003
    bus_interface: str = "lockstep"

    def __post_init__(self) -> None:
        self.validate()

    @property
    def imu_lever_arm_3d_m(self) -> tuple[float, float, float]:
        """(x, y, z) of ``imu_lever_arm_m`` [m] (x = 0 when only (y, z) is given)."""
        r = tuple(float(v) for v in self.imu_lever_arm_m)
        return r if len(r) == 3 else (0.0,) + r

    def validate(self) -> "HilParams":
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"hil.seed must be an integer >= 0, got {self.seed!r}")
        r = self.control_rate_hz
        if not (math.isfinite(r) and 1.0 <= r <= 2000.0):
            raise ValueError(f"hil.control_rate_hz must lie in [1, 2000], got {r!r}")
        for name in ("duration_s", "bringup_s", "shutdown_s", "realtime_spin_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"hil.{name} must be a finite number >= 0, got {v!r}")
        if len(self.imu_lever_arm_m) not in (2, 3) or not all(math.isfinite(v) for v in self.imu_lever_arm_m):
            raise ValueError("hil.imu_lever_arm_m must be 2 (y, z) or 3 (x, y, z) finite numbers, "
                             f"got {self.imu_lever_arm_m!r}")
        self.imu.validate()
        if self.imu_axes:
            from hal.imu import axes_matrix
            try:
                axes_matrix(self.imu_axes)
            except ValueError as exc:
                raise ValueError(f"hil.imu_axes: {exc}") from None
        sa = self.imu_source_address
        if isinstance(sa, bool) or not isinstance(sa, int) or not -1 <= sa <= 0xFD:
            raise ValueError(f"hil.imu_source_address must be -1 or in 0..0xFD, got {sa!r}")
        if isinstance(self.imu_priority, bool) or not isinstance(self.imu_priority, int) \
                or not 0 <= self.imu_priority <= 7:
            raise ValueError(f"hil.imu_priority must be an integer in 0..7, got {self.imu_priority!r}")
        self.drive.validate()
        self.drive.per_leg(6)  # per-leg drive values: one per leg
        self.drives.validate()
        if self.drives.tpdo_delay_s + 6 * self.drives.tpdo_stagger_s >= 1.0 / r:
            raise ValueError("hil.drives.tpdo_delay_s (+ stagger) must stay below the control period")
        if self.bus_interface not in ("lockstep", "virtual"):
            raise ValueError(f"hil.bus_interface must be 'lockstep' or 'virtual', got {self.bus_interface!r}")
        if not self.log_channel or any(c.isspace() for c in self.log_channel):
            raise ValueError(f"hil.log_channel must be a non-empty name without spaces, got {self.log_channel!r}")
        return self


def percentiles_us(samples_s) -> dict:
    """{n, p50, p99, max} of durations given in seconds, in microseconds."""
    a = np.asarray(list(samples_s), dtype=float)
    if a.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    return {"n": int(a.size), "p50": float(np.percentile(a, 50) * 1e6),
            "p99": float(np.percentile(a, 99) * 1e6), "max": float(a.max() * 1e6)}


class BusCapture:
    """Drains a bus that sees every frame into a candump log (python-can's CanutilsLogWriter).

    The harness drains it twice per step: after the world's frames (``sent_since`` = the previous
    step: they carry their due times) and after the firmware's cycle (``sent_since`` = this step).
    A frame keeps its sender's stamp when that lies in [sent_since, t]; otherwise (a sender that
    does not stamp, e.g. 0.0) it gets the step's time t. The channel column is ``channel`` for
    every frame (the virtual bus's unique channel id would break byte-identity).
    """

    def __init__(self, bus: can.BusABC, path: Path | None, channel: str, period_s: float) -> None:
        self.bus = bus
        self.period_s = period_s
        self.frames = 0
        self._file = open(path, "w", encoding="ascii", newline="\n") if path is not None else None
        self._writer = can.io.CanutilsLogWriter(self._file, channel=channel) if self._file else None

    def drain(self, t: float, sent_since: float) -> None:
        while True:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                return
            if not (sent_since - 1e-9 <= msg.timestamp <= t + 1e-9):
                msg.timestamp = t
            msg.channel = None
            self.frames += 1
            if self._writer is not None:
                self._writer.on_message_received(msg)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.stop()  # flushes and closes the file
            self._writer = None


class HilWorld:
    """The emulated world around the firmware: drives, IMU, plant, and the outbox they share.

    A 3-D scenario (:class:`hil.scenarios3d.VehicleTrajectory3D`) makes a 3-D world: the
    vehicle's motion is a 6-DOF :class:`Motion6` of scalars, the IMU reads the 3-D model's
    specific force at the 3-D lever arm and the body rates (all six axes), and the plant scores
    the 6-DOF pose with the 3-D model's world form (docs/HIL3D.md)."""

    def __init__(self, scenario, config, params: HilParams, seed: int, bus: can.BusABC) -> None:
        self.scenario = scenario
        self.is_3d = isinstance(scenario, VehicleTrajectory3D)
        self._motion = Motion6 if self.is_3d else PlanarMotion
        self.params = params
        self.bus = bus
        self.period_s = 1.0 / params.control_rate_hz
        self.n_bringup = int(round(params.bringup_s * params.control_rate_hz))
        self.t_offset_s = scenario.t_start_s - self.n_bringup * self.period_s  # scenario t - HIL t
        self.model_params = config.model_params()
        self.geometry = config.geometry()
        start = scenario.sample(np.array([scenario.t_start_s]))
        self._start = self._motion(start.q[0], start.qd[0], start.qdd[0])
        self._cache: tuple[float, PlanarMotion] | None = None
        self._grid: dict[float, PlanarMotion] = {}
        self.model3d = config.model3d_params() if self.is_3d else None
        self._r_imu3 = np.array(params.imu_lever_arm_3d_m)
        self._imu_grid: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self.outbox = Outbox()
        legs0 = inverse_kinematics(self.geometry, neutral_pose(self.geometry))
        firmware = getattr(config, "firmware", None)  # the same node ids as the firmware's
        self.drives = DriveBank(self.outbox, legs0, model_params=params.drive,
                                node_params=params.drives, control_period_s=self.period_s,
                                nodes=firmware.node_ids if firmware is not None else (1, 2, 3, 4, 5, 6))
        fw_imu = getattr(firmware, "imu", None)
        axes = params.imu_axes or getattr(fw_imu, "axes", "x_right_y_forward_z_up")
        sa = params.imu_source_address
        if sa < 0:
            sa = getattr(fw_imu, "source_address", 0x80)
        unit, tilt_unknown = params.imu_variation.draw(params.imu, seed)
        tilt = np.asarray(getattr(fw_imu, "mount_tilt_rad", (0.0, 0.0, 0.0)), dtype=float) + tilt_unknown
        self.imu_unit_params = unit
        self.imu_mount_tilt_rad = tilt
        self.imu = ImuNode(self.outbox, self.vehicle_at, self.model_params, imu_params=unit,
                           rng=np.random.default_rng(seed), lever_arm_m=params.imu_lever_arm_m,
                           axes=axes, mount_tilt_rad=tilt, source_address=sa,
                           priority=params.imu_priority,
                           reading_at=self.imu_reading3d if self.is_3d else None)
        self.plant = Plant(self.geometry, self.model_params, config.cost, model3d=self.model3d)
        self.frames_sent = 0
        self.frames_from_firmware = 0
        self.unknown_frames = 0
        self.fw_status: list[tuple[float, dict]] = []

    def scenario_time(self, t_hil: float) -> float:
        return t_hil + self.t_offset_s

    def precompute(self, t_hil_end: float) -> None:
        """Sample the vehicle at once on the control grid (i * period) and the IMU's sample grid
        (k / rate_hz) up to ``t_hil_end``: one vectorised call instead of one per step."""
        n = int(math.floor(t_hil_end / self.period_s + 1e-9)) + 1
        times = [i * self.period_s for i in range(n)]
        times += [float(t) for t in self.imu.model.sample_times(0.0, t_hil_end + 1e-9)]
        times = sorted(set(times))
        self._grid.update(zip(times, self._vehicle_rows(times)))
        if self.is_3d:   # the IMU's ideal readings on its own grid, in one vectorised call
            self._imu_grid.clear()
            self.precompute_imu3d(0.0, t_hil_end + 1e-9)

    def precompute_imu3d(self, t_hil_start: float, t_hil_end: float) -> None:
        """3-D: the IMU's ideal readings at its sample instants in [t_hil_start, t_hil_end), in one
        vectorised call, added to those already computed (``aac emulate`` computes them a chunk
        ahead of real time: one at a time costs about 1 ms each). No-op for a planar world."""
        if not self.is_3d:
            return
        t_imu = [float(t) for t in self.imu.model.sample_times(t_hil_start, t_hil_end)]
        if t_imu:
            rows = self._vehicle_rows(t_imu)
            v = Motion6(np.array([r.q for r in rows]), np.array([r.qd for r in rows]),
                        np.array([r.qdd for r in rows]))
            f = specific_force_vehicle3(v, self._r_imu3, self.model3d)
            w = vehicle_body_rates(v)[0]
            self._imu_grid.update({t: (f[i], w[i]) for i, t in enumerate(t_imu)})

    def _vehicle_rows(self, t_hil) -> list:
        """The vehicle's true motion at each of the HIL times ``t_hil`` (held at its initial
        state before the start): the grid's rows where they are computed, the others from one
        vectorised ``scenario.sample`` (a call costs about 0.6 ms whatever its length: one per
        IMU reading stalled ``aac emulate``'s loop for 100 ms every half second)."""
        rows = [self._grid.get(t) for t in t_hil]
        missing = [i for i, r in enumerate(rows) if r is None]
        if missing:
            ts = np.array([self.scenario_time(t_hil[i]) for i in missing])
            s = self._start
            moving = ts >= self.scenario.t_start_s
            # past its end a scenario is held at its end state, unless its formula goes on (a
            # generated family's floor or vibration): a frozen pose with the last instant's
            # velocity and acceleration is no motion at all, and a longer run's flat tray felt
            # that acceleration for the rest of the run
            sc = self.scenario
            m = sc.sample(ts[moving] if sc.defined_past_end else np.minimum(ts[moving], sc.t_end_s)) \
                if moving.any() else None
            j = 0
            for i, t_s, is_moving in zip(missing, ts, moving):
                if is_moving:
                    rows[i] = self._motion(m.q[j], m.qd[j], m.qdd[j])
                    j += 1
                else:   # held at the initial state, moving on at its initial speed
                    dt = t_s - self.scenario.t_start_s
                    rows[i] = self._motion(s.q + s.qd * dt, s.qd.copy(), np.zeros_like(s.q))
        return rows

    def vehicle_at(self, t_hil: float) -> PlanarMotion:
        """The vehicle's true motion at HIL time t (held at its initial state before the start)."""
        hit = self._grid.get(t_hil)
        if hit is not None:
            return hit
        if self._cache is not None and self._cache[0] == t_hil:
            return self._cache[1]
        motion = self._vehicle_rows((t_hil,))[0]
        self._cache = (t_hil, motion)
        return motion

    def imu_reading3d(self, t_hil: float) -> tuple[np.ndarray, np.ndarray]:
        """3-D: what an ideal IMU at the lever arm reads at HIL time t, vehicle axes: (specific
        force (3,) [m/s^2], angular rate (3,) [rad/s]) (precomputed on the IMU's grid)."""
        hit = self._imu_grid.get(t_hil)
        if hit is not None:
            return hit
        m = self.vehicle_at(t_hil)
        v = Motion6(np.asarray(m.q)[None], np.asarray(m.qd)[None], np.asarray(m.qdd)[None])
        return (specific_force_vehicle3(v, self._r_imu3, self.model3d)[0], vehicle_body_rates(v)[0][0])

    def advance(self, t: float, record: bool, t_scenario: float | None = None) -> None:
        """Step 1 of the loop: world to t, frames due sent in time order. ``t_scenario`` is the
        row's time as recorded (default: mapped from t)."""
        self.drives.advance(t)
        ts = self.scenario_time(t) if t_scenario is None else t_scenario
        self.plant.step(ts, self.vehicle_at(t), self.drives.position,
                        self.drives.velocity, self.drives.acceleration, record=record)
        self.imu.advance(t)
        for msg in self.outbox.pop_due(t):
            self.bus.send(msg)
            self.frames_sent += 1

    def handle_firmware_frames(self, t: float) -> None:
        """Step 3: the frames the firmware sent in its cycle at t."""
        while True:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                break
            self.handle_frame(msg, t)
        # EMCYs raised while handling (fault reset) go out with the next advance.

    def handle_frame(self, msg: can.Message, t: float) -> bool:
        """One frame from the firmware at time t (drives: NMT, RPDO1, SYNC; FW_STATUS is kept);
        False for a frame the world does not know (counted in ``unknown_frames``)."""
        self.frames_from_firmware += 1
        if self.drives.handle(msg, t):
            return True
        decoded = DEFAULT_CODEC.try_decode(msg)
        if decoded.ok and decoded.name == "FW_STATUS":
            self.fw_status.append((t, decoded.values))
            return True
        if decoded.ok and decoded.name == "FW_HEARTBEAT" or 0x701 <= msg.arbitration_id <= 0x77F:
            return True  # the firmware's heartbeat, no drive consuming it (yet)
        self.unknown_frames += 1
        return False

    # ---- event-driven stepping for the real-time emulator (``aac emulate``); run_hil uses
    # ---- advance() / handle_firmware_frames() only.
    def schedule_motion(self, t_hil_start: float) -> None:
        """The scenario's motion starts at HIL time ``t_hil_start`` (the vehicle holds its
        initial state before it). Forgets the precomputed grid (:meth:`precompute` again)."""
        self.t_offset_s = self.scenario.t_start_s - float(t_hil_start)
        self._grid.clear()
        self._imu_grid.clear()
        self._cache = None

    def pump(self, t: float) -> int:
        """The bus side of :meth:`advance` without the plant: drives (heartbeats) and IMU to t,
        the frames due sent in time order; returns how many were sent. The drive mechanics
        are integrated only when a heartbeat is due (every call costs an RK4 substep; a SYNC
        and :meth:`advance` integrate them anyway)."""
        drives = self.drives
        if drives.next_heartbeat_s() <= t + 1e-12:
            drives.advance(t)
        self.imu.advance(t)
        n = 0
        for msg in self.outbox.pop_due(t):
            self.bus.send(msg)
            self.frames_sent += 1
            n += 1
        return n

    def next_event_s(self) -> float:
        """HIL time of the next frame the world will send by itself (outbox head, next IMU
        publish time, next heartbeat)."""
        heap = self.outbox._heap
        t_out = heap[0][0] if heap else math.inf
        imu = self.imu
        t_imu = imu.next_publish_s
        t_hb = self.drives.next_heartbeat_s()
        return min(t_out, t_imu, t_hb)


@dataclass
class HilResult:
    """What a HIL run produced; arrays over the recorded control steps (scenario time)."""

    scenario: Any
    planner_name: str
    config: Any
    params: HilParams
    seed: int
    record: PlantRecord
    cmd_legs_m: np.ndarray
    metrics: dict
    diagnostics: dict
    firmware_counters: dict
    stage_stats_us: dict
    timing: dict
    step_samples: dict = field(default_factory=dict)
    """Per control step (for ``aac timing``): ``lateness_s`` (wake-up minus deadline, real
    time only, else empty) and ``cycle_s`` (wall time of ``firmware.cycle()``)."""

    @property
    def t_s(self) -> np.ndarray:
        return self.record.t_s

    def columns(self) -> dict[str, np.ndarray]:
        """trajectory.csv: the simulate columns (platform = the ACTUAL pose), legs, commanded legs."""
        r = self.record
        if r.contact3d is not None:
            cols = trajectory_columns3d(r.t_s, r.vehicle6, r.platform6, r.contact3d, r.cost, r.legs_m)
        else:
            cols = trajectory_columns(r.t_s, r.vehicle, r.platform, r.contact, r.cost, r.legs_m)
        cols.update({f"cmd_leg{i + 1}": self.cmd_legs_m[:, i] for i in range(self.cmd_legs_m.shape[1])})
        return cols


FirmwareFactory = Callable[[Any, str, can.BusABC, Any], Any]


def default_firmware_factory(config, planner_name: str, bus: can.BusABC, clock) -> Any:
    """The real firmware (``firmware_py.app.Firmware``) from the configuration, running
    ``planner_name`` at the HIL's control rate (both override the ``[firmware]`` section)."""
    from firmware_py.app import Firmware, FirmwareConfig

    fw_config = FirmwareConfig.from_config(config)
    params: HilParams = getattr(config, "hil", None) or HilParams()
    fw_config = dataclasses.replace(fw_config, firmware=dataclasses.replace(
        fw_config.firmware, planner=planner_name, rate_hz=params.control_rate_hz))
    return Firmware(fw_config, bus, clock)


def firmware_config3d(planner_name: str, config):
    """(the 6-DOF planner's name, the configuration with ``firmware.motion = "3d"``) for a run on
    a 3-D scenario: a planar planner name maps to its 3-D twin (fmpa3 -> fmpa3d, mpc -> mpc3d, unactuated and
    washout keep their names: ``tools.simulate3d.PLANNER3D_OF``); ValueError naming the 3-D
    planners for a planner without one."""
    from firmware_py.planners3d import PLANNER3D_NAMES
    from firmware_py.planners3d import PLANNER3D_OF as twins
    if planner_name not in twins:
        raise ValueError(f"planner {planner_name!r} has no 3-D form: for a 3-D scenario use one of "
                         f"{', '.join(PLANNER3D_NAMES)} (fmpa3 runs as fmpa3d, mpc as mpc3d)")
    name3d = twins[planner_name]
    firmware = getattr(config, "firmware", None)
    if firmware is not None and dataclasses.is_dataclass(config):
        config = dataclasses.replace(config, firmware=dataclasses.replace(firmware, motion="3d", planner=name3d))
    return name3d, config


def connect_sdo(firmware, world: HilWorld) -> None:
    """Give a firmware that has no SDO link (``sdo_session is None``: the real firmware) the
    emulated drives' in-process SDO session: its bring-up is answered synchronously."""
    if getattr(firmware, "sdo_session", False) is None:
        firmware.sdo_session = world.drives.sdo_session


def _stats_of_stage_times(stage_times) -> dict:
    """{stage: {n, p50, p99, max}} in us of the firmware's ``stage_times()`` (given in us)."""
    if not stage_times:
        return {}
    return {name: percentiles_us(np.asarray(samples, dtype=float) * 1e-6)
            for name, samples in dict(stage_times).items()}


def hil_metrics(record: PlantRecord, cmd: np.ndarray, model_params, model3d=None, limits3d=None) -> dict:
    """summary.json ``metrics`` of a HIL run: :func:`hil.scoring.score` plus the leg range,
    tilt rate, stroke, off-plane motion and the peak tracking error (cmd: latched targets).
    A 3-D record (``record.contact3d``; ``model3d`` its Object3DParams): :func:`hil.scoring.score3d`
    and, with ``limits3d``, the 6-DOF motion's peaks (``platform3d.motion_limits_report``)."""
    if record.contact3d is not None:
        metrics = score3d(record.contact3d, record.platform6, model3d)
        if limits3d is not None:
            from firmware_py.platform3d import motion_limits_report
            metrics.update(motion_limits_report(record.platform6, limits3d))
    else:
        metrics = score(record.contact, record.platform.q[:, 2], model_params)
    legs_all = record.legs_m
    stroke = np.max(np.abs(record.platform.q[:, :2]), axis=1)
    metrics.update({
        "leg_min": float(legs_all.min()), "leg_max": float(legs_all.max()),
        "theta2_rate_peak": float(np.max(np.abs(record.platform.qd[:, 2]))),
        "stroke_peak": float(np.max(stroke)),
        "off_plane_peak": float(np.max(np.abs(record.pose6[:, [0, 4, 5]]))),
        "tracking_error_peak_m": float(np.nanmax(np.abs(cmd - legs_all))) if np.isfinite(cmd).any() else None,
    })
    return metrics


def _finite_or_none(value):
    """NaN and infinities -> None, recursively (summary.json stays strict JSON)."""
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _state_name(firmware) -> str:
    state = getattr(firmware, "state", None)
    name = getattr(state, "name", state)
    return str(name).lower() if name is not None else ""


def run_hil(scenario, planner_name: str, config, seed: int | None = None, realtime: bool = False,
            progress=None, *, bus_log: str | Path | None = None,
            firmware_factory: FirmwareFactory | None = None,
            on_step: Callable[[HilWorld, int, float], None] | None = None) -> HilResult:
    """Run ``planner_name``'s firmware against ``scenario`` in the loop; see the module doc.

    ``config`` is the project's Config (its ``hil`` section gives :class:`HilParams`);
    ``seed`` overrides ``hil.seed``; ``bus_log`` is where the candump capture goes (None: not
    written); ``firmware_factory(config, planner_name, bus, clock)`` builds the firmware (default:
    :func:`default_firmware_factory`); ``on_step(world, step, t)`` is called after each world
    advance (fault injection in tests).
    """
    params: HilParams = getattr(config, "hil", None) or HilParams()
    seed = params.seed if seed is None else int(seed)
    if isinstance(scenario, VehicleTrajectory3D):
        planner_name, config = firmware_config3d(planner_name, config)
    factory = firmware_factory or default_firmware_factory
    period = 1.0 / params.control_rate_hz
    duration = params.duration_s if params.duration_s > 0 else scenario.duration_s
    n_rows = int(math.floor(duration / period + 1e-9)) + 1
    channel = f"aac-hil-{uuid.uuid4().hex}"
    # The capture bus only when a capture is asked for: the virtual bus copies every frame for
    # every other bus on the channel, and that copy would be charged to the firmware's send.
    n_buses = 3 if bus_log is not None else 2
    if params.bus_interface == "lockstep":
        link = LockstepChannel(channel)
        buses = [link.bus() for _ in range(n_buses)]
    else:
        buses = [can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
                 for _ in range(n_buses)]
    fw_bus, hil_bus = buses[:2]
    capture = (BusCapture(buses[2], Path(bus_log), params.log_channel, period)
               if bus_log is not None else None)
    clock = ZeroedMonotonicClock(params.realtime_spin_s) if realtime else SimulatedClock(0.0)
    try:
        world = HilWorld(scenario, config, params, seed, hil_bus)
        firmware = factory(config, planner_name, fw_bus, clock)
        connect_sdo(firmware, world)
        n_bringup = world.n_bringup
        n_shutdown = int(round(params.shutdown_s / period))
        n_total = n_bringup + n_rows + n_shutdown
        world.precompute((n_total + 1) * period)
        cmd = np.full((n_rows, len(world.drives.nodes)), np.nan)
        cycle_s = np.empty(n_total)
        lateness_s = []
        overruns = 0
        activated_at = None
        active_at = None
        firmware.configure()
        wall_start = time.perf_counter()
        for i in range(n_total):
            t = i * period
            if realtime:
                clock.sleep_until(t)
                lateness_s.append(clock.now() - t)
            else:
                clock.sleep_until(t)
            k = i - n_bringup
            world.advance(t, record=0 <= k < n_rows, t_scenario=scenario.t_start_s + period * k)
            if capture is not None:
                capture.drain(t, sent_since=t - period)
            if on_step is not None:
                on_step(world, i, t)
            # activate once the firmware's bring-up (IMU calibration at standstill) is done,
            # at the latest 50 ms before the motion starts
            ready = getattr(firmware, "bring_up_ready", True) or i >= n_bringup - 10
            state = _state_name(firmware)
            if activated_at is None and ready and state not in ("fault", "finalized") and (
                    state in ("configured", "inactive") or i >= n_bringup // 4):
                firmware.activate()
                activated_at = t
            if k == n_rows:
                firmware.request_stop()
            started = time.perf_counter()
            firmware.cycle()
            cycle_s[i] = time.perf_counter() - started
            world.handle_firmware_frames(t)
            if capture is not None:
                capture.drain(t, sent_since=t)
            if active_at is None and _state_name(firmware) == "active":
                active_at = t
            if 0 <= k < n_rows:
                cmd[k] = world.drives.latched_targets()
            if realtime and clock.now() > t + period:  # this step ended after the next deadline
                overruns += 1
                record_overrun = getattr(firmware, "record_overrun", None)
                if record_overrun is not None:
                    record_overrun(0)
            if progress is not None:
                progress(i + 1, n_total)
        wall_s = time.perf_counter() - wall_start
        # frames still due after the last step (TPDOs of the last SYNC) complete the capture
        world.advance(n_total * period, record=False)
        if capture is not None:
            capture.drain(n_total * period, sent_since=(n_total - 1) * period)
    finally:
        if capture is not None:
            capture.close()
        for b in buses:
            b.shutdown()

    record = world.plant.record()
    metrics = hil_metrics(record, cmd, world.model_params, world.model3d,
                          config.limits3d() if world.is_3d and hasattr(config, "limits3d") else None)
    counters = dict(getattr(firmware, "counters", {}) or {})
    stage_fn = getattr(firmware, "stage_times", None)
    stage_stats = _stats_of_stage_times(stage_fn() if callable(stage_fn) else None)
    sim_s = n_total * period
    timing = {
        "realtime": realtime,
        "hil_time_s": sim_s,
        "wall_s": wall_s,
        "speed_x_realtime": sim_s / wall_s if wall_s > 0 else None,
        "firmware_cycle_us": percentiles_us(cycle_s),
        "firmware_wall_s": float(np.sum(cycle_s)),
        "lateness_us": percentiles_us(lateness_s) if realtime else None,
        "overruns": overruns if realtime else None,
    }
    diagnostics = {
        "control_period_s": period,
        "bringup_s": n_bringup * period,
        "bringup_complete": active_at is not None and active_at < n_bringup * period,
        "firmware_active_at_s": None if active_at is None else active_at - n_bringup * period,
        "activate_called_at_s": None if activated_at is None else activated_at - n_bringup * period,
        "frames_hil_to_firmware": world.frames_sent,
        "frames_firmware_to_hil": world.frames_from_firmware,
        "frames_captured": capture.frames if capture is not None else None,
        "unknown_frames": world.unknown_frames,
        "imu_samples": world.imu.model.sample_count,
        "imu_samples_dropped": world.imu.samples_dropped,
        "drive_counters": {str(n): c for n, c in world.drives.counters().items()},
        "firmware_state_final": _state_name(firmware),
        "fw_status_frames": len(world.fw_status),
        "imu_unit": _finite_or_none({
            "clock_rate_offset": world.imu_unit_params.clock_rate_offset,
            "clock_phase_s": world.imu_unit_params.clock_phase_s,
            "accel_bias_m_s2": list(world.imu_unit_params.accel_bias_3d_m_s2),
            "gyro_bias_rad_s": list(world.imu_unit_params.gyro_bias_3d_rad_s),
            "mount_tilt_rad": [float(v) for v in world.imu_mount_tilt_rad]}),
        "imu_calibration": (_finite_or_none(firmware.imu_bias.summary())
                            if hasattr(firmware, "imu_bias") else None),
    }
    return HilResult(scenario, planner_name, config, params, seed, record, cmd, metrics, diagnostics,
                     counters, stage_stats, timing,
                     step_samples={"lateness_s": np.asarray(lateness_s, dtype=float),
                                   "cycle_s": cycle_s})
