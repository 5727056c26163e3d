"""The bus budget of a control tick: how long its packets take on the wire at the servos' baud
rate and Return Delay Time, against the tick's period.

Protocol 2.0 (ROBOTIS e-Manual, "DYNAMIXEL Protocol 2.0"): an instruction packet is a 4-byte
header (FF FF FD 00), the ID, a 2-byte length, the instruction, its parameters and a 2-byte
CRC: 10 bytes and the parameters; a status packet adds the error byte: 11 and the parameters
(byte stuffing, FF FF FD in the data, is rare and not counted). A byte is 10 bits on the wire
(8N1: a start bit, 8 data bits, a stop bit). A servo sends its status after its Return Delay
Time (control table address 9, 2 us a unit, 250 = 0.5 ms from the factory); a Sync Read's
servos answer one after another, each after its own delay.

A tick of :class:`real.hardware.HardwareGripper` reads the state block of the three servos and
writes its goals (:meth:`real.bus.ServoBus.read_states`, :meth:`~real.bus.ServoBus.write_goals`):
at its largest, Profile Velocity and Goal Position for the pulling finger and the palm, Goal
Current for the pushing finger (:func:`table_i_tick`). As first built, one Sync Read (three
status packets) and one Sync Write per goal kind: 145 bytes and three return delays, 26.7 ms at
the factory 57600 baud with its 0.5 ms Return Delay Time, more than the 22.2 ms of a 45 Hz tick.
Now one Fast Sync Read (one status packet: per servo its error, ID, data and CRC) and one Bulk
Write (each servo's goals as one block: Profile Velocity 112 and Goal Position 116 are
contiguous): 110 bytes and one return delay, 19.6 ms at 57600 (still more than half the tick),
1.10 ms at 1 Mbaud with Return Delay Time 0. An Indirect Address block would not save more: the
state block is already contiguous and each servo's goals are one block.

The wire is not the only wait: a USB serial adapter holds what it received until its latency
timer expires or its buffer fills (an FTDI chip such as the U2D2's: 16 ms by default on Linux,
``/sys/bus/usb-serial/devices/ttyUSB0/latency_timer``), and a tick waits for its statuses once
(one Sync Read). :func:`usb_latency_timer_ms` reads it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from real import control_table as ct

#: Bytes of an instruction packet besides its parameters (header 4, ID, length 2,
#: instruction, CRC 2: e-Manual, Protocol 2.0 "Instruction Packet").
INSTRUCTION_OVERHEAD = 10
#: Bytes of a status packet besides its parameters (an instruction packet's and the error byte).
STATUS_OVERHEAD = 11
#: Bits on the wire a byte (8N1: start, 8 data, stop; e-Manual, "Communication").
BITS_PER_BYTE = 10
#: Sync Read / Sync Write parameters before the per-servo data: start address 2, length 2.
SYNC_HEADER = 4
#: Bulk Write parameters per servo before its data: ID, start address 2, length 2.
BULK_ENTRY = 5
#: Fast Sync Read status bytes per servo besides its data: error, ID, CRC 2.
FAST_READ_ENTRY = 4
#: Fast Sync Read status bytes besides the servos' entries: header 4, ID, length 2, instruction.
FAST_READ_OVERHEAD = 8
#: The E-TRoll's bus rate, bit/s: what ``etroll hw setup`` gives the servos (Baud Rate 3), and
#: the host's default. The XM430's factory 57600 cannot carry the 45 Hz tick (:func:`table_i_tick`).
DEFAULT_BAUD = 1_000_000


def sync_read_bytes(n_servos: int, length: int) -> tuple[int, int]:
    """(instruction bytes, status bytes) of a Sync Read of ``length`` bytes from ``n_servos``."""
    return (INSTRUCTION_OVERHEAD + SYNC_HEADER + n_servos,
            n_servos * (STATUS_OVERHEAD + length))


def sync_write_bytes(n_servos: int, length: int) -> int:
    """Bytes of a Sync Write of ``length`` bytes to each of ``n_servos`` (no status)."""
    return INSTRUCTION_OVERHEAD + SYNC_HEADER + n_servos * (1 + length)


def fast_sync_read_bytes(n_servos: int, length: int) -> tuple[int, int]:
    """(instruction bytes, status bytes) of a Fast Sync Read: the instruction is a Sync Read's,
    the answer one packet."""
    return (INSTRUCTION_OVERHEAD + SYNC_HEADER + n_servos,
            FAST_READ_OVERHEAD + n_servos * (FAST_READ_ENTRY + length))


def bulk_write_bytes(lengths: list[int]) -> int:
    """Bytes of a Bulk Write of one block of each length (no status)."""
    return INSTRUCTION_OVERHEAD + sum(BULK_ENTRY + n for n in lengths)


@dataclass(frozen=True)
class TickBudget:
    """A tick's packets on the wire: bytes out and in, status packets, and the time they take
    at ``baud`` with each status after ``return_delay_s``, against ``period_s``."""

    baud: int
    return_delay_s: float
    tx_bytes: int
    rx_bytes: int
    statuses: int
    period_s: float
    fast_sync_read: bool = True

    @property
    def wire_s(self) -> float:
        return (self.tx_bytes + self.rx_bytes) * BITS_PER_BYTE / self.baud

    @property
    def bus_s(self) -> float:
        """Wire time and the return delays: the least time the tick's bus traffic can take."""
        return self.wire_s + self.statuses * self.return_delay_s

    @property
    def fits(self) -> bool:
        """The traffic leaves at least half the period to the host (its controller, the taxel
        stream, the scheduler's jitter)."""
        return self.bus_s <= 0.5 * self.period_s

    def advice(self) -> str:
        """One sentence: whether the tick fits, and what to change when it does not."""
        share = self.bus_s / self.period_s
        head = (f"a tick's {self.tx_bytes + self.rx_bytes} bytes and {self.statuses} return "
                f"delays take {self.bus_s * 1e3:.1f} ms at {self.baud} baud with Return Delay "
                f"Time {self.return_delay_s * 1e6:.0f} us: {share:.0%} of the "
                f"{self.period_s * 1e3:.1f} ms tick")
        if self.fits:
            return head
        fast = table_i_tick(1_000_000, 0.0, self.period_s)
        return (f"{head}, which does not fit (at most half the tick is left to the bus); at "
                f"1000000 baud with Return Delay Time 0 it takes {fast.bus_s * 1e3:.1f} ms: "
                "`etroll hw setup` sets the servos so (Baud Rate, address 8, to 3; Return Delay "
                "Time, address 9, to 0), then give --baud 1000000")


