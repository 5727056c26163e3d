"""The palm study on the hardware path, against an emulated E-TRoll in this process.

The same `run_procedure` and eq. (5) palm controller that drive the simulation drive
`real.hardware.HardwareGripper` on the real dynamixel-sdk, talking Protocol 2.0 to three
emulated XM430s over a pseudo-terminal; the taxels arrive as a serial stream. The plant is the
project's simulation with its own parameters (examples/plant.toml).

    python examples/hardware_without_hardware.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from real.plant import EmulatedETroll
from real.plant_params import load_plant_file
from real.record import run_hardware
from twin.controllers import make_palm_controller
from twin.procedure import PALM_STUDY


def main() -> None:
    params, hardware = load_plant_file(Path(__file__).with_name("plant.toml"))
    with EmulatedETroll(params, hardware) as emu:
        servo_port, taxel_port = emu.servo_port, emu.taxel_port
        print(f"emulated servos on {servo_port}, taxels on {taxel_port}")
        rec, error = run_hardware(emu.host_config(), taxel_port, params.object,
                                  PALM_STUDY, make_palm_controller("dynamic"),
                                  procedure_name="palm-study")
        torque = [emu.bus.servo(i).get("torque_enable") for i in hardware.ids]
    if error is not None:
        raise SystemExit(f"the run stopped: {error}")
    rows = np.asarray(rec.rows)
    width = rows[:, 8] * 1e3
    print(f"{rec.ticks} ticks at 45 Hz, ended: {rec.ended}; torque after: {torque}")
    print(f"palm width {width.min():.1f} -> {width.max():.1f} mm, rubber finger "
          f"{np.degrees(rows[:, 3]).min():.1f} deg at the end of the roll")
    bus_ms = rows[:, 10] * 1e3
    print(f"bus time per tick: p50 {np.percentile(bus_ms, 50):.2f} ms, p99 "
          f"{np.percentile(bus_ms, 99):.2f} ms; taxel samples {rec.stream_stats['samples']}, "
          f"malformed {rec.stream_stats['malformed']}")


if __name__ == "__main__":
    main()
