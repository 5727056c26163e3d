"""The emulated devices of the E-TRoll, each on a pseudo-terminal, for testing the host side
through the real dynamixel_sdk and pyserial (nothing listens on a network):

* :mod:`real.emulator.servo`: :class:`EmulatedServo`, one XM430-W350-R's control table and its
  rules, and :class:`ServoGoals`, what the host asked of it (for a plant);
* :mod:`real.emulator.servo_bus`: :class:`EmulatedBus`, servos answering Protocol 2.0 on a pty;
* :mod:`real.emulator.instructions`: how the bus reads an instruction's parameters;
* :mod:`real.emulator.faults`: :class:`FaultSpec` (the ``--faults`` grammar),
  :class:`HardwareErrorAt`, and :class:`FaultInjector`, which applies them during a run;
* :mod:`real.emulator.taxels`: :class:`EmulatedTaxelPort`, a taxel device writing the stream's
  line format;
* :mod:`real.emulator.terminal`: :class:`Pty`, the pseudo-terminal both answer on.

The emulated robot with a simulated plant behind these is :mod:`real.plant`.
"""

from real.emulator.faults import FaultInjector, FaultSpec, HardwareErrorAt
from real.emulator.servo import EmulatedServo, ServoGoals
from real.emulator.servo_bus import EmulatedBus
from real.emulator.taxels import EmulatedTaxelPort
from real.emulator.terminal import Pty

__all__ = ["EmulatedBus", "EmulatedServo", "EmulatedTaxelPort", "FaultInjector", "FaultSpec",
           "HardwareErrorAt", "Pty", "ServoGoals"]