def table_i_tick(baud: int, return_delay_s: float, period_s: float, n_servos: int = 3, *,
                 fast_sync_read: bool = True, bulk_write: bool = True) -> TickBudget:
    """The largest tick of :class:`real.hardware.HardwareGripper`: the read of the state block
    (:data:`real.control_table.STATE_BLOCK_SIZE` bytes a servo; a Fast Sync Read, one status, or
    a Sync Read, one a servo) and the goals: Profile Velocity and Goal Position to the pulling
    finger and the palm, Goal Current to the pushing finger (one Bulk Write, or a Sync Write
    per kind)."""
    if not (isinstance(baud, int) and baud > 0):
        raise ValueError(f"baud must be a positive integer, got {baud!r}")
    if not (return_delay_s >= 0 and period_s > 0):
        raise ValueError("return_delay_s must be >= 0 and period_s > 0")
    block = ct.STATE_BLOCK_SIZE
    tx, rx = (fast_sync_read_bytes if fast_sync_read else sync_read_bytes)(n_servos, block)
    statuses = 1 if fast_sync_read else n_servos
    size = {name: ct.BY_NAME[name].size for name in ("profile_velocity", "goal_current",
                                                     "goal_position")}
    if bulk_write:
        moving = size["profile_velocity"] + size["goal_position"]  # 112..119, one block
        tx += bulk_write_bytes([moving, size["goal_current"], moving])
    else:
        tx += (sync_write_bytes(2, size["profile_velocity"])
               + sync_write_bytes(1, size["goal_current"])
               + sync_write_bytes(2, size["goal_position"]))
    return TickBudget(baud, return_delay_s, tx, rx, statuses, period_s, fast_sync_read)


def usb_latency_timer_ms(port: str) -> int | None:
    """The latency timer of the USB serial adapter behind ``port`` (ms, Linux sysfs), or None
    when there is none to read (a pseudo-terminal, a native UART, another OS)."""
    name = Path(os.path.realpath(port)).name
    path = Path("/sys/bus/usb-serial/devices") / name / "latency_timer"
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def latency_advice(port: str, timer_ms: int) -> str:
    """What a latency timer above 1 ms costs and the command that sets it to 1 ms."""
    name = Path(os.path.realpath(port)).name
    return (f"{port}: the USB adapter's latency timer is {timer_ms} ms (each Sync Read waits up "
            f"to that for its statuses); set it to 1 ms: echo 1 | sudo tee "
            f"/sys/bus/usb-serial/devices/{name}/latency_timer")
