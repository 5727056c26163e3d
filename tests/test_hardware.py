"""The hardware layer end to end, through the real dynamixel-sdk against the emulated E-TRoll
(three XM430s and a taxel stream on pseudo-terminals, the simulation as the plant): no mocks of
the SDK. Every emulator is stopped by its own handle (Popen or EmulatedETroll.stop)."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from real.budget import DEFAULT_BAUD
from real.hardware import HardwareConfig
from real.plant import EmulatedETroll
from real.plant_params import PlantParams, load_plant_file
from twin.controllers import make_palm_controller
from twin.procedure import PALM_STUDY

ETROLL = [sys.executable, "-m", "etroll"]


class Emulator:
    """`etroll emulate` in its own process; the first two lines are the ports."""

    def __init__(self, *args: str, duration_s: float = 120.0) -> None:
        self.proc = subprocess.Popen([*ETROLL, "emulate", "--duration-s", str(duration_s),
                                      *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        self.servo_port = self.proc.stdout.readline().strip()
        self.taxel_port = self.proc.stdout.readline().strip()
        assert self.servo_port.startswith("/dev/") and self.taxel_port.startswith("/dev/"), \
            self.proc.stderr.read()

    def stop(self) -> str:
        self.proc.send_signal(signal.SIGINT)
        try:
            _, err = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        return err


@pytest.fixture
def emulator():
    emu = Emulator()
    yield emu
    emu.stop()


def run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([*ETROLL, *args], capture_output=True, text=True, timeout=timeout)


def ping(port: str) -> dict:
    res = run("hw", "ping", "--port", port, "--json", "--latency-timer-ms", "16")
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_ping_finds_three_xm430s_with_torque_off(emulator):
    out = ping(emulator.servo_port)
    assert [s["id"] for s in out["servos"]] == [1, 2, 3] and out["missing"] == []
    assert {s["model"] for s in out["servos"]} == {"XM430-W350-R"}
    assert all(s["model_number"] == 1020 and not s["torque"] for s in out["servos"])
    # the fingers stand perpendicular: motor angle at the zero (pi rad = 180 deg)
    assert out["servos"][0]["position_deg"] == pytest.approx(180.0, abs=0.2)


def test_ping_with_nothing_on_the_port_is_one_line():
    master, slave = os.openpty()
    try:
        res = run("hw", "ping", "--port", os.ttyname(slave))
        assert res.returncode == 2 and "no servo answers" in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    finally:
        os.close(master)
        os.close(slave)


def test_hw_run_of_the_palm_study_gives_a_roll_file_learn_accepts(emulator, tmp_path):
    out = tmp_path / "run.h5"
    res = run("hw", "run", "--port", emulator.servo_port, "--taxel-port", emulator.taxel_port,
              "--latency-timer-ms", "16",
              "--object", "cylinder", "--procedure", "palm-study", "--out", str(out),
              "--no-progress", "--json", "--no-object-check")
    assert res.returncode == 0, res.stderr
    assert "too slow" not in res.stderr, res.stderr  # 1 Mbaud carries the tick
    summary = json.loads(res.stdout)
    assert summary["ended"] == "complete"
    # real-time figures belong to benchmarks/control_tick.py; here only that the loop keeps up
    assert summary["missed_deadlines"] <= 0.05 * summary["ticks"]
    # the same procedure and controller as the simulation: the pulling finger turns 44 deg and
    # the eq. (5) palm widens as in the simulated palm study (68 -> 95 mm)
    assert summary["theta_deg"]["rubber"][0] == pytest.approx(46.0, abs=1.0)
    assert summary["palm_width_mm"][1] == pytest.approx(95.3, abs=3.0)
    assert run("dataset", "check", str(out)).returncode == 0
    from learn.data import load_any

    d = load_any([out])
    assert d["X"].shape[2] == 12 and d["label_names"] == ["cylinder"]
    with h5py.File(out) as f:
        assert f.attrs["source"] == "hardware" and f.attrs["ended"] == "complete"
        n = f["t"].shape[0]
        assert f["taxels/raw"].shape == (n, 12) and f["hw/tick_bus_s"].shape == (n,)
        # the taxel stream at its own rate: about 45 samples a second, none lost
        stream = f["taxel_stream/device_s"][()]
        assert abs(len(stream) / (stream[-1] - stream[0]) - 45.0) < 2.0
        assert f["hw"].attrs["stream_malformed"] == 0
        # the cylinder rolled along the strip: some taxel felt it
        assert np.nanmax(f["taxels/calibrated"][()]) > 0.05
    # and torque is off when the command ends
    assert not any(s["torque"] for s in ping(emulator.servo_port)["servos"])


def test_one_emulator_serves_run_after_run_from_the_same_start(emulator, tmp_path):
    """When a run ends (every torque off), the emulated operator sets the hand back and places
    the object again: a second run on the same emulator starts where the first did and
    completes (before, the object was left loose in the open hand and the next run jammed)."""
    starts = []
    for i in range(2):
        out = tmp_path / f"run{i}.h5"
        res = run("hw", "run", "--port", emulator.servo_port, "--taxel-port",
                  emulator.taxel_port, "--latency-timer-ms", "16", "--object", "cylinder",
                  "--procedure", "palm-study", "--out", str(out), "--no-progress", "--json",
                  "--no-object-check")
        assert res.returncode == 0, res.stderr
        assert json.loads(res.stdout)["ended"] == "complete"
        with h5py.File(out) as f:
            starts.append((f["theta"][0], f["palm_width"][0], np.nanmax(f["taxels/calibrated"])))
    np.testing.assert_allclose(starts[1][0], starts[0][0], atol=np.radians(0.2))
    assert starts[1][1] == pytest.approx(starts[0][1], abs=0.5e-3)
    assert starts[1][2] == pytest.approx(starts[0][2], rel=0.2)  # the roll felt the same


def _in_process_run(faults: str, tmp_path, seed: int = 0):
    """A palm study against an in-process emulator with ``faults``; returns the record, the
    error, and each emulated servo's Torque Enable after the run."""
    from real.record import run_hardware, save_hardware_record

    emu = EmulatedETroll(PlantParams(), HardwareConfig(), faults=faults, seed=seed)
    try:
        servo_port, taxel_port = emu.start()
        rec, error = run_hardware(emu.host_config(), taxel_port, "cylinder",
                                  PALM_STUDY, make_palm_controller("dynamic"),
                                  procedure_name="palm-study")
        torque = {i: emu.bus.servo(i).get("torque_enable") for i in emu.hardware.ids}
    finally:
        emu.stop()
    path = tmp_path / "faulty.h5"
    if rec.ticks:
        save_hardware_record(rec, path, {"faults": faults})
    return rec, error, torque, path


