"""The Dynamixel layer through the REAL dynamixel_sdk against the emulated bus on a pseudo-terminal
(no mocks of the SDK): the codec against the e-manual and the SDK, the control table's SI round
trips, the servo's rules, ServoBus's cycle and every injected fault as its typed error.

The emulator runs in a thread of this process on a shared 2-core machine: its replies usually
take 0.1-1 ms but took over 10 ms when other jobs loaded the cores, beyond the SDK's reply window
at LATENCY_TIMER = 1 (~4-6 ms). The ServoBus here therefore uses the SDK's own default
LATENCY = 16 ms (a ~34 ms window; a missing reply costs that much) unless a test says otherwise;
one test runs the 1 ms default of ServoBusConfig."""

from __future__ import annotations

import contextlib
import importlib.metadata
import math
import os
import select
import termios
import time

import dynamixel_sdk as sdk
import numpy as np
import pytest
import serial

from real import control_table as ct
from real import protocol as p
from real.budget import DEFAULT_BAUD
from real.bus import Goal, JointCalibration, ServoBus, ServoBusConfig, ServoInfo
from real.emulator import EmulatedBus, EmulatedServo, FaultSpec, HardwareErrorAt
from real.errors import (
    CrcError,
    DynamixelError,
    HardwareFaultError,
    MissingServoError,
    NoReplyError,
    PortLostError,
    StatusError,
    WrongModelError,
)
from urdf.spec import ServoSpec

PH = sdk.PacketHandler(2.0)
#: The SDK's LATENCY_TIMER for these tests, ms (see the module docstring).
LATENCY = 16


