"""Typed errors of the Dynamixel layer, each with a one-line message naming the servo and address.

    DynamixelError
    |-- NoReplyError          no status packet (timeout)
    |   `-- MissingServoError  some IDs of a sync read did not answer
    |-- CrcError              a status packet arrived corrupted (CRC mismatch or truncated)
    |-- StatusError           the servo answered with an error number (access, data range, ...)
    |-- HardwareFaultError    the Alert bit: Hardware Error Status has bits set (decoded)
    |-- WrongModelError       the servo is not an XM430-W350-R (model number 1020)
    |-- NotSetUpError         a register the host relies on is not as etroll hw setup leaves it
    `-- PortLostError         the serial port failed (unplugged adapter, closed pty)
"""

from __future__ import annotations

from real.control_table import BY_ADDRESS, decode_hardware_error
from real.protocol import ERROR_NAMES


def _where(dxl_id: int | None, address: int | None) -> str:
    parts = []
    if dxl_id is not None:
        parts.append(f"ID {dxl_id}")
    if address is not None:
        f = BY_ADDRESS.get(address)
        parts.append(f"address {address}" + (f" ({f.name})" if f else ""))
    return ", ".join(parts)


class DynamixelError(RuntimeError):
    """Base of every error of the Dynamixel layer. ``dxl_id`` and ``address`` say where."""

    def __init__(self, message: str, dxl_id: int | None = None,
                 address: int | None = None) -> None:
        where = _where(dxl_id, address)
        super().__init__(f"{where}: {message}" if where else message)
        self.dxl_id = dxl_id
        self.address = address


class NoReplyError(DynamixelError):
    """No status packet came back before the SDK's timeout."""

    def __init__(self, dxl_id: int | None, address: int | None = None,
                 what: str = "no status packet (timeout)") -> None:
        super().__init__(what, dxl_id, address)


class MissingServoError(NoReplyError):
    """A sync read in which ``missing`` IDs did not answer (the SDK then has data for none)."""

    def __init__(self, missing: tuple[int, ...], address: int | None = None,
                 answered: tuple[int, ...] = ()) -> None:
        self.missing = tuple(missing)
        self.answered = tuple(answered)
        ids = ", ".join(str(i) for i in self.missing)
        got = ", ".join(str(i) for i in self.answered) or "none"
        DynamixelError.__init__(self, f"sync read: ID(s) {ids} did not answer (answered: {got})",
                                None, address)
        self.dxl_id = self.missing[0] if self.missing else None


class CrcError(DynamixelError):
    """A status packet was corrupted: CRC mismatch, or cut short."""

    def __init__(self, dxl_id: int | None, address: int | None = None) -> None:
        super().__init__("corrupted status packet (CRC mismatch or truncated)", dxl_id, address)


class StatusError(DynamixelError):
    """The servo refused the instruction: ``code`` is the status packet's error number (1 result
    fail, 2 instruction, 3 CRC, 4 data range, 5 data length, 6 data limit, 7 access)."""

    def __init__(self, dxl_id: int, address: int | None, code: int, what: str = "") -> None:
        self.code = code & 0x7F
        name = ERROR_NAMES.get(self.code, f"error number {self.code}")
        extra = f" ({what})" if what else ""
        super().__init__(f"servo reported {name}{extra}", dxl_id, address)


class HardwareFaultError(DynamixelError):
    """The Alert bit was set: ``status`` is Hardware Error Status (70), decoded into ``bits``
    (``overload``, ``overheating``, ``input_voltage``, ``electrical_shock``, ``encoder`` flags).
    Only a reboot clears it."""

    def __init__(self, dxl_id: int, status: int | None, address: int | None = None) -> None:
        self.status = status
        self.bits = decode_hardware_error(status) if status is not None else ()
        names = ", ".join(self.bits) if self.bits else (
            "unknown (Hardware Error Status unreadable)" if status is None else "none")
        super().__init__(f"hardware error: {names} (Hardware Error Status "
                         f"{'?' if status is None else f'0x{status:02X}'}; reboot to clear)",
                         dxl_id, address)

    def _has(self, name: str) -> bool:
        return name in self.bits

    @property
    def overload(self) -> bool:
        return self._has("overload")

    @property
    def overheating(self) -> bool:
        return self._has("overheating")

    @property
    def input_voltage(self) -> bool:
        return self._has("input voltage")

    @property
    def electrical_shock(self) -> bool:
        return self._has("electrical shock")

    @property
    def encoder(self) -> bool:
        return self._has("motor encoder")


class WrongModelError(DynamixelError):
    """The servo's model number is not the expected one."""

    def __init__(self, dxl_id: int, model: int, expected: int) -> None:
        self.model = model
        self.expected = expected
        super().__init__(f"model number {model}, expected {expected} (XM430-W350-R)", dxl_id, 0)


class NotSetUpError(DynamixelError):
    """A servo whose configuration the host does not follow (a reversed Drive Mode, a
    time-based profile, a Homing Offset): the joints would be read and driven wrongly."""

    def __init__(self, dxl_id: int, item: str, value: int, why: str) -> None:
        self.item = item
        self.value = value
        super().__init__(f"{item} is {value} ({why}); etroll hw setup sets the E-TRoll's "
                         "configuration", dxl_id)


class PortLostError(DynamixelError):
    """The serial port failed under the SDK (adapter unplugged, pty closed)."""

    def __init__(self, port: str, cause: BaseException | str,
                 dxl_id: int | None = None, address: int | None = None) -> None:
        self.port = port
        super().__init__(f"serial port {port} lost: {cause}", dxl_id, address)
