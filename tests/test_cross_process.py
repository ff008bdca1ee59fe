"""Firmware and HIL as separate processes on one CAN bus (``aac firmware`` + ``aac emulate``).

Four subprocesses share a python-can-remote bus server on 127.0.0.1 (``python -m can_remote -i
virtual``): the emulated world (``aac emulate``), the firmware (``aac firmware``), python-can's own
``can.logger`` capturing the bus, and the server itself. The firmware is stopped with SIGTERM once
the emulator's scenario is complete; the test checks its exit status and its log (safe stop), the
capture (every frame kind at its rate, every frame decodable by the DBC and by our codec) and the
emulator's summary.json (tray within its limits, mu_peak).

Real time on these shared 2-core machines has tens of ms of p99 jitter (docs/CONTRACTS.md): nothing
here asserts a deadline; rates are checked within 30 %. Every subprocess is killed by a finalizer
when a test fails. The same run on SocketCAN (vcan) is skipped where the kernel has no PF_CAN.
"""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from bus.codec import DEFAULT_CODEC
from bus.dbc import DEFAULT_DBC_PATH

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
AAC = [PY, "-m", "tools.cli"]
RATE_HZ = 200.0        # control rate, IMU rate
HEARTBEAT_HZ = 10.0
TOLERANCE = 0.30       # rates within 30 % (real time on a shared machine)
SCENARIO_S = 6.0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _has_socketcan_vcan() -> tuple[bool, str]:
    if not hasattr(socket, "AF_CAN"):
        return False, "this Python has no socket.AF_CAN"
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return False, f"this kernel has no PF_CAN / vcan ({exc}); docs/CONTRACTS.md"
    if not Path("/sys/class/net/vcan0").exists():
        return False, "no vcan0 interface (ip link add dev vcan0 type vcan; ip link set vcan0 up)"
    return True, ""


