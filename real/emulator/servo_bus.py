"""Emulated XM430-W350-R servos answering Protocol 2.0 on a pseudo-terminal, for testing the host
side through the real dynamixel_sdk.

:class:`EmulatedBus` runs several :class:`real.emulator.servo.EmulatedServo` behind the master
side of a pty (:class:`real.emulator.terminal.Pty`) in a background thread;
:meth:`EmulatedBus.start` returns the slave path (``/dev/pts/N``) for the SDK. Faults
(:class:`real.emulator.faults.FaultSpec`) are injected from an explicit seeded numpy Generator.

The bus parses instruction packets by their LENGTH field (dynamixel_sdk 4.1.0 does not stuff
them) and still accepts correctly stuffed packets from other hosts
(:mod:`real.emulator.instructions`); its status packets are stuffed as the protocol says.
Nothing listens on a network.
"""

from __future__ import annotations

import collections
import os
import select
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping

import numpy as np

from real import control_table as ct
from real import protocol as p
from real.emulator.faults import LATE_S, FaultInjector, FaultSpec
from real.emulator.instructions import bulk_write_entries, choose_params, u16
from real.emulator.servo import EmulatedServo
from real.emulator.terminal import Pty
from real.emulator.wire import Wire, hears

#: The firmware from which an X430 answers Fast Sync Read and Fast Bulk Read (e-Manual,
#: Protocol 2.0, "Fast Sync Read (0x8A)": X430/540 series firmware v45 or above). An older
#: servo does not know the instruction, and a broadcast gets no status from it.
FAST_READ_MIN_FIRMWARE = 45


