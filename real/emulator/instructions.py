"""How the emulated bus reads an instruction packet's parameters (Protocol 2.0).

dynamixel_sdk 4.1.0 does not stuff the instruction packets it sends, so a packet whose
parameters contain ``FF FF FD FD`` has two readings (:meth:`real.protocol.Packet.param_candidates`:
unstuffed, as received); :func:`choose_params` takes the one whose structure fits the
instruction (:func:`structure_ok`). The rest are the little parsers the bus's dispatch shares.
"""

from __future__ import annotations

from real import control_table as ct
from real import protocol as p


def u16(b: bytes, k: int) -> int:
    """The little-endian 16-bit value at ``b[k:k + 2]``."""
    return b[k] | (b[k + 1] << 8)


def covers_fields(address: int, length: int) -> bool:
    """Whether ``length`` bytes from ``address`` hold whole control-table items (at least one)."""
    items = ct.fields_in(address, length)
    return bool(items) and all(f.address >= address and f.end <= address + length
                               for f in items)


def bulk_write_entries(params: bytes) -> list[tuple[int, int, bytes]] | None:
    """A Bulk Write's (ID, address, data) entries; ``None`` when ``params`` are not a whole
    sequence of ``ID ADDR_L ADDR_H LEN_L LEN_H DATA...`` entries with data."""
    out, k = [], 0
    while k < len(params):
        if k + 5 > len(params):
            return None
        dxl_id, addr, n = params[k], u16(params, k + 1), u16(params, k + 3)
        if n == 0 or k + 5 + n > len(params):
            return None
        out.append((dxl_id, addr, params[k + 5:k + 5 + n]))
        k += 5 + n
    return out if out else None


def structure_ok(pkt: p.Packet, params: bytes) -> bool:
    """Whether ``params`` have the structure ``pkt``'s instruction expects."""
    inst = pkt.instruction
    if inst in (p.PING, p.ACTION, p.REBOOT):
        return not params
    if inst == p.READ:
        return len(params) == 4
    if inst in (p.WRITE, p.REG_WRITE):
        return len(params) >= 3 and covers_fields(u16(params, 0), len(params) - 2)
    if inst == p.FACTORY_RESET:
        return len(params) == 1
    if inst in (p.SYNC_READ, p.FAST_SYNC_READ):
        return len(params) >= 5 and all(i <= p.MAX_ID for i in params[4:])
    if inst == p.SYNC_WRITE:
        if len(params) < 4:
            return False
        n = u16(params, 2)
        body = len(params) - 4
        return (n > 0 and body > 0 and body % (n + 1) == 0
                and covers_fields(u16(params, 0), n))
    if inst in (p.BULK_READ, p.FAST_BULK_READ):
        return bool(params) and len(params) % 5 == 0
    if inst == p.BULK_WRITE:
        return bulk_write_entries(params) is not None
    return True


def choose_params(pkt: p.Packet) -> bytes:
    """The reading of the parameters that fits the instruction: unstuffed first (protocol),
    then as received (dynamixel_sdk 4.1.0 does not stuff)."""
    cands = pkt.param_candidates()
    if len(cands) == 1:
        return cands[0]
    for c in cands:
        if structure_ok(pkt, c):
            return c
    return cands[0]
