"""Dynamixel Protocol 2.0 packets: CRC-16, byte stuffing, a streaming parser and status packets.

Packet layout (ROBOTIS e-manual, Protocol 2.0)::

    FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAM ... | CRC_L CRC_H

``LEN`` counts the instruction, the parameters and the two CRC bytes, as transmitted (after
stuffing). The CRC (CRC-16, polynomial 0x8005, no reflection, initial value 0, the ROBOTIS table)
covers every byte from the header to the last parameter, as transmitted: the sender stuffs first,
then computes the CRC, and the receiver checks the CRC before removing the stuffing. This is what
dynamixel_sdk's ``rxPacket`` does with status packets (CRC over the received bytes, then
``removeStuffing``).

Byte stuffing: wherever ``FF FF FD`` appears from the instruction to the last parameter, the
sender adds an ``FD`` (``FF FF FD FD``) so that the receiver never mistakes data for a header.

dynamixel_sdk 4.1.0 does not stuff its instruction packets (``txPacket`` calls ``addStuffing`` but
ignores the result when the packet grows), so a receiver must find the end of a packet by its
LENGTH field and not by the next header. :class:`PacketParser` does that, checks the CRC,
and offers both readings of the parameters (:meth:`Packet.param_candidates`) when they contain a
stuffing sequence, for the receiver to pick the one that is consistent with the instruction.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC  # e-manual: IDs 0-252
#: Largest LENGTH accepted, bytes (the SDK's RXPACKET_MAX_LEN / TXPACKET_MAX_LEN is 1024).
MAX_LENGTH = 1024

# Instructions (e-manual, Protocol 2.0).
PING = 0x01
READ = 0x02
WRITE = 0x03
REG_WRITE = 0x04
ACTION = 0x05
FACTORY_RESET = 0x06
REBOOT = 0x08
CLEAR = 0x10
STATUS = 0x55
SYNC_READ = 0x82
SYNC_WRITE = 0x83
FAST_SYNC_READ = 0x8A
BULK_READ = 0x92
BULK_WRITE = 0x93
FAST_BULK_READ = 0x9A

INSTRUCTION_NAMES: dict[int, str] = {
    PING: "ping", READ: "read", WRITE: "write", REG_WRITE: "reg_write", ACTION: "action",
    FACTORY_RESET: "factory_reset", REBOOT: "reboot", CLEAR: "clear", STATUS: "status",
    SYNC_READ: "sync_read", SYNC_WRITE: "sync_write", FAST_SYNC_READ: "fast_sync_read",
    BULK_READ: "bulk_read", BULK_WRITE: "bulk_write", FAST_BULK_READ: "fast_bulk_read",
}
#: Instructions that change a servo's memory or state.
WRITE_INSTRUCTIONS = frozenset({WRITE, REG_WRITE, ACTION, FACTORY_RESET, REBOOT, CLEAR,
                                SYNC_WRITE, BULK_WRITE})

# Status packet error field (e-manual): bit 7 Alert, low 7 bits an error number.
ERR_ALERT = 0x80
ERR_RESULT_FAIL = 1
ERR_INSTRUCTION = 2
ERR_CRC = 3
ERR_DATA_RANGE = 4
ERR_DATA_LENGTH = 5
ERR_DATA_LIMIT = 6
ERR_ACCESS = 7
ERROR_NAMES: dict[int, str] = {
    ERR_RESULT_FAIL: "result fail", ERR_INSTRUCTION: "instruction error", ERR_CRC: "CRC error",
    ERR_DATA_RANGE: "data range error", ERR_DATA_LENGTH: "data length error",
    ERR_DATA_LIMIT: "data limit error", ERR_ACCESS: "access error",
}


def _make_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return tuple(table)


#: The ROBOTIS CRC-16 table (polynomial 0x8005), generated; equal to dynamixel_sdk's list.
CRC_TABLE = _make_table()


def crc16(data: bytes | bytearray, crc: int = 0) -> int:
    """CRC-16 of ``data`` as Protocol 2.0 computes it (start from ``crc``)."""
    for b in data:
        crc = ((crc << 8) ^ CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(payload: bytes | bytearray) -> bytes:
    """``payload`` (instruction to last parameter) with an ``FD`` added after every ``FF FF FD``."""
    out = bytearray()
    for b in payload:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(payload: bytes | bytearray) -> bytes:
    """``payload`` with the ``FD`` removed from every ``FF FF FD FD`` (inverse of :func:`stuff`)."""
    out = bytearray()
    i = 0
    n = len(payload)
    while i < n:
        b = payload[i]
        out.append(b)
        if (b == 0xFD and i + 1 < n and payload[i + 1] == 0xFD and len(out) >= 3
                and out[-3] == 0xFF and out[-2] == 0xFF):
            i += 1  # skip the stuffing byte
        i += 1
    return bytes(out)


def encode_packet(dxl_id: int, instruction: int, params: bytes | bytearray = b"",
                  *, stuffing: bool = True) -> bytes:
    """A complete packet: header, ID, LENGTH, instruction, (stuffed) parameters, CRC.

    ``stuffing=False`` reproduces what dynamixel_sdk 4.1.0 sends (no stuffing)."""
    if not 0 <= dxl_id <= 0xFF:
        raise ValueError(f"ID must be 0-255, got {dxl_id}")
    if not 0 <= instruction <= 0xFF:
        raise ValueError(f"instruction must be one byte, got {instruction}")
    payload = bytes([instruction]) + bytes(params)
    if stuffing:
        payload = stuff(payload)
    length = len(payload) + 2
    if length > MAX_LENGTH:
        raise ValueError(f"packet LENGTH {length} exceeds {MAX_LENGTH}")
    body = HEADER + bytes([dxl_id, length & 0xFF, length >> 8]) + payload
    crc = crc16(body)
    return body + bytes([crc & 0xFF, crc >> 8])


def status_packet(dxl_id: int, error: int = 0, params: bytes | bytearray = b"") -> bytes:
    """A status packet (instruction 0x55) with the error field and parameters, stuffed."""
    if not 0 <= error <= 0xFF:
        raise ValueError(f"error field must be one byte, got {error}")
    return encode_packet(dxl_id, STATUS, bytes([error]) + bytes(params))


def corrupt_crc(packet: bytes) -> bytes:
    """``packet`` with its CRC inverted (a reply any receiver must reject)."""
    return packet[:-2] + bytes([packet[-2] ^ 0xFF, packet[-1] ^ 0xFF])


@dataclass(frozen=True)
class Packet:
    """A packet found by :class:`PacketParser` whose CRC matched.

    ``params`` are the parameters exactly as received (possibly stuffed); ``stuffed`` says
    whether they contain a stuffing sequence ``FF FF FD FD``."""

    dxl_id: int
    instruction: int
    params: bytes
    raw: bytes = field(repr=False, default=b"")

    @property
    def stuffed(self) -> bool:
        return unstuff(bytes([self.instruction]) + self.params) != (bytes([self.instruction])
                                                                    + self.params)

    def param_candidates(self) -> list[bytes]:
        """Readings of the parameters, preferred first: unstuffed (what the protocol says) and
        then as received (what dynamixel_sdk 4.1.0 sends), or the received ones alone when
        they contain no stuffing sequence."""
        if not self.stuffed:
            return [self.params]
        return [unstuff(bytes([self.instruction]) + self.params)[1:], self.params]

    @property
    def name(self) -> str:
        return INSTRUCTION_NAMES.get(self.instruction, f"0x{self.instruction:02X}")


@dataclass(frozen=True)
class BadPacket:
    """A packet whose header and LENGTH looked right but whose CRC did not match."""

    dxl_id: int
    instruction: int
    raw: bytes = field(repr=False, default=b"")


class PacketParser:
    """Finds Protocol 2.0 packets in a byte stream.

    The parser looks for the header ``FF FF FD 00``, reads the LENGTH, waits for that many bytes
    and checks the CRC. Bytes before a header are garbage and dropped. On a CRC mismatch (or an
    impossible LENGTH) it drops only the first header byte and searches again, so a real packet
    hidden inside a corrupted one is still found. A partial packet older than ``stale_s`` seconds
    is dropped the same way (a garbage header with a large LENGTH cannot block the stream).
    """

    def __init__(self, stale_s: float = 0.05) -> None:
        if not stale_s > 0:
            raise ValueError(f"stale_s must be > 0, got {stale_s}")
        self.stale_s = stale_s
        self._buf = bytearray()
        self._partial_since: float | None = None
        self.garbage_bytes = 0

    @property
    def pending(self) -> int:
        """Bytes waiting in the buffer."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray = b"", now: float | None = None
             ) -> list[Packet | BadPacket]:
        """Add ``data`` and return the complete packets (and CRC failures) found, in order."""
        now = time.monotonic() if now is None else now
        self._buf.extend(data)
        out: list[Packet | BadPacket] = []
        while True:
            start = self._buf.find(HEADER)
            if start < 0:
                # keep a possible header prefix at the end
                keep = 0
                for k in (3, 2, 1):
                    if self._buf.endswith(HEADER[:k]):
                        keep = k
                        break
                self.garbage_bytes += len(self._buf) - keep
                del self._buf[:len(self._buf) - keep]
                self._partial_since = None
                return out
            if start:
                self.garbage_bytes += start
                del self._buf[:start]
                self._partial_since = None
            if len(self._buf) < 7:
                return self._wait(out, now)
            length = self._buf[5] | (self._buf[6] << 8)
            if length < 3 or length > MAX_LENGTH:
                self._skip()
                continue
            total = 7 + length
            if len(self._buf) < total:
                return self._wait(out, now)
            raw = bytes(self._buf[:total])
            crc = raw[-2] | (raw[-1] << 8)
            if crc16(raw[:-2]) != crc:
                out.append(BadPacket(raw[4], raw[7], raw))
                self._skip()
                continue
            out.append(Packet(raw[4], raw[7], raw[8:-2], raw))
            del self._buf[:total]
            self._partial_since = None

    def _skip(self) -> None:
        del self._buf[:1]
        self.garbage_bytes += 1
        self._partial_since = None

    def _wait(self, out: list, now: float) -> list:
        if self._partial_since is None:
            self._partial_since = now
        elif now - self._partial_since > self.stale_s:
            self._skip()
            return out + self.feed(b"", now)
        return out

    def reset(self) -> None:
        """Forget everything buffered."""
        self._buf.clear()
        self._partial_since = None


def parse_status(packet: bytes) -> tuple[int, int, bytes]:
    """(ID, error, parameters) of one complete status packet, unstuffed; ``ValueError`` if it is
    not a well-formed status packet with a matching CRC."""
    if len(packet) < 11 or not packet.startswith(HEADER):
        raise ValueError("not a Protocol 2.0 packet")
    length = packet[5] | (packet[6] << 8)
    if len(packet) != 7 + length:
        raise ValueError(f"LENGTH {length} does not match {len(packet)} bytes")
    if crc16(packet[:-2]) != (packet[-2] | (packet[-1] << 8)):
        raise ValueError("CRC mismatch")
    if packet[7] != STATUS:
        raise ValueError(f"instruction 0x{packet[7]:02X} is not a status packet")
    payload = unstuff(packet[7:-2])
    return packet[4], payload[1], payload[2:]
