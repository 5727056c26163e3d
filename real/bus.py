"""The E-TRoll servo bus on the official dynamixel_sdk (Protocol 2.0), in SI units.

:class:`ServoBus` never talks to the bus in its constructor. ``open()`` opens the port;
``close()`` (and leaving the ``with`` block, whatever happened) first tries to turn the torque off
on every configured servo, then closes the port. Every failure is a typed
:class:`real.errors.DynamixelError` naming the ID and the address.

The control cycle is two calls: :meth:`ServoBus.read_states` (one Fast Sync Read of the 10-byte
block Present Current .. Present Position for all servos, one status packet, when the servos
answer it, :meth:`ServoBus.probe_fast_sync_read`; else one Sync Read) and
:meth:`ServoBus.write_goals` (one Bulk Write: each servo's goals as one contiguous block).
Positions are joint angles, rad: ``q = sign * (motor - zero)`` with the
motor angle ``raw * 2 pi / 4096`` and ``sign``/``zero`` from :class:`JointCalibration`; velocity
(rad/s) and current (A) carry the same sign. The palm servo reports its pinion angle; turning it
into a palm width is the caller's (``urdf.spec.GripperSpec.pinion_radius_m``).

Timing: the SDK's reply timeout is ``bytes * 10 bits / baud + 2 * LATENCY_TIMER + 2`` ms. The
SDK's ``LATENCY_TIMER`` (module ``dynamixel_sdk.port_handler``, 16 ms by default, a process-wide
setting) is set from :attr:`ServoBusConfig.latency_timer_ms` (1 ms) before the port opens, and
the adapter is asked for low-latency mode (an FTDI adapter's own latency timer is 16 ms by
default: when that request fails on a real USB adapter, a warning says to raise
``latency_timer_ms`` to 16; on a pseudo-terminal it always fails and does not matter).
"""

from __future__ import annotations

import io
import logging
import math
import os
import select
import termios
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

import dynamixel_sdk as sdk
import serial
from dynamixel_sdk import port_handler as sdk_port_handler
from dynamixel_sdk import protocol2_packet_handler as sdk_p2

from real import control_table as ct
from real.budget import DEFAULT_BAUD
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
from real.protocol import BROADCAST_ID, ERR_ALERT, MAX_ID

try:  # POSIX: tcflush errors on a vanished pty are termios.error, not OSError
    import termios

    _PORT_ERRORS: tuple[type[BaseException], ...] = (OSError, serial.SerialException,
                                                     termios.error)
except ImportError:  # pragma: no cover - Windows
    _PORT_ERRORS = (OSError, serial.SerialException)

log = logging.getLogger(__name__)

PROTOCOL_VERSION = 2.0
#: Baud rates the SDK's PortHandler accepts, bit/s (dynamixel_sdk.port_handler.getCFlagBaud).
SDK_BAUD_RATES = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600,
                  1000000, 1152000, 2000000, 2500000, 3000000, 3500000, 4000000)

_T = TypeVar("_T")


@dataclass(frozen=True)
class JointCalibration:
    """How one servo's motor angle maps to the joint: ``q = sign * (motor_rad - zero_rad)``.

    ``sign``: +1 or -1 (the servo's positive direction against the joint's); ``zero_rad``: the
    motor angle (raw * 2 pi / 4096) at joint zero, rad."""

    sign: int = 1
    zero_rad: float = 0.0

    def __post_init__(self) -> None:
        if self.sign not in (1, -1):
            raise ValueError(f"sign must be +1 or -1, got {self.sign!r}")
        if not math.isfinite(self.zero_rad):
            raise ValueError(f"zero_rad must be finite, got {self.zero_rad!r}")


@dataclass(frozen=True)
class ServoBusConfig:
    """Port, baud rate, IDs and calibration of a bus (configuration, not constants).

    ``latency_timer_ms``: the SDK's LATENCY_TIMER, ms (1 with a low-latency adapter or a pty;
    16, the SDK's default, for an FTDI adapter left at its default latency). ``retries``: how
    many times a read (ping, read, sync read) or a write is repeated after no reply or a corrupt
    reply (after waiting out the late answer: the same value written twice is harmless).
    ``model_number``: what :meth:`ServoBus.check_models` expects (1020, XM430-W350-R).
    ``fast_sync_read``: read the state block with Fast Sync Read when the servos answer it
    (:meth:`ServoBus.probe_fast_sync_read`); ``bulk_write``: send a tick's goals as one Bulk
    Write (False: one Sync Write per kind of goal, the layout before)."""

    port: str
    baud: int = DEFAULT_BAUD
    ids: tuple[int, ...] = (1, 2, 3)
    calibration: Mapping[int, JointCalibration] = field(default_factory=dict)
    latency_timer_ms: int = 1
    retries: int = 0
    model_number: int = ct.MODEL_NUMBER
    fast_sync_read: bool = True
    bulk_write: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.port, str) or not self.port:
            raise ValueError(f"port must be a device path such as /dev/ttyUSB0, got {self.port!r}")
        if self.baud not in SDK_BAUD_RATES:
            raise ValueError(f"baud {self.baud} not supported by dynamixel_sdk; choose from "
                             f"{', '.join(map(str, SDK_BAUD_RATES))}")
        ids = tuple(self.ids)
        object.__setattr__(self, "ids", ids)
        if not ids:
            raise ValueError("ids must name at least one servo")
        if len(set(ids)) != len(ids) or not all(isinstance(i, int) and 0 <= i <= MAX_ID
                                                for i in ids):
            raise ValueError(f"ids must be unique integers 0-{MAX_ID}, got {ids}")
        extra = set(self.calibration) - set(ids)
        if extra:
            raise ValueError(f"calibration for IDs not on the bus: {sorted(extra)}")
        if not isinstance(self.latency_timer_ms, int) or not 1 <= self.latency_timer_ms <= 255:
            raise ValueError(f"latency_timer_ms must be an integer 1-255, got "
                             f"{self.latency_timer_ms!r}")
        if not isinstance(self.retries, int) or not 0 <= self.retries <= 10:
            raise ValueError(f"retries must be an integer 0-10, got {self.retries!r}")

    def joint(self, dxl_id: int) -> JointCalibration:
        return self.calibration.get(dxl_id, JointCalibration())