def test_hardware_error_mid_run_is_typed_leaves_torque_off_and_a_valid_file(tmp_path):
    from real.errors import HardwareFaultError
    from twin.io import check_roll_file

    rec, error, torque, path = _in_process_run("hw_error=1:5@3.0", tmp_path)  # 5 = overload
    assert isinstance(error, HardwareFaultError) and "overload" in str(error).lower()
    assert rec.ended.startswith("fault: HardwareFaultError")
    assert set(torque.values()) == {0}
    problems = check_roll_file(path)
    assert len(problems) == 1 and "ended early" in problems[0]  # intact up to the fault
    with h5py.File(path) as f:
        t = f["t"][()]
        assert 1.5 < t[-1] < 4.0 and np.all(np.diff(t) > 0)


def test_a_servo_that_stops_answering_is_named(tmp_path):
    from real.errors import MissingServoError

    rec, error, torque, path = _in_process_run("mute=2@3.0", tmp_path)
    assert isinstance(error, MissingServoError) and "2" in str(error)
    assert torque[1] == 0 and torque[3] == 0  # the muted servo cannot hear the torque-off
    assert rec.ticks > 50 and path.exists()


def test_the_port_vanishing_is_a_typed_error_and_the_file_stays_valid(tmp_path):
    from real.errors import PortLostError
    from real.taxel_format import TaxelStreamLost

    rec, error, _, path = _in_process_run("vanish@3.0", tmp_path)
    assert isinstance(error, PortLostError | TaxelStreamLost), error
    assert "unconfirmed" in rec.ended  # nobody can hear a torque-off on a lost port: said
    assert rec.ticks > 50 and path.exists()


def test_garbage_on_the_taxel_stream_is_counted_not_fatal(tmp_path):
    rec, error, torque, _ = _in_process_run("taxel_garbage=0.2", tmp_path, seed=3)
    assert error is None and rec.ended == "complete"
    assert rec.stream_stats["malformed"] > 0 and rec.stream_stats["samples"] > 300
    assert set(torque.values()) == {0}


