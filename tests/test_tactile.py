"""The taxel stream (real/taxel_format.py, real/tactile.py, real/stream_record.py) through a real
pseudo-terminal: an EmulatedTaxelPort (real/emulator/taxels.py) writes, a TaxelStreamReader reads
with pyserial in its thread. No mocks. Every emulator and reader is closed by its own context
manager."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from real.emulator import EmulatedTaxelPort
from real.stream_record import StreamRecorder, replay_stream
from real.tactile import TaxelStreamReader
from real.taxel_format import (
    DEFAULT_N_TAXELS,
    DEVICE_TIME_WRAP_US,
    MAX_LINE_BYTES,
    PRESSURE_DECIMALS,
    MalformedLine,
    TaxelSample,
    TaxelStreamError,
    TaxelStreamLost,
    format_sample,
    parse_line,
)

PERIOD_US = 22222  # 45 Hz device clock, us (paper III-C rate)
BASE_PA = 101325.0 + 2000.0  # atmosphere plus the rubber's preload (twin.sensor's assumption)


def pressures(k: int, n: int = DEFAULT_N_TAXELS) -> np.ndarray:
    """A deterministic, 2-decimal sample k (so that the line format carries it exactly)."""
    return np.round(BASE_PA + 0.16 * np.arange(n) + 3.17 * k, 2)


def wait_for(pred, timeout_s: float = 3.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def wait_lines(reader: TaxelStreamReader, n: int, timeout_s: float = 3.0) -> None:
    wait_for(lambda: reader.stats()["lines"] >= n, timeout_s,
             f"{n} lines (stats {reader.stats()})")


def collect(reader: TaxelStreamReader, n: int, timeout_s: float = 3.0) -> list[TaxelSample]:
    out: list[TaxelSample] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        out += reader.drain()
        if len(out) < n:
            time.sleep(0.005)
    return out


# --- the line format, no port --------------------------------------------------------------------


def test_format_then_parse_round_trips_within_the_quantum():
    from twin.sensor import BarometerParams

    quantum = BarometerParams().quantum_pa
    assert 0.5 * 10.0**-PRESSURE_DECIMALS < quantum / 10  # the docstring's "lossless enough"
    p = np.random.default_rng(1).uniform(9e4, 1.1e5, 12)
    line = format_sample(123456789, p)
    assert line.endswith(b"\n") and line.count(b",") == 12
    s = parse_line(line[:-1])
    assert s is not None and s.device_time_s == 123.456789 and np.isnan(s.arrival_time_s)
    assert np.max(np.abs(s.pressures_pa - p)) <= 0.005 + 1e-9
    assert format_sample(DEVICE_TIME_WRAP_US + 5, p).startswith(b"5,")  # the 32-bit counter
    assert parse_line(b"1," + b",".join([b"2"] * 12) + b"\r") is not None  # \r\n accepted
    assert parse_line(b"# E-TRoll taxels v1") is None and parse_line(b"") is None


@pytest.mark.parametrize("bad, match", [
    (-1, "device_time_us must be >= 0"), (1.5, "must be an integer"),
    (True, "must be an integer")])
def test_format_sample_rejects_bad_times(bad, match):
    with pytest.raises(ValueError, match=match):
        format_sample(bad, np.ones(12))


@pytest.mark.parametrize("p, match", [
    (np.array([1.0, np.nan]), "finite"), (np.array([1.0, -2.0]), ">= 0 Pa"),
    (np.ones((2, 2)), "1-D"), (np.array([]), "non-empty")])
def test_format_sample_rejects_bad_pressures(p, match):
    with pytest.raises(ValueError, match=match):
        format_sample(0, p)


GOOD_P = ",".join(["103325.12"] * 12)
#: (line, kind) for every malformed kind of the default parser.
MALFORMED = [
    ("123,1.0,2.0", "fields"),
    (f"123,{GOOD_P},7", "fields"),
    (f"123,{GOOD_P},", "fields"),
    (f"12a,{GOOD_P}", "time"),
    (f"-5,{GOOD_P}", "time"),
    (f"1.5,{GOOD_P}", "time"),
    (f"{DEVICE_TIME_WRAP_US},{GOOD_P}", "time"),
    (",".join(["123", "abc"] + ["1.0"] * 11), "number"),
    (",".join(["123", "1.0 "] + ["1.0"] * 11), "number"),
    (",".join(["123", "nan"] + ["1.0"] * 11), "nonfinite"),
    (",".join(["123", "-inf"] + ["1.0"] * 11), "nonfinite"),
    (",".join(["123", "1e999"] + ["1.0"] * 11), "nonfinite"),
    (",".join(["123", "-0.5"] + ["1.0"] * 11), "negative"),
    ("123,\xe9" + GOOD_P[1:], "encoding"),
]


@pytest.mark.parametrize("line, kind", MALFORMED)
def test_parse_line_names_the_kind(line, kind):
    with pytest.raises(MalformedLine) as e:
        parse_line(line.encode("latin-1"))
    assert e.value.kind == kind and isinstance(e.value, ValueError)


# --- through the pty -----------------------------------------------------------------------------


def test_lines_arrive_in_order_stamped_on_arrival():
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        assert dev.port.startswith("/dev/")
        assert reader.latest() is None
        written = []
        dev.write_line("# E-TRoll taxel stream, 12 taxels, 45 Hz")
        for k in range(10):
            t = time.monotonic()
            if k == 5:
                assert dev.write_line(format_sample(k * PERIOD_US, pressures(k))[:-1] + b"\r\n")
            else:
                assert dev.write_sample(k * PERIOD_US, pressures(k))
            written.append(t)
            if k == 0:
                first = reader.wait_for_first(2.0)  # the newest once one has arrived
                assert first.device_time_s == 0.0
            time.sleep(0.01)
        got = collect(reader, 10)
        assert [s.device_time_s for s in got] == [k * PERIOD_US / 1e6 for k in range(10)]
        for k, s in enumerate(got):
            np.testing.assert_array_equal(s.pressures_pa, pressures(k))
            assert written[k] <= s.arrival_time_s < written[k] + 0.5  # stamped on arrival
            assert not s.pressures_pa.flags.writeable
        arrivals = [s.arrival_time_s for s in got]
        assert arrivals == sorted(arrivals)
        assert reader.latest() == got[-1]
        st = reader.stats()
        assert (st["lines"], st["samples"], st["ignored"], st["malformed"]) == (11, 10, 1, 0)
        assert st["lines"] == st["samples"] + st["ignored"] + st["malformed"]
        assert reader.drain() == []


def _stopping_reader_given(parts: list[range], gap_s: float = 0.0) -> list[float]:
    """The device times a reader receives of sample 0, sent before it is told to stop, and of
    ``parts``, each one write (a burst), ``gap_s`` apart, sent after its stop flag is set
    while its thread waits in select (the window a real stop() passes through between
    setting the flag and the thread's exit; the flag is set by hand to place them there)."""
    with EmulatedTaxelPort() as dev:
        reader = TaxelStreamReader(dev.port).start()
        try:
            assert dev.write_sample(0, pressures(0))
            reader.wait_for_first(2.0)
            wait_for(lambda: reader._thread.is_alive(), what="the reader thread")
            time.sleep(0.2)  # the thread is back in its select, waiting for the line
            reader._stop.set()  # stopping: the thread waits in select, not yet woken
            for i, part in enumerate(parts):
                if i:
                    time.sleep(gap_s)
                assert dev.write_line(b"".join(format_sample(k * PERIOD_US, pressures(k))
                                               for k in part))
            reader._thread.join(2.0)
        finally:
            reader.stop()
        return [s.device_time_s for s in reader.drain()]


def test_stop_reads_what_is_already_on_the_line():
    """Samples that reach the line while the reader is stopping (its stop flag set, the port
    still open) are received, not dropped: a stopping reader reads what the line holds before
    it closes. Here 20 samples reach the line at once (one write), as a burst the reader had
    not read yet when it was told to stop."""
    got = _stopping_reader_given([range(1, 21)])
    assert got == [k * PERIOD_US / 1e6 for k in range(21)]


def test_stop_reads_a_burst_still_crossing_the_line():
    """A burst that reaches the port in two parts while the reader is stopping (the second 5 ms
    after the first: a loaded host passes a pseudo-terminal's write on in pieces, and a real
    wire at 115,200 baud takes 8.7 ms a sample) is read whole: the stopping reader waits for
    the line to be quiet (real.tactile.STOP_QUIET_S), not only for what the port held when it
    looked. Reading only that, it dropped the second part (and CI saw the flake in the test
    above)."""
    got = _stopping_reader_given([range(1, 11), range(11, 21)], gap_s=0.005)
    assert got == [k * PERIOD_US / 1e6 for k in range(21)]


def test_device_time_wrap_at_2_32_us_unwraps():
    start = DEVICE_TIME_WRAP_US - 4 * PERIOD_US
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        for k in range(10):
            dev.write_sample(start + k * PERIOD_US, pressures(k))  # format_sample wraps
        got = collect(reader, 10)
    times = np.array([s.device_time_s for s in got])
    np.testing.assert_allclose(times, (start + np.arange(10) * PERIOD_US) / 1e6, rtol=0,
                               atol=1e-9)
    assert times[-1] > DEVICE_TIME_WRAP_US / 1e6 and np.all(np.diff(times) > 0)
    st = reader.stats()
    assert st["backwards"] == 0 and st["gaps"] == 0


def test_gaps_are_counted_from_the_estimated_period():
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        ks = [k for k in range(40) if k not in (20, 21, 22)] + [39, 40]  # 3 missing, 1 repeat
        for k in ks:
            dev.write_sample(k * PERIOD_US + (k % 3) * 500, pressures(k))  # +-0.5 ms jitter
        dev.write_sample(5 * PERIOD_US, pressures(0))  # a device reset: time steps back
        collect(reader, len(ks) + 1)
        st = reader.stats()
    assert (st["gaps"], st["missed"], st["backwards"]) == (1, 3, 1)
    assert st["period_s"] == pytest.approx(PERIOD_US / 1e6, abs=1e-3)


def test_malformed_lines_are_counted_and_skipped_between_good_ones():
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        k = 0
        dev.write_sample(k * PERIOD_US, pressures(k))
        for line, _ in MALFORMED:
            dev.write_line(line.encode("latin-1"))
            k += 1
            dev.write_sample(k * PERIOD_US, pressures(k))
        dev.write_line(b"")
        dev.write_line(b"#comment")
        dev.write_line(b"x" * (MAX_LINE_BYTES + 100))  # too long, with its newline
        k += 1
        dev.write_sample(k * PERIOD_US, pressures(k))
        n_lines = 2 * len(MALFORMED) + 5
        wait_lines(reader, n_lines)
        got = reader.drain()
        st = reader.stats()
    assert [s.device_time_s for s in got] == [i * PERIOD_US / 1e6 for i in range(k + 1)]
    expected: dict[str, int] = {}
    for _, kind in MALFORMED:
        expected[kind] = expected.get(kind, 0) + 1
    expected["too_long"] = 1
    assert st["malformed_kinds"] == expected
    assert (st["lines"], st["samples"], st["ignored"]) == (n_lines, k + 1, 2)
    assert st["malformed"] == len(MALFORMED) + 1
    assert st["last_error"].startswith("too_long")


def test_a_10_kib_line_without_newline_is_discarded_up_to_the_next_newline():
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        dev.write_sample(0, pressures(0))
        assert dev.write_raw(b"7" * 10240) == 10240
        for k in range(1, 6):  # line 1 ends the long line: it is part of it
            dev.write_sample(k * PERIOD_US, pressures(k))
        got = collect(reader, 5)
        st = reader.stats()
    assert [s.device_time_s for s in got] == [k * PERIOD_US / 1e6 for k in (0, 2, 3, 4, 5)]
    assert st["malformed_kinds"] == {"too_long": 1} and st["lines"] == 6


def test_garbage_does_not_crash_the_reader_which_resyncs_at_the_next_newline():
    rng = np.random.default_rng(2024)
    expected, first_after_garbage = [], []
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        k = 0
        for burst in range(6):
            for j in range(4):
                dev.write_sample(k * PERIOD_US, pressures(k))
                (first_after_garbage if burst and j == 0 else expected).append(k)
                k += 1
            dev.write_garbage(rng, n_bytes=int(rng.integers(1, 300)))
            time.sleep(0.005)
        dev.write_line(b"")  # ends the last burst's truncated line
        for _ in range(3):
            dev.write_sample(k * PERIOD_US, pressures(k))
            expected.append(k)
            k += 1
        wait_for(lambda: (s := reader.latest()) is not None
                 and s.device_time_s == (k - 1) * PERIOD_US / 1e6, what="the last line")
        got = {round(s.device_time_s * 1e6) // PERIOD_US for s in reader.drain()}
        st = reader.stats()
        assert reader.running and not reader.lost
    assert set(expected) <= got  # every line not glued to a garbage tail
    assert not got & set(first_after_garbage)  # those completed a truncated line
    assert st["malformed"] >= 6 and dev.counts["garbage_bytes"] > 0
    assert st["lines"] == st["samples"] + st["ignored"] + st["malformed"]


def test_queue_overflow_drops_the_oldest_and_counts():
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port, queue_size=10) as reader:
        for k in range(50):
            dev.write_sample(k * PERIOD_US, pressures(k))
        wait_for(lambda: reader.stats()["samples"] == 50, what="50 samples")
        got = reader.drain()
        st = reader.stats()
    assert [round(s.device_time_s * 1e6) // PERIOD_US for s in got] == list(range(40, 50))
    assert st["dropped"] == 40 and st["queued"] == 0


def test_concurrent_drains_share_every_sample_once():
    n = 300
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        results: list[list[TaxelSample]] = [[], []]
        done = threading.Event()

        def consume(i: int) -> None:
            while not done.is_set():
                results[i] += reader.drain()
                time.sleep(0.001)
            results[i] += reader.drain()

        threads = [threading.Thread(target=consume, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        sent = []  # what reached the line: the port drops a sample it cannot write at once
        try:
            for k in range(n):
                if dev.write_sample(k * PERIOD_US, pressures(k)):
                    sent.append(k)
                if k % 50 == 0:
                    time.sleep(0.002)
            # on a loaded machine the reader may lag the burst: wait for what was sent
            wait_for(lambda: reader.stats()["samples"] == len(sent), timeout_s=30.0,
                     what=f"{len(sent)} samples")
        finally:
            done.set()
            for t in threads:
                t.join(timeout=5)
    assert len(sent) > n // 2
    ks = sorted(round(s.device_time_s * 1e6) // PERIOD_US for r in results for s in r)
    assert ks == sent  # each sample received once, by one of the two


def test_vanish_makes_the_reader_raise_stream_lost_naming_the_port():
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        for k in range(3):
            dev.write_sample(k * PERIOD_US, pressures(k))
        reader.wait_for_first(2.0)
        wait_for(lambda: reader.stats()["samples"] == 3, what="3 samples")
        dev.vanish()
        assert dev.write_sample(3 * PERIOD_US, pressures(3)) is False
        wait_for(lambda: reader.lost, what="the loss")
        wait_for(lambda: not reader.running, what="the thread to end")
        with pytest.raises(TaxelStreamLost, match=dev.port) as e:
            reader.latest()
        assert e.value.port == dev.port and len(e.value.pending) == 3
        assert isinstance(e.value, TaxelStreamError)
        with pytest.raises(TaxelStreamLost, match="lost"):
            reader.drain()
        with pytest.raises(TaxelStreamLost):
            reader.wait_for_first(0.1)
        st = reader.stats()
        assert st["lost"] and dev.port in str(e.value) and st["lost_cause"]


def test_wait_for_first_times_out_with_a_clear_message():
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        dev.write_line(b"# banner")
        dev.write_line(b"1,2,3")
        t0 = time.monotonic()
        with pytest.raises(TaxelStreamError, match=r"no valid taxel sample on /dev/.* within "
                                                   r"0.3 s .*1 malformed.*last malformed line: "
                                                   r"fields") as e:
            reader.wait_for_first(0.3)
        assert 0.3 <= time.monotonic() - t0 < 2.0
        assert not isinstance(e.value, TaxelStreamLost)


def test_open_and_start_errors():
    with pytest.raises(TaxelStreamError, match="cannot open taxel stream port /dev/nonexistent"):
        TaxelStreamReader("/dev/nonexistent-taxels").start()
    with pytest.raises(ValueError, match="n_taxels"):
        TaxelStreamReader("/dev/null", n_taxels=0)
    with pytest.raises(TaxelStreamError, match="not started"):
        TaxelStreamReader("/dev/null").wait_for_first(0.1)
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        with pytest.raises(TaxelStreamError, match="already started"):
            reader.start()


def _hook(line: bytes) -> TaxelSample | None:
    """Another device's format: ``T<ms>:p0;p1;p2`` in hPa, ``!`` lines are status."""
    text = line.decode("ascii").strip()
    if text.startswith("!"):
        return None
    head, _, body = text.partition(":")
    if not head.startswith("T"):
        raise ValueError(f"no T field in {text!r}")
    return TaxelSample(int(head[1:]) / 1e3, float("nan"),
                       np.array([float(v) * 100.0 for v in body.split(";")]))


def test_a_custom_parse_hook_works():
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port, n_taxels=3, parse=_hook,
                                                       wrap_s=None) as reader:
        dev.write_line(b"!boot ok")
        dev.write_line(b"T1000:1013.25;1013.50;1014.00")
        dev.write_line(b"garbage")
        dev.write_line(b"T1022:1013.25;1013.50")  # 2 taxels of 3
        dev.write_line(b"T1044:1013.00;1013.50;1014.00")
        got = collect(reader, 2)
        wait_lines(reader, 5)
        st = reader.stats()
    assert [s.device_time_s for s in got] == [1.0, 1.044]
    np.testing.assert_allclose(got[0].pressures_pa, [101325.0, 101350.0, 101400.0])
    assert st["malformed_kinds"] == {"parse": 1, "shape": 1} and st["ignored"] == 1


def test_a_parse_hook_bug_stops_the_reader_and_is_reported():
    def broken(line: bytes) -> TaxelSample | None:
        raise TypeError("bug in the hook")

    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port, parse=broken) as reader:
        dev.write_line(b"anything")
        wait_for(lambda: not reader.running, what="the thread to stop")
        with pytest.raises(TaxelStreamError, match="parse hook raised TypeError: bug"):
            reader.latest()


def test_emulator_never_blocks_and_drops_when_nobody_reads():
    with EmulatedTaxelPort() as dev:
        t0 = time.monotonic()
        ok = [dev.write_sample(k * PERIOD_US, pressures(k)) for k in range(600)]  # ~85 KB
        assert time.monotonic() - t0 < 2.0
        c = dev.counts
        assert c["dropped"] > 0 and c["written"] == sum(ok) > 50
        assert c["written"] + c["dropped"] + c["truncated"] == 600
        # a client then opens: the stale lines are flushed, new ones arrive whole
        with TaxelStreamReader(dev.port) as reader:
            for k in range(5):
                assert dev.write_sample((1000 + k) * PERIOD_US, pressures(k))
            got = collect(reader, 5)
            wait_lines(reader, 5 + (1 if c["truncated"] else 0))
            time.sleep(0.05)
            got += reader.drain()
    assert [round(s.device_time_s * 1e6) // PERIOD_US for s in got] == list(range(1000, 1005))


def test_record_then_replay_gives_the_same_samples(tmp_path):
    path = tmp_path / "stream.csv"
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader, \
            StreamRecorder(path) as rec:
        recorded = []
        for k in range(30):
            dev.write_sample(k * PERIOD_US, pressures(k))
            if k % 10 == 9:
                time.sleep(0.02)
                batch = reader.drain()
                rec.write(batch)
                recorded += batch
        batch = collect(reader, 30 - len(recorded))
        rec.write(batch)
        recorded += batch
    assert len(recorded) == 30 and rec.count == 30
    assert path.read_text().startswith("# etroll taxel stream recording v1")
    replayed = list(replay_stream(path))
    assert replayed == recorded  # times and pressures exactly
    t0 = time.monotonic()
    again = list(replay_stream(path, realtime=True))
    span = recorded[-1].arrival_time_s - recorded[0].arrival_time_s
    assert again == recorded and time.monotonic() - t0 >= span - 0.01

    bad = tmp_path / "bad.csv"
    bad.write_text(path.read_text() + "1.0,5,nan" + ",1.0" * 11 + "\n")
    with pytest.raises(ValueError, match=r"bad.csv:32: .*not a finite decimal"):
        list(replay_stream(bad))


def test_a_45_hz_stream_over_2_s_gives_90_samples_with_jitter_reported():
    n, period_s = 90, PERIOD_US / 1e6
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        t0 = time.monotonic()
        for k in range(n):  # the device's crystal is regular; the host's arrival jitters
            delay = t0 + k * period_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            assert dev.write_sample(k * PERIOD_US, pressures(k))
        got = collect(reader, n)
        st = reader.stats()
    assert len(got) == n and st["samples"] == n
    assert st["gaps"] == 0 and st["dropped"] == 0 and st["malformed"] == 0
    assert st["rate_hz"] == pytest.approx(45.0, rel=1e-3)
    assert st["jitter_samples"] == n
    assert st["arrival_jitter_s"] is not None and 0 <= st["arrival_jitter_s"] < 0.02
    assert st["arrival_spread_s"] >= st["arrival_jitter_s"]
    span = got[-1].arrival_time_s - got[0].arrival_time_s
    assert span == pytest.approx((n - 1) * period_s, abs=0.1)
    print(f"\n45 Hz over {span:.2f} s: {len(got)} samples, arrival jitter "
          f"{st['arrival_jitter_s'] * 1e3:.3f} ms sd, {st['arrival_spread_s'] * 1e3:.3f} ms "
          "spread")


def test_an_idle_reader_waits_without_spinning_and_leaks_no_descriptor():
    fds_before = len(os.listdir("/proc/self/fd"))
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        dev.write_sample(0, pressures(0))
        reader.wait_for_first(2.0)
        cpu0, wall0 = time.process_time(), time.monotonic()
        time.sleep(0.5)
        cpu = time.process_time() - cpu0
        assert cpu < 0.1 * (time.monotonic() - wall0)  # a spinning thread would take ~100 %
    with EmulatedTaxelPort() as dev, TaxelStreamReader(dev.port) as reader:
        dev.vanish()
        wait_for(lambda: reader.lost, what="the loss")
    assert len(os.listdir("/proc/self/fd")) == fds_before