class Processes:
    """Subprocesses of one test; :meth:`kill_all` (a finalizer) ends any still running."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self._files = []

    def start(self, name: str, argv: list[str], **kwargs) -> subprocess.Popen:
        path = self.folder / f"{name}.out"
        handle = open(path, "wb")
        self._files.append(handle)
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        # SIGINT must reach Python's default handler (a shell may have set it to SIG_IGN)
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=handle, stderr=subprocess.STDOUT, env=env,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
                                **kwargs)
        self.procs[name] = proc
        self.logs[name] = path
        return proc

    def text(self, name: str) -> str:
        return self.logs[name].read_text(errors="replace")

    def wait_for_text(self, name: str, text: str, timeout: float) -> None:
        proc = self.procs[name]
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if text in self.text(name):
                return
            if proc.poll() is not None:
                pytest.fail(f"{name} exited with {proc.returncode} before logging {text!r}:\n"
                            f"{self.text(name)[-3000:]}")
            time.sleep(0.05)
        pytest.fail(f"{name} did not log {text!r} within {timeout} s:\n{self.text(name)[-3000:]}")

    def wait_exit(self, name: str, timeout: float) -> int:
        try:
            return self.procs[name].wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{name} did not exit within {timeout} s:\n{self.text(name)[-3000:]}")

    def cpu_s(self, name: str) -> float | None:
        """CPU time (user + system) a running process has used so far [s] (Linux /proc)."""
        try:
            fields = Path(f"/proc/{self.procs[name].pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            return None

    def kill_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
        for proc in self.procs.values():
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:  # pragma: no cover
                pass
        for handle in self._files:
            handle.close()


@pytest.fixture
def processes(tmp_path, request):
    group = Processes(tmp_path)
    request.addfinalizer(group.kill_all)
    return group


def _wait_listening(port: int, proc: subprocess.Popen, timeout: float = 15.0) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            pytest.fail(f"the bus server exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    pytest.fail(f"the bus server did not listen on 127.0.0.1:{port} within {timeout} s")


def _start_server(processes: Processes) -> list[str]:
    port = _free_port()
    server = processes.start("server", [PY, "-m", "can_remote", "-i", "virtual", "-c",
                                        f"aac-xp-{uuid.uuid4().hex[:12]}", "-H", "127.0.0.1",
                                        "-p", str(port)])
    _wait_listening(port, server)
    return ["-i", "remote", "-c", f"ws://127.0.0.1:{port}/"]


# The firmware's supervision timeouts assume a real-time onboard computer (heartbeat 0.35 s,
# drive feedback 50 ms, IMU age 20 ms). Here four Python processes and a websocket bus server share two cores
# with other jobs; stalls of several hundred ms were seen (docs/CONTRACTS.md), which the firmware
# rightly treats as a lost drive. The test is about the processes working together, so it runs
# the firmware with timeouts that such stalls do not trip.
TOLERANT_CONFIG = """\
[firmware]
imu_max_age_s = 0.1
heartbeat_timeout_s = 3.0
feedback_timeout_s = 2.0
enable_timeout_s = 10.0
[firmware.drives]
sdo_timeout_s = 2.0
"""


def run_cross_process(processes: Processes, folder: Path, bus_args: list[str], scenario: str = "horizontal",
                      firmware_keys: str = "", drives_keys: str = "", scenario_s: float = SCENARIO_S) -> dict:
    """Capture, firmware and emulator as separate processes (the firmware first: it waits for
    its drives, as onboard); SIGTERM to the firmware after the scenario. Returns what the
    checks need. ``firmware_keys``, ``drives_keys``: TOML lines added to the tolerant ``[firmware]``
    and ``[firmware.drives]`` (both processes read the file)."""
    capture = folder / "capture.log"
    out = folder / "emulate"
    config = folder / "aac.toml"
    config.write_text(TOLERANT_CONFIG.replace("[firmware]\n", "[firmware]\n" + firmware_keys, 1)
                      .replace("[firmware.drives]\n", "[firmware.drives]\n" + drives_keys, 1))
    processes.start("logger", [PY, "-m", "can.logger", *bus_args, "-f", str(capture)])
    processes.wait_for_text("logger", "Connected to", 20)
    t0 = time.monotonic()
    firmware = processes.start("firmware", [*AAC, "firmware", *bus_args, "--config", str(config),
                                            "--duration", "50", "--bringup-timeout", "30"])
    processes.wait_for_text("firmware", "waiting up to", 30)
    processes.start("emulate", [*AAC, "emulate", "--scenario", scenario, "--duration",
                                str(scenario_s), *bus_args, "--config", str(config),
                                "--out", str(out), "--tail", "20"])
    processes.wait_for_text("emulate", "scenario complete", 45)
    cpu = {name: processes.cpu_s(name) for name in ("server", "logger", "firmware", "emulate")}
    firmware.send_signal(signal.SIGTERM)
    fw_status = processes.wait_exit("firmware", 25)
    emu_status = processes.wait_exit("emulate", 30)
    wall_s = time.monotonic() - t0
    processes.procs["logger"].send_signal(signal.SIGINT)
    processes.wait_exit("logger", 15)
    processes.procs["server"].terminate()
    processes.wait_exit("server", 10)
    return {"firmware_status": fw_status, "emulate_status": emu_status,
            "firmware_log": processes.text("firmware"), "emulate_log": processes.text("emulate"),
            "capture": capture, "out": out, "wall_s": wall_s, "cpu_s": cpu}


# ---------------------------------------------------------------------------------------------
# the capture
# ---------------------------------------------------------------------------------------------

def _decode_all(path: Path) -> list[tuple[float, object]]:
    """Every frame of the capture decoded by our codec and by cantools (they must agree)."""
    db = cantools.database.load_file(str(DEFAULT_DBC_PATH))
    rows = []
    for msg in can.LogReader(str(path)):
        if msg.is_error_frame:
            continue
        ours = DEFAULT_CODEC.try_decode(msg)
        assert ours.ok, (msg, ours)
        theirs = db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
        assert set(theirs) == set(ours.values), ours.message.name
        for sig in ours.message.signals:
            mine, other = ours.values[sig.name], theirs[sig.name]
            if mine is None:  # J1939 "not available": cantools gives the raw scaled value
                raw = round((other - sig.offset) / sig.scale)
                assert sig.invalid_raw[0] <= raw <= sig.invalid_raw[1]
            else:
                assert other == pytest.approx(mine, rel=1e-12, abs=1e-12), (ours.name, sig.name)
        rows.append((msg.timestamp, ours))
    return rows


def _rate(times, t_lo: float | None = None, t_hi: float | None = None) -> float:
    t = np.sort(np.asarray(times, dtype=float))
    if t_lo is not None:
        t = t[(t >= t_lo) & (t <= t_hi)]
    if t.size < 3:
        return 0.0
    return (t.size - 1) / (t[-1] - t[0])


def _rates(rows) -> dict:
    by_kind: dict[str, list[float]] = {}
    by_node: dict[tuple[str, int], list[float]] = {}
    for t, d in rows:
        by_kind.setdefault(d.name, []).append(t)
        if d.node is not None:
            by_node.setdefault((d.name, d.node), []).append(t)
    rpdo = np.array(by_kind["RPDO1"])
    t_lo, t_hi = float(rpdo.min()), float(rpdo.max())  # activation .. end of the safe stop
    rates = {
        "ACC": _rate(by_kind["ACC"]), "ARI": _rate(by_kind["ARI"]),
        "SYNC (commanding)": _rate(by_kind["SYNC"], t_lo, t_hi),
        "FW_STATUS": _rate(by_kind["FW_STATUS"]),
    }
    for node in range(1, 7):
        rates[f"RPDO1 node {node}"] = _rate(by_node[("RPDO1", node)])
        rates[f"TPDO1 node {node}"] = _rate(by_node[("TPDO1", node)], t_lo, t_hi)
        rates[f"HEARTBEAT node {node}"] = _rate(by_node[("HEARTBEAT", node)])
    return {"rates": rates, "kinds": set(by_kind), "active_s": t_hi - t_lo, "n": len(rows)}


def _check_run(run: dict) -> None:
    print(f"\ncross-process run: {run['wall_s']:.1f} s wall from firmware start to emulator exit;"
          f" CPU s used by the end of the scenario: {run['cpu_s']}")
    assert run["firmware_status"] == 0, run["firmware_log"][-4000:]
    log = run["firmware_log"]
    assert "SIGTERM received while running: stopping safely" in log, log[-3000:]
    assert "safe stop complete: legs at neutral" in log, log[-3000:]
    assert "state CONFIGURED -> FINALIZED" in log
    assert "FAULT" not in log, log[-3000:]
    assert run["emulate_status"] == 0, run["emulate_log"][-4000:]
    assert "drives disabled by the firmware" in run["emulate_log"]

    result = _rates(_decode_all(run["capture"]))
    rates = result["rates"]
    print(f"capture: {result['n']} frames, commanding for {result['active_s']:.1f} s; rates [Hz]:")
    for name, value in rates.items():
        print(f"  {name:22s} {value:7.1f}")
    assert {"ACC", "ARI", "NMT", "SYNC", "RPDO1", "TPDO1", "HEARTBEAT", "FW_STATUS"} <= result["kinds"]
    expected = {"ACC": RATE_HZ, "ARI": RATE_HZ, "SYNC (commanding)": RATE_HZ, "FW_STATUS": 10.0}
    for node in range(1, 7):
        expected.update({f"RPDO1 node {node}": RATE_HZ, f"TPDO1 node {node}": RATE_HZ,
                         f"HEARTBEAT node {node}": HEARTBEAT_HZ})
    bad = {k: (round(rates[k], 1), v) for k, v in expected.items()
           if not abs(rates[k] - v) <= TOLERANCE * v}
    assert not bad, f"rates off by more than {TOLERANCE:.0%} (measured, expected): {bad}"
    assert result["active_s"] > SCENARIO_S

    summary = json.loads((run["out"] / "summary.json").read_text())
    for name in ("trajectory.csv", "summary.json", "plot.png", "bus.log"):
        assert (run["out"] / name).is_file(), name
    m, diag = summary["metrics"], summary["diagnostics"]
    geometry = summary["config"]["platform"]["geometry"]
    print(f"emulator: mu_peak {m['mu_peak']:.4f}, theta2_peak {math.degrees(m['theta2_peak']):.1f} "
          f"deg, legs {m['leg_min']:.4f}..{m['leg_max']:.4f} m (whole run "
          f"{diag['whole_run_leg_min']:.4f}..{diag['whole_run_leg_max']:.4f}), tick lateness p99 "
          f"{summary['hil']['timing']['lateness_us']['p99'] / 1e3:.1f} ms")
    assert diag["bringup_complete"]
    assert summary["scenario"] == "horizontal"
    for lo, hi in ((m["leg_min"], m["leg_max"]),
                   (diag["whole_run_leg_min"], diag["whole_run_leg_max"])):
        assert geometry["leg_min_m"] < lo and hi < geometry["leg_max_m"]
    assert math.degrees(m["theta2_peak"]) < 25.0
    assert math.degrees(diag["whole_run_theta2_peak"]) < 25.0
    # On the wall clock the compensation is not what the simulated clock measures (0.0345): the
    # firmware wakes late and drains frames late on a loaded machine. 0.040-0.079 in 10 runs
    # (the flat tray: 0.41). Before the emulator stamped its frames itself (the bus server's
    # late stamps split IMU samples and shook the supervisor's predictions, docs/SUPERVISOR.md
    # "On the wall clock") some runs measured 0.24-0.28.
    assert m["mu_peak"] is not None and m["mu_peak"] < 0.2
    assert not m["slid"] and not m["tipped"] and not m["lifted"]


def test_firmware_and_emulator_as_separate_processes(processes, tmp_path):
    bus_args = _start_server(processes)
    _check_run(run_cross_process(processes, tmp_path, bus_args))


_VCAN, _VCAN_REASON = _has_socketcan_vcan()


def test_6dof_firmware_and_3d_emulator_as_separate_processes(processes, tmp_path):
    """``aac emulate --scenario turn`` (the 3-D world) with ``aac firmware`` in its 6-DOF form
    (firmware.motion = "3d", fmpa3d) in another process: a clean bring-up, run and safe stop,
    the tray rolled into the turn, summary.json the 3-D one."""
    bus_args = _start_server(processes)
    run = run_cross_process(processes, tmp_path, bus_args, scenario="turn", scenario_s=4.0,
                            firmware_keys='motion = "3d"\nplanner = "fmpa3d"\n',
                            # the drives' watch of the firmware's heartbeat (300 ms): the 6-DOF
                            # firmware's heavier cycle on a loaded 2-core machine stalls longer
                            drives_keys="heartbeat_consumer_ms = 3000\n")
    assert run["firmware_status"] == 0, run["firmware_log"][-4000:]
    assert "FAULT" not in run["firmware_log"], run["firmware_log"][-3000:]
    assert run["emulate_status"] == 0, run["emulate_log"][-4000:]
    summary = json.loads((run["out"] / "summary.json").read_text())
    for name in ("trajectory.csv", "summary.json", "plot.png", "legs.png", "bus.log"):
        assert (run["out"] / name).is_file(), name
    m = summary["metrics"]
    print(f"3-D emulator: mu_peak {m['mu_peak']:.4f}, tilt_peak {math.degrees(m['tilt_peak_rad']):.1f} deg, "
          f"gap to ideal {summary['hil']['gap_to_ideal']}")
    assert summary["model"] == "3-D" and summary["planner"] == "fmpa3d" and summary["scenario"] == "turn"
    assert summary["diagnostics"]["bringup_complete"]
    assert math.degrees(m["tilt_peak_rad"]) > 5.0 and m["stroke_peak_m"] < 0.1
    # better than the flat tray on the turn (0.306): 0.045-0.138 in 10 runs here (late wake-ups,
    # skipped ticks), 0.048 in the lockstep HIL. Before the emulator computed its IMU readings
    # in one vectorised call and stamped its frames itself, 0.15-0.55 (a 100 ms stall every half
    # second; the bus server's late stamps split IMU samples)
    assert m["mu_peak"] is not None and m["mu_peak"] < 0.306


@pytest.mark.skipif(not _VCAN, reason=_VCAN_REASON or "no vcan")
def test_firmware_and_emulator_on_socketcan_vcan(processes, tmp_path):  # pragma: no cover
    _check_run(run_cross_process(processes, tmp_path, ["-i", "socketcan", "-c", "vcan0"]))


# ---------------------------------------------------------------------------------------------
# aac firmware alone: exit statuses
# ---------------------------------------------------------------------------------------------

def test_firmware_with_an_unreachable_bus_exits_3(processes):
    port = _free_port()  # nothing listens there
    proc = processes.start("firmware", [*AAC, "firmware", "-i", "remote", "-c",
                                        f"ws://127.0.0.1:{port}/", "--duration", "5"])
    assert processes.wait_exit("firmware", 30) == 3
    text = processes.text("firmware")
    assert f"cannot open CAN bus interface='remote' channel='ws://127.0.0.1:{port}/'" in text, text
    assert "Connection refused" in text
    assert proc.returncode == 3


def test_firmware_on_socketcan_without_pf_can_exits_3(processes):
    if _VCAN:  # pragma: no cover
        pytest.skip("this kernel has SocketCAN")
    processes.start("firmware", [*AAC, "firmware", "-i", "socketcan", "-c", "vcan0"])
    assert processes.wait_exit("firmware", 30) == 3
    assert "no SocketCAN" in processes.text("firmware")


def test_sigint_during_bringup_exits_cleanly(processes):
    bus_args = _start_server(processes)  # a bus, but no drives on it
    proc = processes.start("firmware", [*AAC, "firmware", *bus_args, "--bringup-timeout", "30"])
    processes.wait_for_text("firmware", "waiting up to 30.0 s", 30)
    proc.send_signal(signal.SIGINT)
    assert processes.wait_exit("firmware", 15) == 0, processes.text("firmware")
    text = processes.text("firmware")
    assert "SIGINT received during bring-up: stopping safely" in text, text
    assert "drives disabled" in text
    assert "Traceback" not in text


def test_drives_that_never_come_up_exit_4(processes):
    bus_args = _start_server(processes)
    processes.start("firmware", [*AAC, "firmware", *bus_args, "--bringup-timeout", "1.5"])
    assert processes.wait_exit("firmware", 30) == 4, processes.text("firmware")
    text = processes.text("firmware")
    assert "drives failed to come up: drives [1, 2, 3, 4, 5, 6] not operational" in text, text
    assert "NMT reset communication every" in text  # the bring-up asks them again


def test_deploy_files_are_consistent():
    """deploy/aac.toml loads; the systemd unit runs it and waits longer than the stop ramp."""
    from tools.config import load_config

    config = load_config(ROOT / "deploy" / "aac.toml")
    assert (config.bus.interface, config.bus.channel, config.bus.bitrate) == ("socketcan", "can0", 1_000_000)
    unit = (ROOT / "deploy" / "aac-firmware.service").read_text()
    lines = dict(line.split("=", 1) for line in unit.splitlines()
                 if "=" in line and not line.startswith("#"))
    assert lines["ExecStart"].endswith("/.venv/bin/aac firmware --config /etc/aac/aac.toml")
    assert lines["Type"] == "simple" and lines["Restart"] == "on-failure"
    assert lines["KillSignal"] == "SIGTERM" and lines["CPUSchedulingPolicy"] == "fifo"
    assert float(lines["TimeoutStopSec"]) > config.firmware.stop_timeout_s + 5