class EmulatedBus:
    """Servos answering Protocol 2.0 on a pseudo-terminal, in a background thread.

    ``servos``: ``{id: EmulatedServo}`` (the servo's ID register is set to the key) or servos
    with their IDs set. ``faults``: a :class:`FaultSpec` or its string. ``rng``: the explicit
    seeded generator the random faults draw from (required when any is non-zero).
    ``default_plant``: step :meth:`EmulatedServo.step_default_plant` every ``period_s``; set
    False when an outside plant calls ``set_present``. ``wire``: keep the line's time
    (:mod:`real.emulator.wire`): bytes at the host's line speed, each status after its servo's
    Return Delay Time, and only servos whose Baud Rate register matches the host's speed hear
    it; False answers every servo at memory speed.

    ``switch_interval_s``: while running, the interpreter's thread switch interval
    (``sys.setswitchinterval``; restored by :meth:`stop`). The SDK polls the port in a busy
    loop in the host's thread; with CPython's default 5 ms the emulator thread can wait that
    long for the GIL, longer than the SDK's 4 ms reply window at LATENCY_TIMER = 1. ``None``
    leaves the interval alone (an emulator in another process does not need it).

    ``sync``: (before, after), called by the bus thread before it handles what the host sent
    and after, at least every ``period_s``: the plant link of a bus in its own process
    (:mod:`real.emulator.bus_process`), which applies the plant's present state to the servos
    and stores their goals for it.

    ``counts``: instructions received by name (``"read"``, ``"sync_write"``, ...; ``"bad_crc"``
    for packets whose CRC failed). ``injected``: faults applied by kind.
    """

    def __init__(self, servos: Mapping[int, EmulatedServo] | Iterable[EmulatedServo], *,
                 faults: FaultSpec | str | None = None, rng: np.random.Generator | None = None,
                 default_plant: bool = True, wire: bool = True,
                 period_s: float = 0.002, switch_interval_s: float | None = 5e-5,
                 sync: tuple[Callable[[], None], Callable[[], None]] | None = None) -> None:
        if isinstance(servos, Mapping):
            items = list(servos.items())
            for dxl_id, servo in items:
                if not isinstance(servo, EmulatedServo):
                    raise ValueError(f"servo {dxl_id}: expected an EmulatedServo")
                if not 0 <= dxl_id <= p.MAX_ID:
                    raise ValueError(f"servo ID {dxl_id} must be 0-{p.MAX_ID}")
                servo.set_raw("id", dxl_id)
            self._servos = [s for _, s in items]
        else:
            self._servos = list(servos)
        ids = [s.dxl_id for s in self._servos]
        if len(set(ids)) != len(ids):
            raise ValueError(f"servo IDs must be unique, got {ids}")
        if isinstance(faults, str):
            faults = FaultSpec.parse(faults)
        self.faults = faults or FaultSpec()
        self._injector = FaultInjector(self.faults, rng)
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        if switch_interval_s is not None and not switch_interval_s > 0:
            raise ValueError(f"switch_interval_s must be > 0 or None, got {switch_interval_s}")
        self.switch_interval_s = switch_interval_s
        self._saved_interval: float | None = None
        self._plant_lock = threading.Lock()
        self._default_plant = bool(default_plant)
        self.wire = bool(wire)
        self._wire = Wire()
        #: the host's line speed (bit/s) as of the last read, and when the instruction being
        #: handled was in (monotonic s): the bus thread's own
        self._host_baud: int | None = None
        self._rx_end = 0.0
        self.period_s = period_s
        #: how much of a wait for the wire the bus thread spins rather than sleeps, s (1 ms: a
        #: thread at normal priority; a bus at real-time priority sets less, and leaves the
        #: core to the plant and the host)
        self.spin_s = 1e-3
        self._sync = sync
        self._lock = threading.Lock()
        self._counts: collections.Counter[str] = collections.Counter()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._pty: Pty | None = None
        self._path: str | None = None
        self._muted: set[int] = set()
        self._t_start = 0.0
        self.vanished = False
        self.error: BaseException | None = None
        #: The last received packets as sent (raw bytes, CRC failures included), oldest first.
        self.history: collections.deque[bytes] = collections.deque(maxlen=256)
        #: Bytes the servos have put on the line (status packets, as written)
        self.bytes_sent = 0
        self._late: list[tuple[float, bytes]] = []  # statuses held back by the late fault

    # public --------------------------------------------------------------------------------------

    @property
    def default_plant(self) -> bool:
        """Whether the bus steps the trivial plant. Setting it False waits for a step in
        progress, so that a following ``set_present`` is not overwritten."""
        return self._default_plant

    @default_plant.setter
    def default_plant(self, on: bool) -> None:
        with self._plant_lock:
            self._default_plant = bool(on)

    @property
    def servos(self) -> dict[int, EmulatedServo]:
        """Servos by their present ID register."""
        return {s.dxl_id: s for s in self._servos}

    def servo(self, dxl_id: int) -> EmulatedServo:
        try:
            return self.servos[dxl_id]
        except KeyError:
            raise ValueError(f"no emulated servo with ID {dxl_id}") from None

    @property
    def counts(self) -> dict[str, int]:
        """Instructions received so far, by name (a copy)."""
        with self._lock:
            return dict(self._counts)

    @property
    def injected(self) -> dict[str, int]:
        """Faults applied so far, by kind (a copy)."""
        return self._injector.injected

    @property
    def writes_received(self) -> int:
        """How many instructions that change servo memory or state were received."""
        names = {p.INSTRUCTION_NAMES[i] for i in p.WRITE_INSTRUCTIONS}
        with self._lock:
            return sum(n for k, n in self._counts.items() if k in names)

    def reset_counts(self) -> None:
        """Forget the instructions received and the faults applied so far."""
        with self._lock:
            self._counts.clear()
        self._injector.reset_counts()

    @property
    def port(self) -> str | None:
        """The slave path while running."""
        return self._path

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> str:
        """Open the pty, start answering and return the slave path (``/dev/pts/N``)."""
        if self._thread is not None:
            raise RuntimeError("EmulatedBus already started")
        self._pty = Pty()
        self._path = self._pty.path
        self._injector.restart()
        self._t_start = time.monotonic()
        self._stop.clear()
        if self.switch_interval_s is not None:
            self._saved_interval = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval_s)
        self._thread = threading.Thread(target=self._run, name="EmulatedBus", daemon=True)
        self._thread.start()
        return self._path

    def stop(self) -> None:
        """Stop the thread and close the pty (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._close_fds()
        if self._saved_interval is not None:
            sys.setswitchinterval(self._saved_interval)
            self._saved_interval = None

    def __enter__(self) -> EmulatedBus:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def vanish(self) -> None:
        """Close the pty master now (the host's next read or write fails with EIO)."""
        self.vanished = True
        self._close_fds()

    # the loop ------------------------------------------------------------------------------------

    @property
    def _master(self) -> int | None:
        pty = self._pty
        return None if pty is None else pty.master

    def _close_fds(self) -> None:
        with self._lock:
            if self._pty is not None:
                self._pty.close()

    def _run(self) -> None:
        parser = p.PacketParser()
        last = time.monotonic()
        try:
            while not self._stop.is_set():
                master = self._master
                if master is None:
                    return
                data = b""
                try:
                    ready, _, _ = select.select([master], [], [], self.period_s)
                    if ready:
                        data = os.read(master, 4096)
                except (OSError, ValueError):
                    if self._master is None:
                        return
                    raise
                now = time.monotonic()
                if data and self.wire:
                    pty = self._pty
                    self._host_baud = None if pty is None else pty.speed()
                hw_errors, muted, vanish = self._injector.due(now - self._t_start)
                for h in hw_errors:
                    for s in self._servos:
                        if h.dxl_id is None or s.dxl_id == h.dxl_id:
                            s.inject_hardware_error(h.bit)
                self._muted.update(muted)
                if vanish:
                    self.vanish()
                    return
                if self._sync is not None:
                    self._sync[0]()
                for pkt in parser.feed(data, now):
                    self._rx_end = now
                    if self.wire and self._host_baud:
                        self._rx_end = self._wire.receive(len(pkt.raw), now, self._host_baud)
                    if not isinstance(pkt, p.BadPacket):
                        for s in self._targets(pkt.dxl_id):
                            s.note_communication(now)
                    self._handle(pkt)
                while self._late and self._late[0][0] <= now:
                    self._write(self._late.pop(0)[1])
                for s in self._servos:
                    s.check_watchdog(now)
                if self._sync is not None:
                    self._sync[1]()
                with self._plant_lock:
                    if self._default_plant:
                        for s in self._servos:
                            s.step_default_plant(now - last)
                last = now
        except BaseException as exc:  # kept for the test to see; the host sees no reply
            self.error = exc

    def _count(self, name: str) -> None:
        with self._lock:
            self._counts[name] += 1

    def _send(self, servo: EmulatedServo | None, packet: bytes, *, faults: bool = True) -> None:
        """Write one status packet (or a fast-read packet) after the return delay, with faults."""
        if servo is not None and servo.dxl_id in self._muted:
            return
        if self.wire and self._host_baud:  # at the rate the servo heard the instruction at
            delay = (0.0 if servo is None
                     else servo.get("return_delay_time") * ct.RETURN_DELAY_UNIT_S)
            _wait_until(self._wire.transmit(len(packet), self._rx_end, delay, self._host_baud),
                        self.spin_s)
        if faults:
            mangled = self._injector.mangle(packet)
            if mangled is None:
                return
            packet = mangled
            if self._injector.late():
                self._late.append((time.monotonic() + LATE_S, packet))
                return
        self._write(packet)

    def _write(self, data: bytes) -> None:
        master = self._master
        if master is None:
            return
        view = memoryview(data)
        self.bytes_sent += len(data)
        deadline = time.monotonic() + 0.1
        while view:
            try:
                n = os.write(master, view)
                view = view[n:]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    self._injector.count("overflow")
                    return
                time.sleep(1e-4)
            except OSError:
                return

    def _reply(self, servo: EmulatedServo, error: int, params: bytes = b"", *,
               level: int = 2) -> None:
        """A status packet if the servo's Status Return Level allows (0 ping only, 1 + reads,
        2 all)."""
        if servo.get("status_return_level") >= level:
            self._send(servo, p.status_packet(servo.dxl_id, error, params))

    def _targets(self, dxl_id: int) -> list[EmulatedServo]:
        """The servos an instruction to ``dxl_id`` reaches: those with that ID (all for the
        broadcast ID, in ID order) that hear the host's line speed and are not booting."""
        found = [s for s in self._servos if dxl_id in (p.BROADCAST_ID, s.dxl_id)
                 and not s.booting]
        if self.wire:
            found = [s for s in found if hears(self._host_baud, ct.BAUD_RATES[s.get("baud_rate")])]
        return sorted(found, key=lambda s: s.dxl_id)

    def _handle(self, pkt: p.Packet | p.BadPacket) -> None:
        self.history.append(pkt.raw)
        if isinstance(pkt, p.BadPacket):
            self._count("bad_crc")
            level = {p.PING: 0, p.READ: 1}.get(pkt.instruction, 2)
            for s in self._targets(pkt.dxl_id):
                if pkt.dxl_id != p.BROADCAST_ID:
                    self._reply(s, s.status_error(p.ERR_CRC), level=level)
            return
        self._count(pkt.name)
        params = choose_params(pkt)
        inst, dxl_id = pkt.instruction, pkt.dxl_id
        broadcast = dxl_id == p.BROADCAST_ID
        if inst == p.PING:
            for s in self._targets(dxl_id):
                self._send(s, p.status_packet(s.dxl_id, s.status_error(), bytes(
                    [s.model_number & 0xFF, s.model_number >> 8, s.firmware_version])))
        elif inst == p.READ:
            for s in ([] if broadcast else self._targets(dxl_id)):
                if len(params) != 4:
                    self._reply(s, s.status_error(p.ERR_DATA_LENGTH), level=1)
                    continue
                addr, length = u16(params, 0), u16(params, 2)
                err, data = s.read(addr, length)
                self._reply(s, err, data, level=1)
        elif inst in (p.WRITE, p.REG_WRITE):
            for s in self._targets(dxl_id):
                if len(params) < 3:
                    err = s.status_error(p.ERR_DATA_LENGTH)
                else:
                    fn = s.write if inst == p.WRITE else s.reg_write
                    err = fn(u16(params, 0), params[2:])
                if not broadcast:
                    self._reply(s, err)
        elif inst == p.ACTION:
            for s in self._targets(dxl_id):
                err = s.action() if s.has_registered or not broadcast else 0
                if not broadcast:
                    self._reply(s, err)
        elif inst == p.REBOOT:
            for s in self._targets(dxl_id):
                if not broadcast:
                    self._reply(s, s.status_error())
                s.reboot()
        elif inst == p.FACTORY_RESET:
            for s in self._targets(dxl_id):
                if broadcast and bytes(params[:1]) == b"\xff" and s.get("firmware_version") >= 42:
                    continue  # e-Manual, "Factory Reset": not activated from FW 42 on
                err = (s.factory_reset(params[0]) if len(params) == 1
                       else s.status_error(p.ERR_DATA_LENGTH))
                if not broadcast:
                    self._reply(s, err)
        elif inst == p.CLEAR:
            for s in self._targets(dxl_id):
                err = s.clear(params)
                if not broadcast:
                    self._reply(s, err)
        elif inst in (p.SYNC_READ, p.FAST_SYNC_READ):
            if not broadcast or len(params) < 5:
                return
            addr, length = u16(params, 0), u16(params, 2)
            wanted = list(params[4:])
            if inst == p.SYNC_READ:
                for i in wanted:
                    for s in self._targets(i):
                        err, data = s.read(addr, length)
                        self._reply(s, err, data, level=1)
            else:
                self._fast_read([(i, addr, length) for i in wanted])
        elif inst in (p.BULK_READ, p.FAST_BULK_READ):
            if not broadcast or len(params) % 5 or not params:
                return
            entries = [(params[k], u16(params, k + 1), u16(params, k + 3))
                       for k in range(0, len(params), 5)]
            if inst == p.BULK_READ:
                for i, addr, length in entries:
                    for s in self._targets(i):
                        err, data = s.read(addr, length)
                        self._reply(s, err, data, level=1)
            else:
                self._fast_read(entries)
        elif inst == p.SYNC_WRITE:
            if not broadcast or len(params) < 4:
                return
            addr, length = u16(params, 0), u16(params, 2)
            body = params[4:]
            if length == 0 or len(body) % (length + 1):
                return
            for k in range(0, len(body), length + 1):
                for s in self._targets(body[k]):
                    s.write(addr, body[k + 1:k + 1 + length])
        elif inst == p.BULK_WRITE:
            if not broadcast:
                return
            for i, addr, data in bulk_write_entries(params) or []:
                for s in self._targets(i):
                    s.write(addr, data)
        elif inst == p.STATUS:
            return  # another device's status packet: not for us
        else:
            for s in ([] if broadcast else self._targets(dxl_id)):
                self._reply(s, s.status_error(p.ERR_INSTRUCTION))

    def _fast_read(self, entries: list[tuple[int, int, int]]) -> None:
        """Fast Sync/Bulk Read: one packet from ID 0xFE, per servo ERR ID DATA CRC, where each CRC
        is the running CRC from the header to that servo's data (the last one is the packet's
        CRC). A missing or muted servo, or one whose firmware does not know the instruction
        (:data:`FAST_READ_MIN_FIRMWARE`), truncates the packet. Not stuffed (the SDK does not
        unstuff fast replies; see docs/dynamixel.md)."""
        length = 1 + sum(n + 4 for _, _, n in entries)
        out = bytearray(p.HEADER + bytes([p.BROADCAST_ID, length & 0xFF, length >> 8, p.STATUS]))
        complete = True
        for dxl_id, addr, n in entries:
            found = [s for s in self._targets(dxl_id)
                     if s.firmware_version >= FAST_READ_MIN_FIRMWARE]
            if not found or dxl_id in self._muted:
                complete = False
                break
            s = found[0]
            err, data = s.read(addr, n)
            if len(data) != n:
                data = data.ljust(n, b"\0")
            out += bytes([err, dxl_id]) + data
            crc = p.crc16(out)
            out += bytes([crc & 0xFF, crc >> 8])
        if not complete and len(out) == len(p.HEADER) + 4:
            return  # the first servo, which starts the packet, did not: nothing on the line
        self._send(found[0] if complete and entries else None, bytes(out), faults=complete)



def _wait_until(t: float, spin_s: float = 1e-3) -> None:
    """Return at monotonic time ``t``: sleep while it is far, then spin the last ``spin_s`` (a
    sleeping thread at normal priority can wake a millisecond late on a busy host, longer than a
    status takes at 1 Mbaud; a real-time one wakes within tens of microseconds)."""
    remaining = t - time.monotonic()
    if remaining > 2.0 * spin_s:
        time.sleep(remaining - spin_s)
    while time.monotonic() < t:
        pass