def wait_for(condition, timeout_s=1.0):
    """Poll ``condition`` until true (a Sync Write gets no reply: the emulator applies it a moment
    after the host returns)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.002)
    return True


def configured(dxl_id=None, **kw):
    """An XM430 as ``etroll hw setup`` leaves it (real.setup): 1 Mbaud, Return Delay Time 0."""
    servo = EmulatedServo(dxl_id, **kw)
    servo.set_raw("baud_rate", 3)
    servo.set_raw("return_delay_time", 0)
    return servo


@contextlib.contextmanager
def emulated(servos=None, faults=None, seed=0, **kw):
    """A started EmulatedBus (three servos as hw setup leaves them unless given), stopped by its
    own handle."""
    servos = {1: configured(), 2: configured(), 3: configured()} if servos is None else servos
    bus = EmulatedBus(servos, faults=faults, rng=np.random.default_rng(seed), **kw)
    bus.start()
    try:
        yield bus
    finally:
        bus.stop()
    assert bus.error is None, bus.error


@contextlib.contextmanager
def hand(servos=None, faults=None, ids=(1, 2, 3), seed=0, bus_kw=None, **kw):
    kw.setdefault("latency_timer_ms", LATENCY)
    with emulated(servos, faults, seed, **(bus_kw or {})) as bus:
        with ServoBus(bus.port, ids=ids, **kw) as sb:
            yield bus, sb


# --- protocol ------------------------------------------------------------------------------------


def test_crc_matches_the_e_manual_ping_and_the_sdk():
    ping = bytes.fromhex("FFFFFD00010300011" "94E")
    assert p.encode_packet(1, p.PING) == ping
    assert p.crc16(ping[:-2]) == 0x4E19
    rng = np.random.default_rng(1)
    for n in (1, 7, 64, 300):
        data = rng.integers(0, 256, n).tolist()
        assert p.crc16(bytes(data)) == PH.updateCRC(0, data, n)
    assert list(p.CRC_TABLE) == [PH.updateCRC(0, [b], 1) for b in range(256)]


def test_stuffing_round_trips_and_the_sdk_reads_our_stuffed_status():
    rng = np.random.default_rng(2)
    for _ in range(200):
        payload = bytes(rng.choice([0xFF, 0xFD, 0x00, 0x55], size=int(rng.integers(1, 40))))
        assert p.unstuff(p.stuff(payload)) == payload
        assert b"\xff\xff\xfd" not in p.stuff(payload).replace(b"\xff\xff\xfd\xfd", b"")
    data = bytes([0xFF, 0xFF, 0xFD, 0xFF])  # Goal Position -131073
    pkt = p.status_packet(1, 0, data)
    assert b"\xff\xff\xfd\xfd" in pkt and pkt[5] | pkt[6] << 8 == 1 + 1 + 5 + 2
    assert p.parse_status(pkt) == (1, 0, data)
    sdk_view = PH.removeStuffing(list(pkt))
    assert bytes(sdk_view[9:13]) == data


def test_parser_finds_packets_in_garbage_and_resyncs_on_bad_crc():
    a = p.encode_packet(1, p.READ, bytes([132, 0, 4, 0]))
    b = p.encode_packet(2, p.PING)
    bad = p.corrupt_crc(p.encode_packet(3, p.PING))
    stream = b"\x00\xff\x12\xff\xff" + a + bad + b"\xff\xff\xfd" + b + b"junk"
    parser = p.PacketParser()
    found = []
    for byte in stream:  # byte by byte: partial packets must wait
        found += parser.feed(bytes([byte]), now=0.0)
    kinds = [(type(x).__name__, x.dxl_id) for x in found]
    assert kinds == [("Packet", 1), ("BadPacket", 3), ("Packet", 2)]
    assert found[0].params == bytes([132, 0, 4, 0])
    # a garbage header with a large LENGTH does not block: it goes stale
    parser = p.PacketParser(stale_s=0.01)
    assert parser.feed(b"\xff\xff\xfd\x00\x01\xff\x03", now=0.0) == []
    assert [x.dxl_id for x in parser.feed(b, now=1.0)] == [2]


def test_unstuffed_and_stuffed_parameters_are_both_offered():
    params = bytes([116, 0, 0xFF, 0xFF, 0xFD, 0xFF])
    raw = p.encode_packet(1, p.WRITE, params, stuffing=False)
    stuffed = p.encode_packet(1, p.WRITE, params, stuffing=True)
    assert len(stuffed) == len(raw) + 1
    (pr,) = p.PacketParser().feed(raw)
    (ps,) = p.PacketParser().feed(stuffed)
    assert params in pr.param_candidates() and params == ps.param_candidates()[0]


# --- control table -------------------------------------------------------------------------------


def test_control_table_is_consistent_and_reuses_servo_spec():
    spec = ServoSpec()
    ends = 0
    for f in ct.FIELDS:
        assert f.address >= ends, f"{f.name} overlaps"
        ends = f.end
        assert f.in_range(f.default) or f.name in ("model_number",), f.name
        assert f.area == ("EEPROM" if f.address < 64 else "RAM")
        assert f.decode(f.encode(f.raw_range[0])) == f.raw_range[0]
        assert f.decode(f.encode(f.raw_range[1])) == f.raw_range[1]
    assert ct.BY_NAME["present_position"].scale == spec.position_unit_rad
    assert ct.BY_NAME["goal_current"].scale == spec.current_unit_a
    assert ct.BY_NAME["profile_velocity"].scale == spec.velocity_unit_rad_s
    assert ct.MODEL_NUMBER == 1020 and ct.STATE_BLOCK_ADDRESS == 126 and ct.STATE_BLOCK_SIZE == 10
    assert ct.BY_NAME["goal_position"].address == 116 and ct.BY_NAME["goal_current"].size == 2
    assert [ct.BY_NAME[n].address for n in ("torque_enable", "hardware_error_status",
                                            "present_temperature")] == [64, 70, 146]


def test_si_conversions_round_trip():
    for raw in (-1_048_575, -4096, -1, 0, 1, 2048, 4095, 1_048_575):
        assert ct.rad_to_position(ct.position_to_rad(raw)) == raw
    assert ct.position_to_rad(4096) == pytest.approx(2 * math.pi)
    assert ct.position_to_rad(1) == pytest.approx(math.radians(0.088), rel=3e-3)
    for raw in (-1193, -1, 0, 500, 1193):
        assert ct.a_to_current(ct.current_to_a(raw)) == raw
    assert ct.current_to_a(1) == pytest.approx(2.69e-3)
    for raw in (0, 1, 200, 32767):
        assert ct.rad_s_to_profile_velocity(ct.BY_NAME["profile_velocity"].to_si(raw)) == raw
    assert ct.velocity_to_rad_s(1) == pytest.approx(0.229 * 2 * math.pi / 60)
    assert ct.current_to_torque_nm(2.3) == pytest.approx(4.1)
    assert ct.torque_to_current_a(ct.current_to_torque_nm(0.37)) == pytest.approx(0.37)
    f = ct.BY_NAME["goal_current"]
    assert f.decode(f.encode(-1)) == -1 and f.encode(-1) == b"\xff\xff"
    with pytest.raises(ValueError, match="goal_current"):
        ct.a_to_current(5.0)
    with pytest.raises(ValueError, match="finite"):
        ct.rad_to_position(float("nan"))
    with pytest.raises(ValueError, match="no control-table item"):
        ct.field("goal_torque")
    assert ct.decode_hardware_error(0b100100) == ("overheating", "overload")


# --- the servo's rules (no pty) ------------------------------------------------------------------


def test_emulated_servo_rules():
    s = EmulatedServo(1)
    assert s.write(48, ct.BY_NAME["max_position_limit"].encode(3000)) == 0
    assert s.write(64, b"\x01") == 0  # torque on
    assert s.write(48, ct.BY_NAME["max_position_limit"].encode(3500)) == p.ERR_ACCESS
    assert s.get("max_position_limit") == 3000
    assert s.write(132, b"\0\0\0\0") == p.ERR_ACCESS  # read-only
    assert s.write(116, b"\0\0") == p.ERR_DATA_LENGTH  # half an item
    assert s.write(116, ct.BY_NAME["goal_position"].encode(3200)) == p.ERR_DATA_LIMIT
    assert s.write(65, b"\x02") == p.ERR_DATA_RANGE  # LED is 0/1
    assert s.write(116, ct.BY_NAME["goal_position"].encode(2500)) == 0
    err, data = s.read(200, 4)
    assert err == p.ERR_ACCESS and data == b""
    s.inject_hardware_error(5)  # overload: in the default Shutdown mask
    assert s.alert and s.get("torque_enable") == 0
    assert s.write(64, b"\x01") == p.ERR_ALERT and s.get("torque_enable") == 0
    s.reboot()
    assert not s.alert and s.get("torque_enable") == 0
    assert s.get("goal_position") == s.get("present_position")
    # Reg Write / Action
    assert s.reg_write(65, b"\x01") == 0 and s.get("registered_instruction") == 1
    assert s.get("led") == 0 and s.action() == 0 and s.get("led") == 1
    # e-Manual, Protocol 2.0 error table: "Action has been used without Reg Write" is an
    # Instruction Error (it was Result Fail)
    assert s.action() == p.ERR_INSTRUCTION


def test_emulated_servo_mode_change_resets_profile_and_goal_current():
    s = EmulatedServo(1)
    s.write(112, ct.BY_NAME["profile_velocity"].encode(100))
    s.write(108, ct.BY_NAME["profile_acceleration"].encode(20))
    s.write(102, ct.BY_NAME["goal_current"].encode(40))
    assert s.write(11, bytes([ct.CURRENT_BASED_POSITION_MODE])) == 0
    g = s.goals()
    assert (g.mode, g.profile_velocity, g.profile_acceleration, g.goal_current) == \
        (ct.CURRENT_BASED_POSITION_MODE, 0, 0, 1193)
    assert s.write(11, bytes([2])) == p.ERR_DATA_RANGE  # 2 is not a mode


def test_fault_spec_grammar():
    spec = FaultSpec.parse("drop=0.01,crc=0.005,hw_error=2@5.0,vanish@10.0")
    assert spec.drop == 0.01 and spec.crc == 0.005 and spec.vanish_at_s == 10.0
    assert spec.hw_errors == (HardwareErrorAt(bit=2, at_s=5.0),)
    spec = FaultSpec.parse(" hw_error=3:5@0.5 , mute=2@1, noise=0.1 ")
    assert spec.hw_errors == (HardwareErrorAt(5, 0.5, 3),) and spec.mute == ((2, 1.0),)
    assert FaultSpec.parse(str(spec)) == spec
    assert FaultSpec.parse("") == FaultSpec()
    for bad in ("drop=1.5", "drop=0.1,drop=0.2", "crc", "hw_error=9@1", "vanish@-1",
                "mute=300@1", "loss=0.1", "drop=0.1,,crc=0.1"):
        with pytest.raises(ValueError, match="fault"):
            FaultSpec.parse(bad)
    with pytest.raises(ValueError, match="rng"):
        EmulatedBus({1: EmulatedServo()}, faults="drop=0.1")


# --- ServoBus against the emulated bus, through the real SDK -------------------------------------


def test_constructor_never_talks_and_config_is_validated():
    sb = ServoBus("/dev/does-not-exist", ids=(1, 2, 3))
    assert not sb.is_open
    with pytest.raises(PortLostError, match="does-not-exist"):
        sb.open()
    with pytest.raises(DynamixelError, match="not open"):
        sb.read_states()
    assert sb.close() == {}
    for kw in ({"baud": 12345}, {"ids": ()}, {"ids": (1, 1)}, {"ids": (300,)},
               {"calibration": {9: JointCalibration()}}, {"latency_timer_ms": 0}):
        with pytest.raises(ValueError):
            ServoBusConfig("/dev/ttyUSB0", **kw)
    cfg = ServoBusConfig("/dev/ttyUSB0", baud=1_000_000, ids=[3, 1],
                         calibration={1: JointCalibration(-1, 0.5)})
    sb = ServoBus.from_config(cfg)
    assert sb.config == cfg and sb.ids == (3, 1) and not sb.is_open
    with pytest.raises(ValueError, match="sign"):
        JointCalibration(sign=2)
    with pytest.raises(ValueError, match="profile"):
        Goal(profile_velocity_rad_s=-1.0)
    with emulated() as bus:
        sb = ServoBus(bus.port, latency_timer_ms=LATENCY)
        time.sleep(0.02)
        assert bus.counts == {}
        sb.open()
        time.sleep(0.02)
        assert bus.counts == {}  # opening sends nothing
        sb.close()
        assert bus.counts == {"write": 3}  # closing: torque off on each servo


def test_ping_scan_models_and_broadcast_ping():
    servos = {1: configured(), 2: configured(), 3: configured(firmware_version=46)}
    with hand(servos) as (bus, sb):
        assert sb.ping(2) == 1020
        assert sb.check_models() == {1: 1020, 2: 1020, 3: 1020}
        assert sb.scan([1, 2, 3, 7]) == {1: ServoInfo(1020, 48), 2: ServoInfo(1020, 48),
                                         3: ServoInfo(1020, 46)}
        with pytest.raises(NoReplyError, match="ID 7"):
            sb.ping(7)
        before = bus.counts.get("ping", 0)
        assert sb.scan() == {1: ServoInfo(1020, 48), 2: ServoInfo(1020, 48),
                             3: ServoInfo(1020, 46)}
        assert bus.counts["ping"] == before + 1  # one broadcast ping
        assert bus.writes_received == 0


def test_wrong_model_and_missing_servo():
    servos = {1: configured(), 2: configured(model_number=1060), 3: configured()}
    with hand(servos) as (_, sb):
        with pytest.raises(WrongModelError, match=r"ID 2.*1060.*1020") as info:
            sb.check_models()
        assert info.value.model == 1060 and info.value.dxl_id == 2
    with hand({1: configured(), 3: configured()}) as (_, sb):
        with pytest.raises(NoReplyError, match="ID 2"):
            sb.check_models()
        with pytest.raises(MissingServoError, match=r"ID\(s\) 2 did not answer") as info:
            sb.read_states()
        assert info.value.missing == (2,) and info.value.answered == (1, 3)


def test_eeprom_write_refused_with_torque_on():
    with hand() as (bus, sb):
        sb.set_torque([1, 2, 3], True)
        with pytest.raises(StatusError, match=r"ID 1, address 48 \(max_position_limit\).*access"
                           ) as info:
            sb.write_raw(1, "max_position_limit", 3000)
        assert info.value.code == p.ERR_ACCESS
        assert bus.servo(1).get("max_position_limit") == 4095
        sb.set_torque(1, False)
        sb.write_raw(1, "max_position_limit", 3000)
        assert bus.servo(1).get("max_position_limit") == 3000
        # a goal beyond the limit: the servo's Data Limit error, and refused before sending
        with pytest.raises(StatusError, match="data limit"):
            sb.write_raw(1, "goal_position", 3100)
        sb.load_limits()
        with pytest.raises(ValueError, match="outside the position limits"):
            sb.write_goals({1: Goal(position_rad=ct.position_to_rad(3100))})
        with pytest.raises(ValueError, match="read-only"):
            sb.write_raw(1, "present_position", 0)


def test_mode_switch_resets_and_servo_bus_restores():
    with hand() as (bus, sb):
        sb.set_torque(2, True)
        sb.write_goals({2: Goal(current_a=0.1, profile_velocity_rad_s=2.0)})
        cur, vel = ct.a_to_current(0.1), ct.rad_s_to_profile_velocity(2.0)
        s2 = bus.servo(2)
        wait_for(lambda: (s2.get("goal_current"), s2.get("profile_velocity")) == (cur, vel))
        # a bare mode write (torque off first) shows the reset the servo does
        sb.set_torque(2, False)
        sb.write_raw(2, "operating_mode", ct.CURRENT_BASED_POSITION_MODE)
        assert (s2.get("goal_current"), s2.get("profile_velocity")) == (1193, 0)
        sb.write_goals({2: Goal(current_a=0.1, profile_velocity_rad_s=2.0)})
        wait_for(lambda: s2.get("goal_current") == cur)
        sb.set_torque(2, True)
        bus.default_plant = False
        s2.set_present(2100, 0, 0)
        sb.set_operating_mode(2, ct.POSITION_MODE)
        g = s2.goals()
        assert (g.mode, g.goal_current, g.profile_velocity, g.torque_enabled) == \
            (ct.POSITION_MODE, cur, vel, True)
        assert g.goal_position == 2100  # holds where it is
        assert sb.operating_mode(2) == ct.POSITION_MODE
        sb.set_operating_mode(2, ct.CURRENT_MODE, enable_torque=False)
        assert not s2.goals().torque_enabled and s2.goals().goal_current == cur
        with pytest.raises(ValueError, match="operating mode 2"):
            sb.set_operating_mode(2, 2)


@pytest.mark.parametrize("compact", [True, False])
def test_sync_read_and_write_of_three_servos_in_si(compact):
    """The state read and the goal writes, in SI units, with the compact tick (Fast Sync Read,
    Bulk Write: each servo's goals one block) and as first built (Sync Read, Sync Writes)."""
    cal = {2: JointCalibration(sign=-1, zero_rad=math.pi), 3: JointCalibration(zero_rad=1.0)}
    read = "fast_sync_read" if compact else "sync_read"
    with hand(calibration=cal, fast_sync_read=compact, bulk_write=compact) as (bus, sb):
        assert sb.probe_fast_sync_read() is compact
        states = sb.read_states()
        assert states[1].position_rad == pytest.approx(math.pi)  # raw 2048
        assert states[2].position_rad == pytest.approx(0.0)
        assert states[3].position_rad == pytest.approx(math.pi - 1.0)
        sb.set_torque([1, 2, 3], True)
        bus.reset_counts()
        goals = {1: Goal(position_rad=2.0, profile_velocity_rad_s=20.0),
                 2: Goal(position_rad=0.5, profile_velocity_rad_s=20.0),
                 3: Goal(position_rad=1.5, profile_velocity_rad_s=20.0, current_a=0.2)}
        sb.write_goals(goals)
        if compact:  # ID 3's current (102) and its profile + position (112-119): two blocks
            wait_for(lambda: bus.counts.get("bulk_write") == 2)
            assert bus.counts == {"bulk_write": 2}
        else:
            wait_for(lambda: bus.counts.get("sync_write") == 3)
            assert bus.counts == {"sync_write": 3}  # profile, current, position: one each
        assert bus.servo(2).get("goal_position") == ct.rad_to_position(math.pi - 0.5)
        assert bus.servo(3).get("goal_current") == ct.a_to_current(0.2)
        deadline = time.monotonic() + 3.0
        n = 0
        while time.monotonic() < deadline:
            states = sb.read_states()
            n += 1
            if all(abs(states[i].position_rad - goals[i].position_rad) < 2e-3 for i in goals):
                break
            time.sleep(0.01)
        for i in goals:
            assert states[i].position_rad == pytest.approx(goals[i].position_rad, abs=2e-3)
        assert bus.counts[read] == n  # one read per call
        assert bus.writes_received == (2 if compact else 3)
        cur = ct.current_to_a(200)
        bus.default_plant = False
        bus.servo(2).set_present(bus.servo(2).get("present_position"), 10, 200)
        st = sb.read_states([2])[2]
        assert st.current_a == pytest.approx(-cur) and st.velocity_rad_s < 0  # sign -1
        assert st.torque_nm == pytest.approx(-cur * 4.1 / 2.3)


def test_sdk_group_instructions_and_stuffing_both_ways():
    """The emulator serves what the SDK can send (bulk, fast sync, reg write) and takes the
    SDK's unstuffed packets as well as correctly stuffed ones from another host."""
    with emulated() as bus:
        port = sdk.PortHandler(bus.port)
        assert port.setBaudRate(DEFAULT_BAUD)
        try:
            s1 = bus.servo(1)
            # extended position mode, then Goal Position -131073 = FF FF FD FF (SDK: unstuffed)
            assert PH.write1ByteTxRx(port, 1, 11, 4) == (0, 0)
            assert PH.write4ByteTxRx(port, 1, 116, -131073 & 0xFFFFFFFF) == (0, 0)
            assert s1.get("goal_position") == -131073
            sent = bus.history[-1]
            if importlib.metadata.version("dynamixel-sdk") == "4.1.0":
                assert sent[5] == 9 and b"\xff\xff\xfd\xfd" not in sent  # the SDK's defect
            bw = sdk.GroupBulkWrite(port, PH)
            assert bw.addParam(2, 65, 1, [1]) and bw.addParam(3, 112, 4, [50, 0, 0, 0])
            assert bw.txPacket() == 0
            time.sleep(0.05)
            assert bus.servo(2).get("led") == 1 and bus.servo(3).get("profile_velocity") == 50
            br = sdk.GroupBulkRead(port, PH)
            assert br.addParam(1, 116, 4) and br.addParam(3, 112, 4)
            assert br.txRxPacket() == 0
            assert br.getData(3, 112, 4) == 50
            assert br.getData(1, 116, 4) == -131073 & 0xFFFFFFFF
            fsr = sdk.GroupSyncRead(port, PH, 132, 4)
            for i in (1, 2, 3):
                fsr.addParam(i)
            assert fsr.fastSyncRead() == 0
            assert [fsr.getData(i, 132, 4) for i in (1, 2, 3)] == [2048, 2048, 2048]
            fbr = sdk.GroupBulkRead(port, PH)
            assert fbr.addParam(2, 65, 1) and fbr.addParam(3, 132, 4)
            assert fbr.fastBulkRead() == 0
            assert (fbr.getData(2, 65, 1), fbr.getData(3, 132, 4)) == (1, 2048)
            assert PH.regWriteTxRx(port, 2, 65, 1, [0]) == (0, 0)
            assert bus.servo(2).get("led") == 1
            assert PH.action(port, sdk.BROADCAST_ID) == 0
            time.sleep(0.05)
            assert bus.servo(2).get("led") == 0
            assert PH.read1ByteTxRx(port, 1, 200) == (0, 0, p.ERR_ACCESS) or \
                PH.readTxRx(port, 1, 200, 1)[2] == p.ERR_ACCESS
            assert PH.write4ByteTxRx(port, 1, 116, 0) == (0, 0)
        finally:
            port.closePort()
        # another host that stuffs as the protocol says
        with serial.Serial(bus.port, DEFAULT_BAUD, timeout=0.5) as host:
            params = bytes([116, 0]) + (-131073 & 0xFFFFFFFF).to_bytes(4, "little")
            pkt = p.encode_packet(1, p.WRITE, params, stuffing=True)
            assert b"\xff\xff\xfd\xfd" in pkt
            host.write(b"\xff\x00garbage\xff\xff" + pkt)
            reply = host.read(11)
            assert p.parse_status(reply) == (1, 0, b"")
            assert bus.servo(1).get("goal_position") == -131073


def test_status_return_level_and_unknown_instruction():
    with emulated() as bus:
        with serial.Serial(bus.port, DEFAULT_BAUD, timeout=0.2) as host:
            host.write(p.encode_packet(1, 0x42))
            assert p.parse_status(host.read(11)) == (1, p.ERR_INSTRUCTION, b"")
            bus.servo(2).set_raw("status_return_level", 1)
            host.write(p.encode_packet(2, p.WRITE, bytes([65, 0, 1])))
            assert host.read(11) == b""  # level 1: no status for a write
            assert bus.servo(2).get("led") == 1
            host.write(p.encode_packet(2, p.READ, bytes([65, 0, 1, 0])))
            assert p.parse_status(host.read(12)) == (2, 0, b"\x01")
            host.write(p.corrupt_crc(p.encode_packet(3, p.PING)))
            assert p.parse_status(host.read(11)) == (3, p.ERR_CRC, b"")
        assert bus.counts["bad_crc"] == 1


# --- faults --------------------------------------------------------------------------------------


def test_dropped_replies_are_no_reply_errors():
    with hand(faults="drop=1") as (bus, sb):
        with pytest.raises(NoReplyError, match="ID 1.*no status packet"):
            sb.ping(1)
        with pytest.raises(MissingServoError, match=r"1, 2, 3 did not answer"):
            sb.read_states()
        assert bus.injected["drop"] >= 4
    with hand(faults="drop=0.5", seed=3, retries=8) as (bus, sb):
        for _ in range(5):
            assert sb.ping(1) == 1020  # retried reads get through
        assert bus.injected["drop"] > 0


def test_corrupted_replies_are_crc_errors():
    with hand(faults="crc=1") as (bus, sb):
        with pytest.raises(CrcError, match="ID 2.*corrupted"):
            sb.ping(2)
        with pytest.raises(CrcError, match="address 126"):
            sb.read_states()


def test_noise_before_replies_is_tolerated():
    with hand(faults="noise=1", seed=5) as (bus, sb):
        for _ in range(20):
            assert set(sb.read_states()) == {1, 2, 3}
        assert bus.injected["noise"] >= 60


@pytest.mark.parametrize("fast", [True, False])
def test_muted_servo_is_missing_from_sync_read(fast):
    """A servo that stops answering is named, also when the states come by Fast Sync Read (its
    one packet then stops short; a Sync Read then says who is missing)."""
    with hand(faults="mute=3@0.3") as (bus, sb):
        assert sb.probe_fast_sync_read() is True
        sb.fast = fast
        assert set(sb.read_states()) == {1, 2, 3}
        assert bus.counts.get("fast_sync_read", 0) == (2 if fast else 1)  # the probe, a read
        time.sleep(0.35)
        with pytest.raises(MissingServoError) as info:
            sb.read_states()
        assert info.value.missing == (3,) and info.value.answered == (1, 2)
        assert set(sb.read_states([1, 2])) == {1, 2}


def test_hardware_error_is_decoded_and_reboot_clears_it():
    with hand(faults="hw_error=2:5@0.05") as (bus, sb):
        sb.set_torque([1, 2, 3], True)
        time.sleep(0.1)
        with pytest.raises(HardwareFaultError, match=r"ID 2.*overload") as info:
            sb.read_states()
        e = info.value
        assert e.overload and not e.overheating and e.status == 0x20 and e.dxl_id == 2
        assert bus.servo(2).get("torque_enable") == 0  # overload is in the Shutdown mask
        assert sb.hardware_error(2) == ("overload",) and sb.hardware_error(1) == ()
        with pytest.raises(HardwareFaultError, match="overload"):
            sb.set_torque(2, True)
        sb.reboot(2)
        assert bus.servo(2).get("hardware_error_status") == 0
        assert set(sb.read_states()) == {1, 2, 3}
        sb.set_torque(2, True)
    assert all(s.get("torque_enable") == 0 for s in bus.servos.values())


def test_vanished_port_is_port_lost_and_close_does_not_raise():
    with emulated(faults="vanish@0.1") as bus:
        sb = ServoBus(bus.port, latency_timer_ms=LATENCY).open()
        assert set(sb.read_states()) == {1, 2, 3}
        sb.set_torque([1, 2, 3], True)
        time.sleep(0.2)
        assert bus.vanished
        with pytest.raises(PortLostError, match="lost"):
            sb.read_states()
        failures = sb.close()
        assert set(failures) == {1, 2, 3} and not sb.is_open


def test_torque_off_on_every_servo_after_an_exception():
    with emulated() as bus:
        with pytest.raises(RuntimeError, match="controller crashed"):
            with ServoBus(bus.port, latency_timer_ms=LATENCY) as sb:
                sb.set_torque([1, 2, 3], True)
                assert all(s.get("torque_enable") for s in bus.servos.values())
                raise RuntimeError("controller crashed")
        assert [s.get("torque_enable") for s in bus.servos.values()] == [0, 0, 0]
    # a servo that is missing does not stop the others from being turned off
    with emulated(faults="mute=2@0.05") as bus:
        with pytest.raises(MissingServoError):
            with ServoBus(bus.port, latency_timer_ms=LATENCY) as sb:
                sb.set_torque([1, 2, 3], True)
                time.sleep(0.1)
                sb.read_states()
        assert bus.servo(1).get("torque_enable") == 0 and bus.servo(3).get("torque_enable") == 0


def test_read_only_session_sends_no_write():
    with hand() as (bus, sb):
        sb.check_models()
        sb.scan([1, 2, 3])
        sb.load_limits()
        for _ in range(10):
            sb.read_states()
        assert bus.writes_received == 0
        assert bus.counts["sync_read"] == 10


def test_emulator_thread_uses_only_the_pty():
    with emulated() as bus:
        path = bus.port
        assert path.startswith("/dev/pts/") and os.path.exists(path)
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        try:
            attrs = termios.tcgetattr(fd)  # the line speed the servos listen at (1 Mbaud)
            attrs[4] = attrs[5] = termios.B1000000
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
            os.write(fd, p.encode_packet(1, p.PING))
            ready, _, _ = select.select([fd], [], [], 1.0)
            assert ready
            assert p.parse_status(os.read(fd, 64)) == (1, 0, bytes([0xFC, 0x03, 48]))
        finally:
            os.close(fd)
    assert not bus.running


def test_default_latency_timer_is_one_millisecond():
    from dynamixel_sdk import port_handler

    with emulated() as bus:
        with ServoBus(bus.port, retries=3) as sb:
            assert port_handler.LATENCY_TIMER == 1
            for _ in range(20):
                assert set(sb.read_states()) == {1, 2, 3}
            t0 = time.perf_counter()
            with pytest.raises(NoReplyError):
                sb.ping(9)
            assert time.perf_counter() - t0 < 4 * 0.05  # 4 tries of a ~4 ms window


def test_hardware_error_on_every_servo_without_shutdown_and_factory_reset():
    with hand(faults="hw_error=0@0") as (bus, sb):  # input voltage: not in the Shutdown mask
        wait_for(lambda: bus.injected.get("hw_error") == 1)
        sb.set_torque(1, False)  # torque off is accepted whatever the alert
        with pytest.raises(HardwareFaultError, match=r"ID 1.*input voltage") as info:
            sb.set_torque(1, True)
        assert info.value.input_voltage and bus.servo(1).get("torque_enable") == 1
        assert [sb.hardware_error(i) for i in (1, 2, 3)] == [("input voltage",)] * 3
        with pytest.raises(HardwareFaultError):  # a write that went through still reports it
            sb.write_raw(3, "led", 1)
        sb.reboot(3)
        assert sb.hardware_error(3) == () and bus.servo(3).get("led") == 0
        sb.write_raw(3, "led", 1)
        sb.write_raw(3, "max_position_limit", 3000)
        result, error = PH.factoryReset(sb._port, 3, 0x02)  # keep ID and baud rate
        assert (result, error) == (0, 0)
        s3 = bus.servo(3)
        assert (s3.dxl_id, s3.get("max_position_limit"), s3.get("led")) == (3, 4095, 0)


def test_action_without_reg_write_and_clear_at_rest_as_the_e_manual_says():
    """Through the official SDK: Action with nothing registered answers Instruction Error; Clear
    (multi-turn) fails (Result Fail) only while the servo moves ("The Clear instruction can only
    be applied when DYNAMIXEL is stopped"), torque on or off; it used to fail whenever the
    torque was on."""
    with emulated() as bus:
        port = sdk.PortHandler(bus.port)
        assert port.setBaudRate(DEFAULT_BAUD)
        try:
            from dynamixel_sdk import protocol2_packet_handler as p2

            # the SDK's action() (and txRxPacket for an Action) sends without reading the
            # status: the packet is sent with txPacket and the status read with rxPacket
            tx = [0] * 10
            tx[p2.PKT_ID], tx[p2.PKT_LENGTH_L], tx[p2.PKT_INSTRUCTION] = 1, 3, sdk.INST_ACTION
            assert PH.txPacket(port, tx) == sdk.COMM_SUCCESS
            port.setPacketTimeout(11)  # a status without data (what txRxPacket would set)
            rx, result = PH.rxPacket(port, False)
            assert result == sdk.COMM_SUCCESS and rx[p2.PKT_ERROR] == p.ERR_INSTRUCTION
            assert PH.write1ByteTxRx(port, 1, 64, 1) == (0, 0)  # torque on, at rest
            assert PH.clearMultiTurn(port, 1) == (0, 0)
            assert PH.write4ByteTxRx(port, 1, 112, 20) == (0, 0)  # slow profile
            assert PH.write4ByteTxRx(port, 1, 116, 3500) == (0, 0)  # a long move
            deadline = time.monotonic() + 2.0
            while not bus.servo(1).get("moving") and time.monotonic() < deadline:
                time.sleep(0.01)
            assert bus.servo(1).get("moving") == 1
            assert PH.clearMultiTurn(port, 1) == (0, p.ERR_RESULT_FAIL)
            assert PH.write1ByteTxRx(port, 1, 64, 0) == (0, 0)  # torque off: it stops
            deadline = time.monotonic() + 2.0
            while bus.servo(1).get("moving") and time.monotonic() < deadline:
                time.sleep(0.01)
            assert PH.clearMultiTurn(port, 1) == (0, 0)
        finally:
            port.closePort()


def test_bus_watchdog_expires_stops_the_servo_and_locks_its_goals():
    """Bus Watchdog (98), e-Manual XM430: with the torque on, a silence longer than its value
    (x 20 ms) stops the servo, Bus Watchdog reads -1 and the goals refuse writes until a 0 is
    written. It was stored and ignored."""
    with emulated() as bus:
        port = sdk.PortHandler(bus.port)
        assert port.setBaudRate(DEFAULT_BAUD)
        try:
            assert PH.write1ByteTxRx(port, 1, 64, 1) == (0, 0)  # torque on
            assert PH.write1ByteTxRx(port, 1, 98, 5) == (0, 0)  # 100 ms
            for _ in range(5):  # talking every 50 ms keeps it alive
                time.sleep(0.05)
                assert PH.write4ByteTxRx(port, 1, 116, 2100) == (0, 0)
            assert PH.read1ByteTxRx(port, 1, 98)[0] == 5
            time.sleep(0.3)  # silence: expired
            value, result, error = PH.read1ByteTxRx(port, 1, 98)
            assert result == 0 and value == 0xFF  # -1
            s1 = bus.servo(1)
            assert s1.get("goal_position") == s1.get("present_position")  # stopped
            assert PH.write4ByteTxRx(port, 1, 116, 2500) == (0, p.ERR_DATA_RANGE)
            assert PH.write1ByteTxRx(port, 1, 98, 0) == (0, 0)  # cleared
            assert PH.write4ByteTxRx(port, 1, 116, 2500) == (0, 0)
            assert s1.get("goal_position") == 2500
        finally:
            port.closePort()


@contextlib.contextmanager
def sdk_port(bus):
    port = sdk.PortHandler(bus.port)
    assert port.setBaudRate(DEFAULT_BAUD)
    try:
        yield port
    finally:
        port.closePort()


def test_a_rebooting_servo_is_silent_while_it_boots():
    """A servo rebooting is silent until it has booted (it answered a ping 4-17 ms later);
    ServoBus.reboot waits for it, and its Realtime Tick starts again."""
    from real.emulator.servo import BOOT_S

    with emulated() as bus, sdk_port(bus) as port:
        time.sleep(0.7)
        before = PH.read2ByteTxRx(port, 2, 120)[0]
        assert before >= 650  # ms since power-on (Realtime Tick, 1 ms a unit)
        t0 = time.monotonic()
        assert PH.reboot(port, 2)[0] == sdk.COMM_SUCCESS
        assert PH.ping(port, 2)[1] == sdk.COMM_RX_TIMEOUT
        assert PH.ping(port, 1)[1] == sdk.COMM_SUCCESS  # the others answer
        while PH.ping(port, 2)[1] != sdk.COMM_SUCCESS:
            assert time.monotonic() - t0 < 2.0
        assert time.monotonic() - t0 >= BOOT_S
        assert PH.read2ByteTxRx(port, 2, 120)[0] < before
    with hand() as (_, sb):
        t0 = time.monotonic()
        sb.reboot(3)
        assert time.monotonic() - t0 >= BOOT_S and sb.ping(3) == 1020


def test_homing_offset_and_reverse_mode_move_the_registers_not_the_motor():
    """Present Position = Actual Position + Homing Offset (e-Manual, XM430 (20)); Reverse Mode
    (Drive Mode bit 0) inverts Goal and Present Position. They were stored and ignored."""
    with emulated() as bus, sdk_port(bus) as port:
        s1 = bus.servo(1)
        actual = s1.goals().goal_position
        assert PH.read4ByteTxRx(port, 1, 132)[0] == 2048 == actual
        assert PH.write4ByteTxRx(port, 1, 20, 100) == (0, 0)  # Homing Offset
        time.sleep(0.05)
        assert PH.read4ByteTxRx(port, 1, 132)[0] == 2148
        assert PH.write4ByteTxRx(port, 1, 20, 5000) == (0, 0)  # beyond +-1024: ignored
        time.sleep(0.05)
        assert PH.read4ByteTxRx(port, 1, 132)[0] == 2048
        assert PH.write4ByteTxRx(port, 1, 20, 0) == (0, 0)
        assert PH.write1ByteTxRx(port, 1, 10, 1) == (0, 0)  # Reverse Mode
        assert PH.write4ByteTxRx(port, 1, 116, 2048 + 300) == (0, 0)  # goal, reversed frame
        assert PH.write1ByteTxRx(port, 1, 64, 1) == (0, 0)
        wait_for(lambda: abs(PH.read4ByteTxRx(port, 1, 132)[0] - 2348) <= 2)
        assert abs(s1.goals().goal_position - (2048 - 300)) <= 1  # the motor turned CW
        assert abs(PH.read4ByteTxRx(port, 1, 132)[0] - 2348) <= 2


def test_a_stalled_servo_reports_its_pwm_and_raises_overload():
    """A servo held still at full current saturates its output: Present PWM at its limit, and
    after a persistent stall the Overload bit (5, in the factory Shutdown mask), torque off.
    It showed Present PWM 0 and never raised Overload."""
    from real.emulator.servo import OVERLOAD_S

    with emulated() as bus, sdk_port(bus) as port:
        assert PH.write1ByteTxRx(port, 1, 11, 0) == (0, 0)  # current mode
        assert PH.write1ByteTxRx(port, 1, 64, 1) == (0, 0)
        assert PH.write2ByteTxRx(port, 1, 102, 1193) == (0, 0)  # 3.2 A, the Current Limit
        time.sleep(0.1)
        pwm = PH.read2ByteTxRx(port, 1, 124)[0]
        assert pwm == 885  # 100 %: 3.2 A is more than the 2.3 A stall current at 12 V
        current = ct.current_to_a(ct.BY_NAME["present_current"].decode(
            PH.read2ByteTxRx(port, 1, 126)[0].to_bytes(2, "little")))
        assert current == pytest.approx(2.3, abs=0.01)
        assert PH.read1ByteTxRx(port, 1, 70)[0] == 0
        t0 = time.monotonic()
        while not PH.read1ByteTxRx(port, 1, 70)[0]:
            time.sleep(0.05)
            assert time.monotonic() - t0 < OVERLOAD_S + 1.0
        assert time.monotonic() - t0 >= OVERLOAD_S - 0.15
        assert PH.read1ByteTxRx(port, 1, 70)[0] == 1 << 5  # Overload
        assert PH.read1ByteTxRx(port, 1, 64)[0] == 0  # shut down
        _, _, error = PH.read1ByteTxRx(port, 1, 64)
        assert error & p.ERR_ALERT
        # a servo turning freely at no load also runs at full duty, with no load current
        s2 = bus.servo(2)
        s2.set_raw("torque_enable", 1)
        s2.set_present(2048, round(ct.SPEC.no_load_speed_rad_s / ct.SPEC.velocity_unit_rad_s), 0)
        assert s2.get("present_pwm") == pytest.approx(885, abs=3)
        s2.set_present(2048, 0, 0, now=0.0)
        s2.set_present(2048, 0, 0, now=10.0)
        assert s2.get("hardware_error_status") == 0


def test_a_late_status_is_never_taken_for_the_next_instructions_answer():
    """A status that comes after the host gave up on it (a loaded bus, a slow servo) was taken
    for the next instruction's answer: a write's status read back as a 1-byte read gave its CRC
    byte (an Operating Mode of 161). Every answer is now checked against its instruction (the
    ID and the length); a late one is skipped. Each read returns what was written, or a typed
    error."""
    rng = np.random.default_rng(11)
    wrong = []
    # a 4 ms LATENCY_TIMER: the window (~10 ms) closes long before the 40 ms late answer comes;
    # the settling after a timeout must outlast it whatever the latency timer
    with hand(faults="late=0.15", retries=2, latency_timer_ms=4) as (bus, sb):
        for _ in range(200):
            value = int(rng.integers(0, 4096))
            try:
                sb.write_raw(1, "goal_position", value)
                got = sb.read_raw(1, "goal_position")
                mode = sb.read_raw(2, "operating_mode")  # 1 byte: a stray status's CRC fits
            except (NoReplyError, CrcError):
                continue
            if got != value:
                wrong.append((value, got))
            if mode != 3:
                wrong.append(("mode", mode))
        assert bus.injected.get("late", 0) > 10
    assert wrong == []