@dataclass(frozen=True)
class ServoInfo:
    """What a ping tells: model number and firmware version."""

    model_number: int
    firmware_version: int


@dataclass(frozen=True)
class ServoState:
    """One servo's present state in joint SI units (see the module docstring); ``raw``: the
    (position, velocity, current) register values as read."""

    position_rad: float
    velocity_rad_s: float
    current_a: float
    raw: tuple[int, int, int] = (0, 0, 0)

    @property
    def torque_nm(self) -> float:
        """Joint torque estimated from the current (stall-point torque constant, an
        assumption at low current: see real.control_table)."""
        return ct.current_to_torque_nm(self.current_a)


@dataclass(frozen=True)
class Goal:
    """Goals for one servo; ``None`` leaves that goal unchanged.

    ``position_rad``: joint angle (Goal Position); ``current_a``: joint-signed current (Goal
    Current: the torque in current mode, the limit in current-based position mode);
    ``profile_velocity_rad_s``: the speed limit of position moves (>= 0; 0 = no limit)."""

    position_rad: float | None = None
    current_a: float | None = None
    profile_velocity_rad_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("position_rad", "current_a", "profile_velocity_rad_s"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and math.isfinite(v)):
                raise ValueError(f"Goal.{name} must be a finite number or None, got {v!r}")
        if self.profile_velocity_rad_s is not None and self.profile_velocity_rad_s < 0:
            raise ValueError(f"Goal.profile_velocity_rad_s must be >= 0, got "
                             f"{self.profile_velocity_rad_s}")


class _WaitingPortHandler(sdk.PortHandler):
    """The SDK's PortHandler, except that ``readPort`` waits in ``select`` (at most
    ``WAIT_S``) when no byte is waiting instead of returning at once.

    The SDK's receive loops call ``readPort`` until their timeout, and pyserial is opened with
    ``timeout=0``: unchanged, the host's thread spins a core and holds the GIL, which delays an
    emulator thread of the same process by up to the interpreter's switch interval (5 ms by
    default, longer than the reply window at LATENCY_TIMER = 1). Waiting in ``select`` returns
    as soon as a byte arrives, so it adds no latency, and it releases the core and the GIL."""

    #: Longest wait per readPort call, s (the SDK's timeouts may overshoot by this much).
    WAIT_S = 5e-4
    #: Bytes written to and read from the line since the port opened (ServoBus.traffic).
    bytes_out = 0
    bytes_in = 0
    #: When the bytes written so far will have left the adapter (monotonic s), and how long the
    #: last packet written waits behind earlier ones (s): a write that gets no status (a Sync
    #: or Bulk Write) returns before its bytes are on the wire, and a read sent right after it
    #: goes out only when they have (10 bits a byte at the port's baud rate).
    line_free_at = 0.0
    queued_s = 0.0

    def writePort(self, packet):  # noqa: N802 - the SDK's name
        now = time.monotonic()
        n = super().writePort(packet)
        self.bytes_out += n or 0
        start = max(now, self.line_free_at)
        self.queued_s = start - now
        self.line_free_at = start + (n or 0) * 10.0 / self.baudrate
        return n

    def setPacketTimeout(self, packet_length):  # noqa: N802 - the SDK's name
        """The SDK's reply window, which starts when the instruction is written, plus the time
        that instruction waits behind earlier bytes still on the wire."""
        super().setPacketTimeout(packet_length)
        self.packet_timeout += self.queued_s * 1e3  # the SDK's window is in ms

    def drop_input(self) -> None:
        """Discard what is waiting on the line before an instruction goes out: a status that
        arrived after its own instruction timed out (a loaded host, a slow servo) would be
        taken for the next instruction's reply (a write's status read as a 1-byte read gives
        its CRC byte as the value)."""
        try:
            self.ser.reset_input_buffer()
        except (AttributeError, OSError, ValueError, termios.error):
            pass  # a port that vanished: the instruction's own I/O says so (PortLostError)

    def readPort(self, length):  # noqa: N802 - the SDK's name
        ser = self.ser
        if not ser.in_waiting:
            try:
                select.select([ser.fileno()], [], [], self.WAIT_S)
            except (AttributeError, ValueError, io.UnsupportedOperation):
                pass  # no file descriptor (not POSIX): the SDK's own polling
        data = ser.read(length)
        self.bytes_in += len(data)
        return data


