"""The time of the emulated servos' half-duplex line.

A pseudo-terminal moves bytes at memory speed; a Dynamixel TTL bus moves them at its baud rate, 10
bits a byte (8N1), one talker at a time (ROBOTIS e-Manual, "DYNAMIXEL Protocol 2.0" and the
XM430-W350-R's "Communication Circuit"). :class:`Wire` keeps when the line is next free and says
when a packet's last byte is on it:

* an instruction from the host ends ``n * 10 / baud`` after it began, and it begins when the
  emulator first sees it or when the line is free, whichever is later (the emulator sees a packet a
  moment after the host wrote it, so the modelled time is never less than the wire's);
* a status begins after the servo's Return Delay Time (address 9, 2 us a unit) counted from the
  end of the instruction or of the previous status, so a Sync Read's servos answer one after
  another, and ends ``m * 10 / baud`` later.

The emulated bus writes each status to the pty when its last byte would arrive, so the host
waits at least the real round trip. A servo hears the host only when the host's line speed (the
pty's termios speed, :meth:`real.emulator.terminal.Pty.speed`) matches the rate its Baud Rate
register (address 8) holds within :data:`BAUD_TOLERANCE`.
"""

from __future__ import annotations

from real.budget import BITS_PER_BYTE

#: Largest relative difference between the host's and a servo's baud rate that still decodes:
#: "less than 3 % of the baud rate error margin will not affect UART communication" (e-Manual,
#: control table, Baud Rate (8)).
BAUD_TOLERANCE = 0.03


def hears(host_baud: int | None, servo_baud: int) -> bool:
    """Whether a servo at ``servo_baud`` decodes a host at ``host_baud`` (bit/s; None: the speed
    is unknown, and the servo is taken to hear it)."""
    if host_baud is None:
        return True
    return abs(host_baud - servo_baud) <= BAUD_TOLERANCE * servo_baud


def packet_time_s(n_bytes: int, baud: int) -> float:
    """Seconds ``n_bytes`` take on the line at ``baud`` bit/s."""
    return n_bytes * BITS_PER_BYTE / baud


class Wire:
    """When the line is next free, in :func:`time.monotonic` seconds; not thread-safe (the bus
    thread owns it)."""

    def __init__(self) -> None:
        self.free_at = 0.0

    def receive(self, n_bytes: int, seen_at: float, baud: int) -> float:
        """An instruction of ``n_bytes`` first seen at ``seen_at``: when its last byte is in."""
        end = max(seen_at, self.free_at) + packet_time_s(n_bytes, baud)
        self.free_at = end
        return end

    def transmit(self, n_bytes: int, after: float, delay_s: float, baud: int) -> float:
        """A status of ``n_bytes`` sent ``delay_s`` after ``after`` (or after the line is free):
        when its last byte is out."""
        end = max(after, self.free_at) + delay_s + packet_time_s(n_bytes, baud)
        self.free_at = end
        return end
