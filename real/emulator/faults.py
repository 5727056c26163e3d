"""Faults of the emulated servo bus: what to inject (:class:`FaultSpec`, its string grammar for
``--faults``) and, during a run, when and how (:class:`FaultInjector`: the scheduled faults that
fall due, the random ones drawn from an explicit seeded numpy Generator, counted by kind)."""

from __future__ import annotations

import collections
import re
import threading
from dataclasses import dataclass

import numpy as np

from real import protocol as p

#: How late a "late" status goes out, s: beyond the SDK's reply window even at the 16 ms
#: LATENCY_TIMER (about 34 ms for a short read), so the host has given up on it.
LATE_S = 0.040


@dataclass(frozen=True)
class HardwareErrorAt:
    """Set Hardware Error Status bit ``bit`` on servo ``dxl_id`` (``None``: every servo) at
    ``at_s`` seconds after the bus started."""

    bit: int
    at_s: float
    dxl_id: int | None = None


@dataclass(frozen=True)
class FaultSpec:
    """Faults an :class:`EmulatedBus` injects. The string grammar (:meth:`parse`)::

        spec  := "" | item ("," item)*
        item  := "drop=" P            each status packet is not sent, probability P
               | "crc=" P             each status packet goes out with a wrong CRC, probability P
               | "noise=" P           1-8 random bytes precede a status packet, probability P
               | "late=" P            a status packet goes out LATE_S (40 ms) late, after the
                                      host's window, probability P (a servo or a bus that
                                      answers late: the host must not take it for the next
                                      instruction's answer)
               | "hw_error=" [ID ":"] BIT "@" T
                                      Hardware Error Status bit BIT (0-7) set at T s on servo ID
                                      (every servo without ID)
               | "mute=" ID "@" T     servo ID stops answering at T s (a cable pulled)
               | "vanish@" T          the pty master closes at T s: the host sees an I/O error

    P in [0, 1]; T in seconds (>= 0) since :meth:`EmulatedBus.start`; ID 0-252. Items may repeat
    (hw_error, mute); spaces around items are ignored. Example:
    ``"drop=0.01,crc=0.005,hw_error=2@5.0,vanish@10.0"`` (bit 2 = overheating on every servo).
    """

    drop: float = 0.0
    crc: float = 0.0
    noise: float = 0.0
    late: float = 0.0
    hw_errors: tuple[HardwareErrorAt, ...] = ()
    mute: tuple[tuple[int, float], ...] = ()
    vanish_at_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("drop", "crc", "noise", "late"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise ValueError(f"fault {name}={v!r}: a probability must be in [0, 1]")
        for h in self.hw_errors:
            if not 0 <= h.bit <= 7:
                raise ValueError(f"fault hw_error bit {h.bit}: must be 0-7")
            if not h.at_s >= 0:
                raise ValueError(f"fault hw_error time {h.at_s}: must be >= 0 s")
            if h.dxl_id is not None and not 0 <= h.dxl_id <= p.MAX_ID:
                raise ValueError(f"fault hw_error ID {h.dxl_id}: must be 0-{p.MAX_ID}")
        for dxl_id, at_s in self.mute:
            if not 0 <= dxl_id <= p.MAX_ID or not at_s >= 0:
                raise ValueError(f"fault mute={dxl_id}@{at_s}: ID 0-{p.MAX_ID}, time >= 0 s")
        if self.vanish_at_s is not None and not self.vanish_at_s >= 0:
            raise ValueError(f"fault vanish@{self.vanish_at_s}: time must be >= 0 s")

    @property
    def random(self) -> bool:
        """Whether the faults need a random generator."""
        return self.drop > 0 or self.crc > 0 or self.noise > 0 or self.late > 0

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """A spec from the grammar above; ``ValueError`` names the bad item."""
        kw: dict = {"hw_errors": [], "mute": []}
        for raw in text.split(","):
            item = raw.strip()
            if not item:
                if text.strip():
                    raise ValueError(f"fault spec {text!r}: empty item")
                continue
            try:
                if m := re.fullmatch(r"(drop|crc|noise|late)=([0-9.eE+-]+)", item):
                    if m[1] in kw:
                        raise ValueError("given twice")
                    kw[m[1]] = float(m[2])
                elif m := re.fullmatch(r"hw_error=(?:(\d+):)?(\d+)@([0-9.eE+-]+)", item):
                    kw["hw_errors"].append(HardwareErrorAt(
                        bit=int(m[2]), at_s=float(m[3]),
                        dxl_id=None if m[1] is None else int(m[1])))
                elif m := re.fullmatch(r"mute=(\d+)@([0-9.eE+-]+)", item):
                    kw["mute"].append((int(m[1]), float(m[2])))
                elif m := re.fullmatch(r"vanish@([0-9.eE+-]+)", item):
                    if "vanish_at_s" in kw:
                        raise ValueError("given twice")
                    kw["vanish_at_s"] = float(m[1])
                else:
                    raise ValueError("expected drop=P, crc=P, noise=P, late=P, "
                                     "hw_error=[ID:]BIT@T, mute=ID@T or vanish@T")
            except ValueError as exc:
                raise ValueError(f"fault spec item {item!r}: {exc}") from None
        kw["hw_errors"] = tuple(kw["hw_errors"])
        kw["mute"] = tuple(kw["mute"])
        return cls(**kw)

    def __str__(self) -> str:
        items = [f"{n}={getattr(self, n):g}" for n in ("drop", "crc", "noise", "late")
                 if getattr(self, n)]
        items += [f"hw_error={'' if h.dxl_id is None else f'{h.dxl_id}:'}{h.bit}@{h.at_s:g}"
                  for h in self.hw_errors]
        items += [f"mute={i}@{t:g}" for i, t in self.mute]
        if self.vanish_at_s is not None:
            items.append(f"vanish@{self.vanish_at_s:g}")
        return ",".join(items)


class FaultInjector:
    """A :class:`FaultSpec` applied during one run of a bus. Thread-safe.

    ``rng``: the explicit seeded generator the random faults draw from (required when any is
    non-zero). :meth:`restart` puts the scheduled faults back (a bus's start), :meth:`due` hands
    out those whose time has come, :meth:`mangle` applies the random ones to one outgoing status
    packet; ``injected`` counts what was applied by kind."""

    def __init__(self, spec: FaultSpec, rng: np.random.Generator | None = None) -> None:
        if spec.random and not isinstance(rng, np.random.Generator):
            raise ValueError("random faults need rng=np.random.default_rng(seed)")
        self.spec = spec
        self._rng = rng
        self._lock = threading.Lock()
        self._injected: collections.Counter[str] = collections.Counter()
        self._hw_errors: list[HardwareErrorAt] = []
        self._mute: list[tuple[int, float]] = []
        self.restart()

    @property
    def injected(self) -> dict[str, int]:
        """Faults applied so far, by kind (a copy)."""
        with self._lock:
            return dict(self._injected)

    def count(self, kind: str) -> None:
        """Count one fault of ``kind`` as applied."""
        with self._lock:
            self._injected[kind] += 1

    def reset_counts(self) -> None:
        with self._lock:
            self._injected.clear()

    def restart(self) -> None:
        """Every scheduled fault pending again (times count from the bus's start)."""
        with self._lock:
            self._hw_errors = list(self.spec.hw_errors)
            self._mute = list(self.spec.mute)

    def due(self, t_s: float) -> tuple[list[HardwareErrorAt], list[int], bool]:
        """The scheduled faults due at ``t_s`` s since the start, each handed out once and
        counted: (hardware errors to set, servo IDs to mute, whether the port vanishes now)."""
        with self._lock:
            hw = [h for h in self._hw_errors if t_s >= h.at_s]
            self._hw_errors = [h for h in self._hw_errors if t_s < h.at_s]
            mute = [dxl_id for dxl_id, at_s in self._mute if t_s >= at_s]
            self._mute = [m for m in self._mute if t_s < m[1]]
            vanish = self.spec.vanish_at_s is not None and t_s >= self.spec.vanish_at_s
            for kind, n in (("hw_error", len(hw)), ("mute", len(mute)), ("vanish", vanish)):
                if n:
                    self._injected[kind] += int(n)
        return hw, mute, vanish

    def late(self) -> bool:
        """Whether the next status goes out :data:`LATE_S` late (probability ``spec.late``)."""
        rng, spec = self._rng, self.spec
        if rng is None or not spec.late or rng.random() >= spec.late:
            return False
        self.count("late")
        return True

    def mangle(self, packet: bytes) -> bytes | None:
        """``packet`` as the random faults leave it: ``None`` when dropped, else with a wrong CRC
        and/or random bytes before it, each with its probability."""
        rng, spec = self._rng, self.spec
        if rng is None:
            return packet
        if spec.drop and rng.random() < spec.drop:
            self.count("drop")
            return None
        if spec.crc and rng.random() < spec.crc:
            self.count("crc")
            packet = p.corrupt_crc(packet)
        if spec.noise and rng.random() < spec.noise:
            self.count("noise")
            n = int(rng.integers(1, 9))
            packet = rng.integers(0, 256, n, dtype=np.uint8).tobytes() + packet
        return packet
