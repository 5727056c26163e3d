"""A twin session records the whole taxel stream, every sample received, whatever the twin's
tick rate (here 100 Hz against the 45 Hz stream), and ``etroll twin --rate-hz`` refuses bad
rates in one line."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import real.tactile
from real.emulator.taxels import EmulatedTaxelPort
from real.hardware import HardwareConfig
from real.plant import EmulatedETroll
from real.plant_params import PlantParams
from twin.taxels import unit
from twinmode.session import SessionWriter, read_session

ETROLL = [sys.executable, "-m", "etroll"]


def test_a_session_at_100_hz_records_every_taxel_sample_the_emulator_sent(tmp_path, monkeypatch):
    """The emulator sends only while the twin's reader has its port open (before, pyserial's
    open flushes the input; after, nobody listens): a gate around its writes, opened once the
    port is open and closed when the reader is stopped (after letting it read what was sent).
    The gate's own record of what it let through is what the emulator sent to the twin; the
    session must hold each of them: the reader's own stop() reads what is still on the line."""
    from twin.controllers import make_palm_controller
    from twin.procedure import PALM_STUDY
    from twinmode.live import run_twin

    gate = {"open": False}
    sent_us: list[int] = []
    open_serial = real.tactile._open_serial
    stop = real.tactile.TaxelStreamReader.stop

    def opened(port, baud):
        ser = open_serial(port, baud)
        gate["open"] = True
        return ser

    def stopped(self):
        gate["open"] = False  # nothing is sent after this; stop() must read what was
        stop(self)

    monkeypatch.setattr(real.tactile, "_open_serial", opened)
    monkeypatch.setattr(real.tactile.TaxelStreamReader, "stop", stopped)
    array, calibration = unit()
    path = tmp_path / "s.h5"

    def writer(x0: float) -> SessionWriter:
        return SessionWriter(
            path,
            n_taxels=12,
            rate_hz=100.0,
            object_name="cylinder",
            mode="live-active",
            config={},
            phase_names=[p.name for p in PALM_STUDY.phases],
            calibration=calibration,
            used_channels=array.params.used_channels,
            x0_m=x0,
            flush_every=100,
        )

    write = EmulatedTaxelPort.write_sample

    def gated(port, device_time_us, pressures_pa):
        if not gate["open"]:
            return False
        ok = write(port, device_time_us, pressures_pa)
        if ok:
            sent_us.append(int(device_time_us))
        return ok

    # gated from the plant's first sample: it starts sending as soon as it starts, before the
    # twin opens the port (a sample left on the line then would be the twin's, not the gate's)
    monkeypatch.setattr(EmulatedTaxelPort, "write_sample", gated)
    emu = EmulatedETroll(PlantParams(), HardwareConfig())
    try:
        _, taxel_port = emu.start()
        _, error = run_twin(
            emu.host_config(),
            taxel_port,
            "cylinder",
            writer,
            mode="active",
            procedure=PALM_STUDY,
            palm=make_palm_controller("dynamic"),
            rate_hz=100.0,
        )
    finally:
        emu.stop()
    assert error is None
    s = read_session(path)
    stream = s["taxel_stream"]
    # what the gate let through is what the emulator sent to the twin (the plant counts a
    # sample the gate held back as dropped)
    sent = len(sent_us)
    assert sent > 300  # a palm study: ~10 s of 45 Hz
    assert emu.stats.taxel_samples - emu.stats.taxel_dropped == sent
    assert len(stream["device_s"]) == sent  # every sample the emulator sent, none missed
    np.testing.assert_array_equal(np.round(stream["device_s"] * 1e6).astype(int), sent_us)
    assert stream["raw"].shape == (sent, 12) and np.isfinite(stream["raw"]).all()
    assert np.all(np.diff(stream["arrival_s"]) >= 0)
    assert s["taxel_stream_stats"]["dropped"] == 0 and s["taxel_stream_stats"]["gaps"] == 0
    # the twin ran at 100 Hz: its ticks on the 10 ms grid, more ticks than samples (how many more
    # depends on how late a loaded machine runs the loop: the loop's rate is the twin loop
    # benchmark's figure, not this test's), and each tick's real reading is the newest sample of
    # the stream by then
    assert s["rate_hz"] == 100.0 and s["ended"] == "complete"
    # on the 10 ms grid on average: a late tick is followed by quicker ones that catch up with
    # the grid (absolute deadlines), so the median spacing depends on the machine's load (8.3 ms
    # seen on 2 busy cores) but the mean does not
    t = s["t"]
    assert (t[-1] - t[0]) / (t.size - 1) == pytest.approx(0.01, abs=1e-3)
    assert s["ticks"] > sent
    rows = {r.tobytes() for r in stream["raw"]}
    assert all(r.tobytes() in rows for r in s["real_raw"])
    # a replay of the 100 Hz session senses at its rate, so it predicts what the live twin did
    from twinmode.mirror import replay
    from twinmode.session import as_record

    again = replay(as_record(s))
    np.testing.assert_array_equal(again["predicted_raw"], s["predicted_raw"])


@pytest.mark.parametrize("rate", ["0", "-45", "abc", "nan", "inf", "", "100000"])
def test_bad_rate_hz_is_one_line(tmp_path, rate):
    out = tmp_path / "s.h5"
    res = subprocess.run(
        [
            *ETROLL,
            "twin",
            "--port",
            "/dev/null",
            "--taxel-port",
            "/dev/null",
            "--object",
            "cylinder",
            "--rate-hz",
            rate,
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "--rate-hz" in res.stderr
    assert not out.exists()


def test_rate_hz_with_replay_is_one_line(tmp_path):
    out = tmp_path / "s.h5"
    res = subprocess.run(
        [
            *ETROLL,
            "twin",
            "--replay",
            str(tmp_path / "run.h5"),
            "--rate-hz",
            "100",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "--rate-hz" in res.stderr and not out.exists()