def test_sigterm_stops_a_run_with_torque_off_and_the_ticks_written(emulator, tmp_path):
    out = tmp_path / "run.h5"
    proc = subprocess.Popen([*ETROLL, "hw", "run", "--port", emulator.servo_port,
                             "--latency-timer-ms", "16",
                             "--taxel-port", emulator.taxel_port, "--object", "cylinder",
                             "--out", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(6.0)  # start-up (imports, the first taxel sample, torque on), then ticks
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 143, err
    assert "interrupted" in err and len(err.strip().splitlines()) == 1, err
    with h5py.File(out) as f:
        assert f.attrs["ended"] == "interrupted" and f["t"].shape[0] > 45
    assert not any(s["torque"] for s in ping(emulator.servo_port)["servos"])


def test_plant_file_sets_parameters_that_differ_from_the_twin(tmp_path):
    from twin.taxels import unit

    plant = tmp_path / "plant.toml"
    plant.write_text("[plant]\nobject = 'hexagon'\nhole_offset_mm = 1.1\ndead_time_ms = 5\n"
                     "taxel_gains = [1.1, 0.9, 1.0, 1.2, 0.8, 1.0, 1.0, 1.05, 0.95, 1.0, 1.0, 1.0]"
                     "\n[hardware]\npalm_zero_width_mm = 90\n")
    params, hw = load_plant_file(plant)
    assert params.object == "hexagon" and params.dead_time_s == pytest.approx(0.005)
    assert hw.palm_zero_width_m == pytest.approx(0.090)
    array, _ = params.strip()
    base, _ = unit()
    np.testing.assert_allclose(array.gains / base.gains, params.taxel_gains)
    # the holes sit 1.1 mm off the package centres, against the twin's 0.6 mm
    assert np.abs(array.holes_m - array.centers_m) == pytest.approx(np.full(12, 1.1e-3))
    for bad in ("[plant]\nobject = 'sphere'\n", "[plant]\nwobble = 1\n", "[nonsense]\n",
                "[plant]\nnoise_pa = -1\n"):
        plant.write_text(bad)
        res = run("emulate", "--plant", str(plant), "--duration-s", "1")
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert math.isfinite(params.noise_pa)


def test_emulate_object_sets_the_plants_object(tmp_path):
    """``etroll emulate --object NAME`` puts NAME in the emulated hand, over the plant file's;
    an unknown name is one line and exit 2."""
    plant = tmp_path / "p.toml"
    plant.write_text("[plant]\nobject = 'cylinder'\n")
    res = run("emulate", "--plant", str(plant), "--object", "square", "--duration-s", "0.5")
    assert res.returncode == 0, res.stderr
    assert "plant: square" in res.stderr
    res = run("emulate", "--object", "sphere", "--duration-s", "0.5")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_the_emulated_strip_stamps_its_samples_on_its_own_clock():
    """The emulated E-TRoll's taxel device clock stepped with the plant's 240 Hz physics
    (20,833 or 25,000 us), so a 45 Hz stream logged 48 Hz; a device stamps each sample on its
    own clock, one sampling period apart."""
    from real.tactile import TaxelStreamReader

    emu = EmulatedETroll(PlantParams(), HardwareConfig())
    try:
        _, taxel_port = emu.start()
        with TaxelStreamReader(taxel_port) as reader:
            reader.wait_for_first(5.0)
            time.sleep(1.5)
            samples = reader.drain()
            stats = reader.stats()
    finally:
        emu.stop()
    t_us = np.array([s.device_time_s for s in samples]) * 1e6
    assert len(samples) >= 45
    steps = np.diff(np.round(t_us))
    assert np.all(np.abs(steps - 1e6 / 45.0) <= 1.0), np.unique(steps)[:6]  # 22,222 or 22,223
    assert stats["rate_hz"] == pytest.approx(45.0, rel=1e-3)


def test_a_new_id_renames_the_servo_and_the_plant_goes_on():
    """Writing a servo's ID (3 -> 10, torque off) killed the emulated plant ("no emulated
    servo with ID 3"); a real XM430 takes its new ID at once and still drives its joint. A bus
    whose IDs differ from the configuration is then one clear line. A broadcast Factory Reset
    with option 0xFF is not executed (firmware 42 and later: e-Manual, "Factory Reset")."""
    import dynamixel_sdk as sdk

    emu = EmulatedETroll(PlantParams(), HardwareConfig())
    try:
        servo_port, _ = emu.start()
        port, ph = sdk.PortHandler(servo_port), sdk.PacketHandler(2.0)
        assert port.openPort() and port.setBaudRate(DEFAULT_BAUD)
        try:
            assert ph.write1ByteTxRx(port, 3, 7, 10)[1:] == (0,)  # ID (address 7) := 10
            time.sleep(0.3)
            assert ph.ping(port, 10)[1] == sdk.COMM_SUCCESS
            assert ph.ping(port, 3)[1] != sdk.COMM_SUCCESS
            steps = emu.stats.steps
            time.sleep(0.3)
            assert emu.error is None and emu.stats.steps > steps  # the plant goes on
            assert emu.servo("palm").get("id") == 10  # the same servo drives the palm
            ph.factoryReset(port, sdk.BROADCAST_ID, 0xFF)  # no status to a broadcast
            time.sleep(0.3)
            assert ph.ping(port, 10)[1] == sdk.COMM_SUCCESS  # not reset: still ID 10
        finally:
            port.closePort()
        res = run("hw", "ping", "--port", servo_port)
        assert res.returncode == 0 and "missing IDs: 3" in res.stderr, res.stderr
        assert emu.error is None
    finally:
        emu.stop()


def test_a_sample_is_stamped_when_its_sync_read_is_sent_not_when_it_returns():
    """A tick's state carries the time its Sync Read was sent: a fixed point of the tick. It was
    taken after the read, whose length varies (retries, the adapter's latency, the bus), so the
    samples' spacing carried that jitter."""
    from real.bus import ServoBus
    from real.hardware import HardwareGripper

    rng = np.random.default_rng(5)
    sent: list[float] = []

    class SlowReturningBus(ServoBus):
        def read_states(self, ids=None):
            sent.append(time.monotonic())
            states = super().read_states(ids)
            time.sleep(float(rng.uniform(0.0, 0.008)))  # a read that returns late, by chance
            return states

    with EmulatedETroll(PlantParams(), HardwareConfig()) as emu:
        config = emu.host_config()
        bus = SlowReturningBus.from_config(config.bus_config())
        stamps = []
        with HardwareGripper(config, bus=bus) as gripper:
            for k in range(20):
                stamps.append(gripper.state().time_s)
                gripper.advance((k + 1) / 45.0)
    spacing = np.diff(stamps) - np.diff(sent[-len(stamps):])
    assert np.abs(spacing).max() < 2e-4, spacing


def test_the_emulated_etroll_powers_up_as_servos_do():
    """Its palm powered up with Goal Position 2048 while at 1201, so torque on alone drove the
    pinion +74.5 deg; its Realtime Tick stayed 0. A servo powers up holding where it is, and
    counts milliseconds."""
    import dynamixel_sdk as sdk

    with EmulatedETroll(PlantParams(), HardwareConfig()) as emu:
        port, ph = sdk.PortHandler(emu.servo_port), sdk.PacketHandler(2.0)
        assert port.openPort() and port.setBaudRate(DEFAULT_BAUD)
        try:
            for dxl_id in (1, 2, 3):
                goal = ph.read4ByteTxRx(port, dxl_id, 116)[0]
                present = ph.read4ByteTxRx(port, dxl_id, 132)[0]
                assert abs(goal - present) <= 1, (dxl_id, goal, present)
            start = ph.read4ByteTxRx(port, 3, 132)[0]
            assert start < 1500  # the palm at about 69 mm, not at its 100 mm zero (2048)
            tick = ph.read2ByteTxRx(port, 3, 120)[0]
            assert ph.write1ByteTxRx(port, 3, 64, 1)[1:] == (0,)
            time.sleep(0.3)
            assert abs(ph.read4ByteTxRx(port, 3, 132)[0] - start) <= 3  # held, not driven
            assert 250 <= (ph.read2ByteTxRx(port, 3, 120)[0] - tick) % 32768 <= 450
            assert ph.write1ByteTxRx(port, 3, 64, 0)[1:] == (0,)
        finally:
            port.closePort()
        out = json.loads(run("hw", "ping", "--port", emu.servo_port, "--json").stdout)
        palm = next(s for s in out["servos"] if s["id"] == 3)
        assert palm["palm_width_mm"] == pytest.approx(emu.world.state().palm_width_m * 1e3,
                                                      abs=0.5)
        assert emu.error is None


def test_a_servo_not_set_up_is_refused_in_one_line_before_anything_moves(tmp_path):
    """A reversed Drive Mode or a Homing Offset changes what the host reads: refused, naming
    hw setup (which clears them)."""
    import dynamixel_sdk as sdk

    emu = Emulator()
    try:
        port, ph = sdk.PortHandler(emu.servo_port), sdk.PacketHandler(2.0)
        assert port.openPort() and port.setBaudRate(DEFAULT_BAUD)
        try:
            assert ph.write1ByteTxRx(port, 2, 10, 1)[1:] == (0,)  # Reverse Mode on the rubber
        finally:
            port.closePort()
        res = run("hw", "run", "--port", emu.servo_port, "--taxel-port", emu.taxel_port,
                  "--latency-timer-ms", "16", "--object", "cylinder", "--out",
                  str(tmp_path / "r.h5"), "--no-progress")
        assert res.returncode == 1, res.stderr
        assert "ID 2: Drive Mode is 1" in res.stderr and "etroll hw setup" in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
        out = json.loads(run("hw", "ping", "--port", emu.servo_port, "--json").stdout)
        assert not any(s["torque"] for s in out["servos"])
        res = run("hw", "setup", "--port", emu.servo_port, "--from-baud", "1000000")
        assert res.returncode == 0 and "Drive Mode (10) 1 -> 0" in res.stdout, res.stdout
    finally:
        emu.stop()