#: How long a late answer may still come after its instruction timed out, s (assumption: three
#: times an FTDI adapter's default 16 ms latency timer; a later one to a read of the same
#: length can still be taken for that read's answer: Protocol 2.0's statuses carry no address).
SETTLE_S = 0.050

_F = ct.BY_NAME
_STATE_ADDR = ct.STATE_BLOCK_ADDRESS
_STATE_LEN = ct.STATE_BLOCK_SIZE


class ServoBus:
    """The hand's Dynamixel bus: ``ServoBus("/dev/ttyUSB0")`` or ``ServoBus.from_config(cfg)``.

    Thread-safe (one lock around the port). See the module docstring for units and timing."""

    def __init__(self, port: str, baud: int = DEFAULT_BAUD, ids: Iterable[int] = (1, 2, 3), *,
                 calibration: Mapping[int, JointCalibration] | None = None,
                 latency_timer_ms: int = 1, retries: int = 0,
                 model_number: int = ct.MODEL_NUMBER, fast_sync_read: bool = True,
                 bulk_write: bool = True) -> None:
        self.config = ServoBusConfig(port=port, baud=baud, ids=tuple(ids),
                                     calibration=dict(calibration or {}),
                                     latency_timer_ms=latency_timer_ms, retries=retries,
                                     model_number=model_number, fast_sync_read=fast_sync_read,
                                     bulk_write=bulk_write)
        #: whether read_states uses Fast Sync Read: None until probed (then Sync Read)
        self.fast: bool | None = None
        self._lock = threading.RLock()
        self._port: Any = None
        self._ph: Any = sdk.PacketHandler(PROTOCOL_VERSION)
        self._sync_reads: dict[tuple[int, ...], Any] = {}
        self._modes: dict[int, int] = {}
        self._limits: dict[int, dict[str, int]] = {}

    @classmethod
    def from_config(cls, config: ServoBusConfig) -> ServoBus:
        return cls(config.port, config.baud, config.ids, calibration=config.calibration,
                   latency_timer_ms=config.latency_timer_ms, retries=config.retries,
                   model_number=config.model_number, fast_sync_read=config.fast_sync_read,
                   bulk_write=config.bulk_write)

    @property
    def ids(self) -> tuple[int, ...]:
        return self.config.ids

    @property
    def is_open(self) -> bool:
        return self._port is not None

    # --- port -----------------------------------------------------------------------------------

    def open(self) -> ServoBus:
        """Open the port at the configured baud rate (no instruction is sent)."""
        with self._lock:
            if self._port is not None:
                return self
            sdk_port_handler.LATENCY_TIMER = self.config.latency_timer_ms
            port = _WaitingPortHandler(self.config.port)
            try:
                ok = port.setBaudRate(self.config.baud)
            except _PORT_ERRORS as exc:
                raise PortLostError(self.config.port, f"could not open: {exc}") from exc
            if not ok:
                raise PortLostError(self.config.port, f"could not open at {self.config.baud} baud")
            self._set_low_latency(port)
            self._port = port
            self._sync_reads.clear()
            return self

    def _set_low_latency(self, port: Any) -> None:
        try:
            port.ser.set_low_latency_mode(True)
        except (ValueError, OSError, AttributeError, NotImplementedError) as exc:
            real_path = os.path.realpath(self.config.port)
            if not real_path.startswith("/dev/pts/") and self.config.latency_timer_ms < 16:
                log.warning("%s: low-latency mode not available (%s); with an FTDI adapter at "
                            "its default 16 ms latency set latency_timer_ms=16",
                            self.config.port, exc)

    def close(self, *, torque_off: bool = True) -> dict[int, str]:
        """Turn the torque off on every configured servo (whatever happened before), then close
        the port. Never raises for a servo that did not answer: returns ``{id: reason}`` of the
        servos whose torque-off was not confirmed (and logs them).

        ``torque_off=False`` only closes the port: for a listener that must send no write
        instruction at all (twin mode's passive mode, while other software drives the
        robot and owns its torque)."""
        with self._lock:
            if self._port is None:
                return {}
            if not torque_off:
                try:
                    self._port.closePort()
                except Exception:  # noqa: BLE001 - the port may already be gone
                    pass
                self._port = None
                return {}
            failures: dict[int, str] = {}
            lost = False
            try:
                for dxl_id in self.ids:
                    for _attempt in range(2):
                        try:
                            self._write(dxl_id, "torque_enable", 0, alert_ok=True)
                            failures.pop(dxl_id, None)
                            break
                        except Exception as exc:  # noqa: BLE001 - every servo gets its try
                            failures[dxl_id] = str(exc)
                            if isinstance(exc, PortLostError):
                                lost = True
                                break
                if failures and not lost:
                    try:  # last resort: every servo on the bus executes a broadcast write
                        self._sdk(lambda: self._ph.write1ByteTxOnly(
                            self._port, BROADCAST_ID, _F["torque_enable"].address, 0), None, 64)
                    except Exception:  # noqa: BLE001
                        pass
            finally:
                try:
                    self._port.closePort()
                except Exception:  # noqa: BLE001 - the port may already be gone
                    pass
                self._port = None
            for dxl_id, msg in failures.items():
                log.warning("torque off not confirmed on ID %d: %s", dxl_id, msg)
            return failures

    def __enter__(self) -> ServoBus:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- low level ------------------------------------------------------------------------------

    def _require_open(self) -> Any:
        if self._port is None:
            raise DynamixelError(f"port {self.config.port} is not open (call open() or use "
                                 "'with ServoBus(...)')")
        return self._port

    def _sdk(self, fn: Callable[[], _T], dxl_id: int | None, address: int | None) -> _T:
        """Run one SDK call, turning serial failures into PortLostError."""
        port = self._require_open()
        try:
            return fn()
        except _PORT_ERRORS as exc:
            raise PortLostError(self.config.port, exc, dxl_id, address) from exc
        finally:
            port.is_using = False

    def _check(self, result: int, error: int, dxl_id: int, address: int | None, *,
               alert_ok: bool = False) -> None:
        if result == sdk.COMM_RX_TIMEOUT:
            raise NoReplyError(dxl_id, address)
        if result == sdk.COMM_RX_CORRUPT:
            raise CrcError(dxl_id, address)
        if result != sdk.COMM_SUCCESS:
            raise DynamixelError(self._ph.getTxRxResult(result), dxl_id, address)
        if error & ERR_ALERT and not alert_ok:
            raise HardwareFaultError(dxl_id, self._hardware_status(dxl_id), address)
        if error & 0x7F:
            raise StatusError(dxl_id, address, error)

    def _drop_input(self) -> None:
        drop = getattr(self._port, "drop_input", None)
        if drop is not None:
            drop()

    def _retrying(self, fn: Callable[[], _T]) -> _T:
        for attempt in range(self.config.retries + 1):
            try:
                return fn()
            except (NoReplyError, CrcError):
                if attempt == self.config.retries:
                    raise
                self._settle()
        raise AssertionError("unreachable")

    def _hardware_status(self, dxl_id: int) -> int | None:
        """Hardware Error Status (70), or None if it cannot be read."""
        f = _F["hardware_error_status"]
        try:
            data = self._read_bytes(dxl_id, f.address, f.size, alert_ok=True)
        except DynamixelError:
            return None
        return f.decode(data)

    def _settle(self) -> None:
        """After an instruction got no answer or a corrupt one: wait out the time in which its
        answer may still come (:data:`SETTLE_S`, or twice the SDK's latency allowance and 5 ms
        when longer), then drop what arrived, so that neither the retry nor a later read of the
        same length takes the late answer for its own (a status does not name its address)."""
        time.sleep(max(SETTLE_S, (2 * self.config.latency_timer_ms + 5) * 1e-3))
        self._drop_input()

    def _transact(self, dxl_id: int, instruction: int, params: bytes,
                  answer_len: int) -> tuple[int, int, bytes]:
        """One instruction to ``dxl_id`` and its status: (the SDK's result, the error field, the
        status's parameters). The SDK's own ``txRxPacket`` takes any status from the ID; here a
        status whose length is neither the answer's nor an error's (no parameters) is a late
        answer to an earlier instruction and is skipped while this one's window lasts (a
        write's status read as a 1-byte read gave its CRC byte as the value)."""
        port = self._port
        tx = [0] * (len(params) + 10)
        n = len(params) + 3
        tx[sdk_p2.PKT_ID] = dxl_id
        tx[sdk_p2.PKT_LENGTH_L], tx[sdk_p2.PKT_LENGTH_H] = n & 0xFF, n >> 8
        tx[sdk_p2.PKT_INSTRUCTION] = instruction
        tx[sdk_p2.PKT_PARAMETER0:sdk_p2.PKT_PARAMETER0 + len(params)] = list(params)
        result = self._ph.txPacket(port, tx)
        if result != sdk.COMM_SUCCESS:
            return result, 0, b""
        # the window: the SDK's (the answer's bytes, twice LATENCY_TIMER, 2 ms) and the
        # instruction's own bytes, which are still on the wire when txPacket returns (at
        # 57600 baud a write's 12 bytes take 2.1 ms, as much as the SDK's margin at 1 ms)
        port.setPacketTimeout(answer_len + 11 + len(params) + 10)
        first = sdk_p2.PKT_PARAMETER0 + 1
        while True:
            rx, result = self._ph.rxPacket(port, False)
            if result != sdk.COMM_SUCCESS:
                return result, 0, b""
            got = (rx[sdk_p2.PKT_LENGTH_L] | rx[sdk_p2.PKT_LENGTH_H] << 8) - 4
            error = rx[sdk_p2.PKT_ERROR]
            if rx[sdk_p2.PKT_ID] == dxl_id and (got == answer_len or (got == 0 and error & 0x7F)):
                return result, error, bytes(rx[first:first + got])

    def _read_bytes(self, dxl_id: int, address: int, length: int, *,
                    alert_ok: bool = False) -> bytes:
        params = bytes([address & 0xFF, address >> 8, length & 0xFF, length >> 8])

        def once() -> bytes:
            self._drop_input()
            result, error, data = self._sdk(
                lambda: self._transact(dxl_id, sdk.INST_READ, params, length), dxl_id, address)
            self._check(result, error, dxl_id, address, alert_ok=alert_ok)
            if len(data) != length:
                raise CrcError(dxl_id, address)
            return data

        with self._lock:
            return self._retrying(once)

    def _write_bytes(self, dxl_id: int, address: int, data: bytes, *,
                     alert_ok: bool = False) -> None:
        params = bytes([address & 0xFF, address >> 8]) + bytes(data)

        def once() -> None:
            self._drop_input()
            result, error, _ = self._sdk(lambda: self._transact(
                dxl_id, sdk.INST_WRITE, params, 0), dxl_id, address)
            self._check(result, error, dxl_id, address, alert_ok=alert_ok)

        # a write whose answer did not come (or came corrupt) is made again, as a read is:
        # writing the same value twice is harmless for every item the host writes
        with self._lock:
            self._retrying(once)

    def _write(self, dxl_id: int, name: str, raw: int, *, alert_ok: bool = False) -> None:
        f = ct.field(name)
        self._write_bytes(dxl_id, f.address, f.encode(raw), alert_ok=alert_ok)

    def _check_id(self, dxl_id: int) -> None:
        if dxl_id not in self.ids:
            raise ValueError(f"ID {dxl_id} is not on this bus (ids {self.ids})")

    # --- public: single servo -------------------------------------------------------------------

    def read_raw(self, dxl_id: int, name: str) -> int:
        """One control-table item of one servo, raw units (one Read)."""
        f = ct.field(name)
        return f.decode(self._read_bytes(dxl_id, f.address, f.size))

    def write_raw(self, dxl_id: int, name: str, raw: int) -> None:
        """Write one item (one Write, acknowledged). ``ValueError`` for a read-only item or a
        value outside its documented range; a refusal by the servo is a StatusError."""
        f = ct.field(name)
        if not f.writable:
            raise ValueError(f"{name} (address {f.address}) is read-only")
        if not f.in_range(int(raw)):
            lo, hi = f.raw_range
            raise ValueError(f"{name}: {raw} outside {lo}..{hi}")
        self._write(dxl_id, name, int(raw))

    def hardware_error(self, dxl_id: int) -> tuple[str, ...]:
        """Names of the bits set in Hardware Error Status (70) of one servo (empty: none)."""
        f = _F["hardware_error_status"]
        return ct.decode_hardware_error(f.decode(self._read_bytes(dxl_id, f.address, f.size,
                                                                  alert_ok=True)))

    def ping(self, dxl_id: int) -> int:
        """Model number of servo ``dxl_id`` (NoReplyError if it does not answer)."""
        if not 0 <= dxl_id <= MAX_ID:
            raise ValueError(f"ID must be 0-{MAX_ID}, got {dxl_id}")

        def once() -> int:
            self._drop_input()
            result, error, info = self._sdk(lambda: self._transact(dxl_id, sdk.INST_PING, b"", 3),
                                            dxl_id, None)
            self._check(result, error, dxl_id, None, alert_ok=True)
            return info[0] | info[1] << 8

        with self._lock:
            return self._retrying(once)

    def scan(self, ids: Iterable[int] | None = None) -> dict[int, ServoInfo]:
        """Which servos answer, with model and firmware. ``ids=None``: one broadcast ping (every
        ID on the bus; the SDK waits its full window, ~1.4 s at 57600 baud); else a unicast ping
        and a firmware read per ID, absent IDs left out."""
        with self._lock:
            if ids is None:
                found, result = self._sdk(lambda: self._ph.broadcastPing(self._port),
                                          BROADCAST_ID, None)
                if result not in (sdk.COMM_SUCCESS, sdk.COMM_RX_TIMEOUT):
                    log.warning("broadcast ping: %s", self._ph.getTxRxResult(result))
                return {int(i): ServoInfo(int(v[0]), int(v[1])) for i, v in sorted(found.items())}
            out = {}
            fw = _F["firmware_version"]
            for dxl_id in ids:
                try:
                    model = self.ping(dxl_id)
                except (NoReplyError, CrcError):
                    continue
                firmware = fw.decode(self._read_bytes(dxl_id, fw.address, fw.size,
                                                      alert_ok=True))
                out[dxl_id] = ServoInfo(model, firmware)
            return out

    def check_models(self) -> dict[int, int]:
        """Ping every configured servo: ``{id: model}``; NoReplyError for an absent one,
        WrongModelError for a model other than the configured one (1020)."""
        with self._lock:
            models = {dxl_id: self.ping(dxl_id) for dxl_id in self.ids}
        for dxl_id, model in models.items():
            if model != self.config.model_number:
                raise WrongModelError(dxl_id, model, self.config.model_number)
        return models

    def reboot(self, dxl_id: int, wait_s: float = 2.0) -> None:
        """Reboot one servo (clears a hardware error; the torque comes back off) and wait until
        it answers a ping again (NoReplyError after ``wait_s``)."""
        self._check_id(dxl_id)
        with self._lock:
            result, error = self._sdk(lambda: self._ph.reboot(self._port, dxl_id), dxl_id, None)
            self._check(result, error, dxl_id, None, alert_ok=True)
            self._modes.pop(dxl_id, None)
            deadline = time.monotonic() + wait_s
            while True:
                try:
                    self.ping(dxl_id)
                    return
                except (NoReplyError, CrcError):
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.01)

    def set_torque(self, ids: Iterable[int] | int, on: bool) -> None:
        """Torque Enable on or off, one acknowledged Write per servo (a servo with a latched
        hardware error raises HardwareFaultError when turned on)."""
        ids = (ids,) if isinstance(ids, int) else tuple(ids)
        for dxl_id in ids:
            self._check_id(dxl_id)
        with self._lock:
            for dxl_id in ids:
                self._write(dxl_id, "torque_enable", int(bool(on)), alert_ok=not on)
                if on and self.read_raw(dxl_id, "torque_enable") != 1:
                    raise HardwareFaultError(dxl_id, self._hardware_status(dxl_id),
                                             _F["torque_enable"].address)

    def operating_mode(self, dxl_id: int) -> int:
        """Operating Mode (11) read from the servo."""
        mode = self.read_raw(dxl_id, "operating_mode")
        self._modes[dxl_id] = mode
        return mode

    def set_operating_mode(self, dxl_id: int, mode: int, *,
                           enable_torque: bool | None = None) -> None:
        """Change the Operating Mode safely: read the torque state, Profile Velocity, Profile
        Acceleration and Goal Current; torque off; write the mode and read it back; write back
        the profile and goal current that the change reset (datasheet); in a position mode set
        Goal Position to Present Position so that the servo holds where it is; then torque on
        again if it was on (``enable_torque`` overrides)."""
        self._check_id(dxl_id)
        if mode not in ct.OPERATING_MODES:
            raise ValueError(f"operating mode {mode!r} unknown; choose from "
                             + ", ".join(f"{k} ({v})" for k, v in ct.OPERATING_MODES.items()))
        with self._lock:
            was_on = bool(self.read_raw(dxl_id, "torque_enable"))
            kept = {name: self.read_raw(dxl_id, name) for name in
                    ("profile_velocity", "profile_acceleration", "goal_current")}
            if was_on:
                self._write(dxl_id, "torque_enable", 0)
            self._write(dxl_id, "operating_mode", mode)
            back = self.read_raw(dxl_id, "operating_mode")
            if back != mode:
                raise DynamixelError(f"operating mode read back as {back}, wrote {mode}", dxl_id,
                                     _F["operating_mode"].address)
            self._modes[dxl_id] = mode
            for name, value in kept.items():
                if self.read_raw(dxl_id, name) != value:
                    self._write(dxl_id, name, value)
            torque = was_on if enable_torque is None else enable_torque
            if torque:
                if mode in (ct.POSITION_MODE, ct.EXTENDED_POSITION_MODE,
                            ct.CURRENT_BASED_POSITION_MODE):
                    self._write(dxl_id, "goal_position", self.read_raw(dxl_id,
                                                                       "present_position"))
                self.set_torque(dxl_id, True)

    def load_limits(self, ids: Iterable[int] | None = None) -> dict[int, dict[str, int]]:
        """Read Operating Mode and the EEPROM limits (position, current, velocity) of each servo,
        raw units, and keep them: :meth:`write_goals` then refuses goals beyond them (a Sync Write
        gets no reply, so a servo would otherwise drop an out-of-limit goal silently)."""
        ids = self.ids if ids is None else tuple(ids)
        out = {}
        with self._lock:
            for dxl_id in ids:
                self._check_id(dxl_id)
                lim = {name: self.read_raw(dxl_id, name) for name in
                       ("min_position_limit", "max_position_limit", "current_limit",
                        "velocity_limit", "pwm_limit")}
                self._modes[dxl_id] = self.read_raw(dxl_id, "operating_mode")
                self._limits[dxl_id] = lim
                out[dxl_id] = dict(lim)
        return out

    # --- the control cycle ----------------------------------------------------------------------

    def _sync_read(self, ids: tuple[int, ...]) -> Any:
        grp = self._sync_reads.get(ids)
        if grp is None:
            grp = sdk.GroupSyncRead(self._port, self._ph, _STATE_ADDR, _STATE_LEN)
            for dxl_id in ids:
                grp.addParam(dxl_id)
            self._sync_reads[ids] = grp
        return grp

    def read_states(self, ids: Iterable[int] | None = None) -> dict[int, ServoState]:
        """Present position, velocity and current of ``ids`` (default: all) in joint SI units,
        from ONE Sync Read of addresses 126-135.

        The instruction goes out through ``GroupSyncRead.txPacket``; the status packets are then
        received with the SDK's ``rxPacket`` and kept by ID with their error fields
        (``GroupSyncRead.rxPacket`` drops the error field, which carries the Alert bit, and
        cannot say which ID was missing). Raises MissingServoError naming the IDs that did not
        answer, CrcError if a reply was corrupted, HardwareFaultError (with Hardware Error Status
        decoded) if a reply had the Alert bit, StatusError for another error number."""
        ids = self.ids if ids is None else tuple(ids)
        if not ids:
            raise ValueError("read_states needs at least one ID")
        for dxl_id in ids:
            self._check_id(dxl_id)
        with self._lock:
            return self._retrying(lambda: self._read_states_once(ids))

    def traffic(self) -> tuple[int, int]:
        """(bytes written, bytes read) on the line since the port opened (0, 0 when closed): the
        host's own count of what its instructions and the servos' statuses took."""
        port = self._port
        return (0, 0) if port is None else (port.bytes_out, port.bytes_in)

    def probe_fast_sync_read(self, ids: Iterable[int] | None = None) -> bool:
        """Whether the servos answer Fast Sync Read (0x8A: every servo's block in one status
        packet), tried once on the state block; :meth:`read_states` uses it from then on when
        they do and ``config.fast_sync_read`` allows. Firmware that does not know it gets no
        answer (an Instruction error or silence), so this is asked, not assumed. Reads only."""
        ids = self.ids if ids is None else tuple(ids)
        with self._lock:
            self._require_open()
            self.fast = bool(self.config.fast_sync_read and self._read_fast(ids) is not None)
            if self.config.fast_sync_read and not self.fast:
                log.info("%s: the servos do not answer Fast Sync Read; using Sync Read",
                         self.config.port)
            return self.fast

    def _read_fast(self, ids: tuple[int, ...]) -> dict[int, tuple[int, bytes]] | None:
        """One Fast Sync Read of the state block: ``{id: (error, block)}``, or None when it
        failed in any way (the caller then reads with a Sync Read, which names what failed)."""
        grp = self._sync_read(ids)
        self._drop_input()
        if self._sdk(grp.fastSyncReadTxPacket, None, _STATE_ADDR) != sdk.COMM_SUCCESS:
            return None
        size = _STATE_LEN + 4  # per servo: error, ID, the block, its CRC
        # the window for the answer and the instruction still on the wire (see _transact)
        self._port.setPacketTimeout(8 + size * len(ids) + 14 + len(ids))
        raw, result, _ = self._sdk(lambda: self._ph.fastSyncReadRx(
            self._port, BROADCAST_ID, size * len(ids)), None, _STATE_ADDR)
        if result != sdk.COMM_SUCCESS or len(raw) < size * len(ids):
            return None
        got = {}
        for k in range(len(ids)):
            at = k * size
            got[raw[at + 1]] = (raw[at], bytes(raw[at + 2:at + 2 + _STATE_LEN]))
        return got if set(got) == set(ids) else None

    def _read_states_once(self, ids: tuple[int, ...]) -> dict[int, ServoState]:
        self._require_open()
        if self.fast:
            fast = self._read_fast(ids)
            if fast is not None:
                return self._states(ids, fast)
        grp = self._sync_read(ids)
        self._drop_input()
        result = self._sdk(grp.txPacket, None, _STATE_ADDR)
        if result != sdk.COMM_SUCCESS:
            raise DynamixelError(f"sync read not sent: {self._ph.getTxRxResult(result)}", None,
                                 _STATE_ADDR)
        # the window for every status and the instruction still on the wire (see _transact)
        self._port.setPacketTimeout((11 + _STATE_LEN) * len(ids) + 14 + len(ids))
        got: dict[int, tuple[int, bytes]] = {}
        corrupt = 0
        wanted = set(ids)
        while len(got) < len(ids):
            pkt, res = self._sdk(lambda: self._ph.rxPacket(self._port, False), None, _STATE_ADDR)
            if res == sdk.COMM_SUCCESS:
                dxl_id = pkt[4]
                if dxl_id in wanted and dxl_id not in got:
                    got[dxl_id] = (pkt[8], bytes(pkt[9:9 + _STATE_LEN]))
            elif res == sdk.COMM_RX_CORRUPT:
                corrupt += 1
                if self._port.packet_timeout == 0:  # the SDK's window has closed
                    break
            else:
                break
        missing = tuple(i for i in ids if i not in got)
        if missing:
            if corrupt:
                raise CrcError(missing[0], _STATE_ADDR)
            raise MissingServoError(missing, _STATE_ADDR, tuple(i for i in ids if i in got))
        return self._states(ids, got)

    def _states(self, ids: tuple[int, ...],
                got: Mapping[int, tuple[int, bytes]]) -> dict[int, ServoState]:
        """The states from each servo's (error field, state block), or the typed error of the
        first servo whose reply says one."""
        for dxl_id in ids:
            error, _ = got[dxl_id]
            if error & ERR_ALERT:
                raise HardwareFaultError(dxl_id, self._hardware_status(dxl_id), _STATE_ADDR)
        for dxl_id in ids:
            error, data = got[dxl_id]
            if error & 0x7F:
                raise StatusError(dxl_id, _STATE_ADDR, error, "sync read")
            if len(data) != _STATE_LEN:
                raise CrcError(dxl_id, _STATE_ADDR)
        return {dxl_id: self._state(dxl_id, got[dxl_id][1]) for dxl_id in ids}

    def _state(self, dxl_id: int, block: bytes) -> ServoState:
        def item(name: str) -> int:
            f = _F[name]
            k = f.address - _STATE_ADDR
            return f.decode(block[k:k + f.size])

        pos, vel, cur = item("present_position"), item("present_velocity"), item("present_current")
        cal = self.config.joint(dxl_id)
        return ServoState(
            position_rad=cal.sign * (ct.position_to_rad(pos) - cal.zero_rad),
            velocity_rad_s=cal.sign * ct.velocity_to_rad_s(vel),
            current_a=cal.sign * ct.current_to_a(cur),
            raw=(pos, vel, cur),
        )

    def goal_to_raw(self, dxl_id: int, goal: Goal) -> dict[str, int]:
        """The register values ``goal`` becomes for servo ``dxl_id`` (validated: ValueError
        beyond the documented ranges or the limits read by :meth:`load_limits`)."""
        self._check_id(dxl_id)
        cal = self.config.joint(dxl_id)
        lim = self._limits.get(dxl_id)
        mode = self._modes.get(dxl_id)
        out: dict[str, int] = {}
        if goal.profile_velocity_rad_s is not None:
            out["profile_velocity"] = ct.rad_s_to_profile_velocity(goal.profile_velocity_rad_s)
        if goal.current_a is not None:
            raw = _F["goal_current"].from_si(cal.sign * goal.current_a)
            bound = lim["current_limit"] if lim else ct.SPEC.current_limit_units
            if abs(raw) > bound:
                raise ValueError(f"ID {dxl_id}: goal current {goal.current_a:g} A is {raw} units, "
                                 f"beyond the Current Limit {bound}")
            out["goal_current"] = raw
        if goal.position_rad is not None:
            motor = cal.zero_rad + cal.sign * goal.position_rad
            raw = _F["goal_position"].from_si(motor)
            if lim and mode == ct.POSITION_MODE and not (
                    lim["min_position_limit"] <= raw <= lim["max_position_limit"]):
                raise ValueError(f"ID {dxl_id}: goal {goal.position_rad:g} rad is {raw} units, "
                                 f"outside the position limits {lim['min_position_limit']}.."
                                 f"{lim['max_position_limit']}")
            out["goal_position"] = raw
        return out

    def write_goals(self, goals: Mapping[int, Goal]) -> None:
        """Send goals in SI units. With ``config.bulk_write``: ONE Bulk Write, each servo's
        items as one block in address order (Profile Velocity 112 and Goal Position 116 are
        contiguous, so a move's new profile lands with its goal; a servo given Goal Current
        (102) and a position as well gets its current in a first Bulk Write). Else one Sync
        Write per kind present, in the order profile velocity, goal current, goal position.
        Everything is validated before anything is sent."""
        raws = {dxl_id: self.goal_to_raw(dxl_id, g) for dxl_id, g in goals.items()}
        with self._lock:
            self._require_open()
            if self.config.bulk_write:
                self._bulk_write_goals(raws)
                return
            for name in ("profile_velocity", "goal_current", "goal_position"):
                entries = {i: r[name] for i, r in raws.items() if name in r}
                if not entries:
                    continue
                f = _F[name]
                grp = sdk.GroupSyncWrite(self._port, self._ph, f.address, f.size)
                for dxl_id, raw in entries.items():
                    grp.addParam(dxl_id, list(f.encode(raw)))
                result = self._sdk(grp.txPacket, None, f.address)
                if result != sdk.COMM_SUCCESS:
                    raise DynamixelError(f"sync write not sent: "
                                         f"{self._ph.getTxRxResult(result)}", None, f.address)

    def _bulk_write_goals(self, raws: Mapping[int, Mapping[str, int]]) -> None:
        blocks: dict[int, list[tuple[int, bytes]]] = {}  # per servo: contiguous (address, data)
        for dxl_id, items in raws.items():
            out: list[tuple[int, bytes]] = []
            for f in sorted((_F[name] for name in items), key=lambda f: f.address):
                data = f.encode(items[f.name])
                if out and out[-1][0] + len(out[-1][1]) == f.address:
                    out[-1] = (out[-1][0], out[-1][1] + data)
                else:
                    out.append((f.address, data))
            if out:
                blocks[dxl_id] = out
        while blocks:  # one block per servo and Bulk Write (the e-Manual's rule)
            grp = sdk.GroupBulkWrite(self._port, self._ph)
            for dxl_id in list(blocks):
                address, data = blocks[dxl_id].pop(0)
                grp.addParam(dxl_id, address, len(data), list(data))
                if not blocks[dxl_id]:
                    del blocks[dxl_id]
            result = self._sdk(grp.txPacket, None, None)
            if result != sdk.COMM_SUCCESS:
                raise DynamixelError(f"bulk write not sent: {self._ph.getTxRxResult(result)}")
