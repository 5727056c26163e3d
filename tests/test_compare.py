"""etroll compare: the gap between a session's real and predicted taxel traces (twinmode.compare).

The traces come from the project's own sensor model (a short palm-study roll of the cylinder,
sensed twice with different noise); the expectations are independent of the implementation:
an identical pair, a pair shifted by a known number of samples, a pair scaled by a known factor,
and white noise of a known level (r = sd / sqrt(sd^2 + sigma^2)).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from etroll.cli import main
from twinmode.compare import compare_session, compare_traces
from twinmode.compare_io import SessionError, load_session, write_session
from twinmode.trace_checks import fill_gaps

RATE = 45.0


@pytest.fixture(scope="module")
def sensed(roll_of):
    """(roll, traces, the same roll sensed with other noise, a noise-free sensing)."""
    from twin.taxels import sense_roll

    roll = roll_of("cylinder", study=True)
    other = dataclasses.replace(roll, config=dataclasses.replace(roll.config, seed=7))
    return roll, sense_roll(roll), sense_roll(other), sense_roll(roll, noise=False)


def peaked(result):
    """The per-channel rows whose channel has a Table II peak in both traces."""
    rows = [row for row in result["per_channel"] if row["real_peaks"] and row["predicted_peaks"]]
    assert len(rows) >= 4  # the cylinder rolls over most of the strip
    return rows


def session_file(path, sensed, real_raw=None, predicted_raw=None, t=None):
    roll, a, b, _ = sensed
    cal = a.calibration
    return write_session(path, roll.t_s if t is None else t,
                         a.raw_pa if real_raw is None else real_raw,
                         b.raw_pa if predicted_raw is None else predicted_raw,
                         cal.slope_pa_per_n, cal.intercept_pa, a.used_channels, RATE)


# ---------------------------------------------------------------------------- metrics
def test_identical_traces(sensed):
    roll, a, _, _ = sensed
    ch = list(a.used_channels)
    res = compare_traces(roll.t_s, a.filtered_n, a.filtered_n.copy(), RATE, ch)
    assert res["offset"]["samples"] == 0 and res["offset"]["s"] == 0.0
    assert res["channels"] == ch and res["overlap_samples"] == roll.t_s.size
    for row in res["per_channel"]:
        assert row["r"] == pytest.approx(1.0, abs=1e-12)
        assert row["nrmse"] == 0.0
    for row in peaked(res):
        assert row["amplitude_ratio"] == 1.0 and row["width_ratio"] == 1.0
        assert row["peak_time_error_s"] == 0.0
    m = res["median"]
    assert (m["r"], m["nrmse"], m["amplitude_ratio"], m["width_ratio"]) == \
        pytest.approx((1.0, 0.0, 1.0, 1.0))
    assert m["abs_peak_time_error_s"] == 0.0


@pytest.mark.parametrize("k", [4, -7])
def test_a_shifted_prediction_gives_the_offset(sensed, k):
    """real[n] = base[n + 10], predicted[n] = base[n + 10 + k]: the real stream lags the
    predicted one by k samples (k / 45 s); after the shift the overlap is the same data."""
    _, a, _, _ = sensed
    base = a.filtered_n
    n = base.shape[0] - 20
    real, pred = base[10:10 + n], base[10 + k:10 + k + n]
    res = compare_traces(np.arange(n) / RATE, real, pred, RATE, list(a.used_channels))
    assert res["offset"]["samples"] == k
    assert res["offset"]["s"] == pytest.approx(k / RATE)
    assert res["overlap_samples"] == n - abs(k)
    for row in res["per_channel"]:
        assert row["r"] == pytest.approx(1.0, abs=1e-12) and row["nrmse"] == 0.0
    for row in peaked(res):
        assert row["peak_time_error_s"] == 0.0 and row["amplitude_ratio"] == 1.0
        for pk in row["peaks"]:  # session times: the real peak comes k samples later
            assert pk["real_time_s"] - pk["predicted_time_s"] == pytest.approx(k / RATE)


def test_a_half_scaled_prediction(sensed):
    roll, a, _, _ = sensed
    res = compare_traces(roll.t_s, a.filtered_n, 0.5 * a.filtered_n, RATE,
                         list(a.used_channels))
    assert res["offset"]["samples"] == 0
    for row in res["per_channel"]:
        assert row["r"] == pytest.approx(1.0, abs=1e-12)
    for row in peaked(res):
        assert row["amplitude_ratio"] == pytest.approx(2.0)
    assert res["median"]["amplitude_ratio"] == pytest.approx(2.0)


def test_noise_lowers_r_as_expected(sensed):
    """White noise sigma on a trace of standard deviation sd: r = sd / sqrt(sd^2 + sigma^2),
    and RMSE = sigma."""
    _, _, _, clean = sensed
    x = clean.calibrated_n
    t = np.arange(x.shape[0]) / RATE
    ch = list(clean.used_channels)
    rng = np.random.default_rng(5)
    medians = []
    for sigma in (0.01, 0.03, 0.1):
        res = compare_traces(t, x, x + rng.normal(0.0, sigma, x.shape), RATE, ch)
        # the peaks are wide and smooth: strong noise may move the estimate by a sample or two
        assert abs(res["offset"]["samples"]) <= 2
        for row in res["per_channel"]:
            sd = x[:, row["channel"]].std()
            if sd > 0.02:
                assert row["r"] == pytest.approx(sd / np.hypot(sd, sigma), abs=0.05)
                assert row["rmse"] == pytest.approx(sigma, rel=0.15)
        medians.append(res["median"]["r"])
    assert medians[0] > medians[1] > medians[2]


def test_the_model_against_itself_with_other_noise(sensed):
    roll, a, b, _ = sensed
    res = compare_traces(roll.t_s, a.filtered_n, b.filtered_n, RATE, list(a.used_channels))
    assert res["offset"]["samples"] == 0
    for row in peaked(res):
        assert row["r"] > 0.99
        assert row["amplitude_ratio"] == pytest.approx(1.0, abs=0.02)
    assert res["median"]["abs_peak_time_error_s"] <= 1 / RATE


def test_a_channel_without_peaks_has_no_ratios():
    t = np.arange(200) / RATE
    bump = np.exp(-0.5 * ((t - 2.0) / 0.3) ** 2)
    real = np.column_stack([bump, 0.01 * np.sin(t)])  # channel 1: below 0.05 N, no peak
    res = compare_traces(t, real, real * 1.1, RATE, [0, 1])
    row0, row1 = res["per_channel"]
    assert row0["amplitude_ratio"] == pytest.approx(1 / 1.1)
    assert np.isnan(row1["amplitude_ratio"]) and np.isnan(row1["peak_time_error_s"])
    assert res["median"]["amplitude_ratio"] == pytest.approx(1 / 1.1)  # NaN ignored


@pytest.mark.parametrize("bad, message", [
    (dict(rate_hz=0.0), "sample rate"),
    (dict(rate_hz=float("nan")), "sample rate"),
    (dict(predicted_cal=np.zeros((100, 3))), "disagree"),
    (dict(t=np.arange(99) / RATE), "samples"),
    (dict(t=np.arange(100) / 100.0), "rate"),
    (dict(channels=[2]), "channel 2"),
    (dict(channels=[]), "non-empty"),
    (dict(real_cal=np.where(np.arange(100)[:, None] == 50, np.nan, 1.0) * np.ones((100, 2))),
     "fill gaps"),
])
def test_compare_traces_validates(bad, message):
    x = np.random.default_rng(0).normal(size=(100, 2))
    args = dict(t=np.arange(100) / RATE, real_cal=x, predicted_cal=x, rate_hz=RATE,
                channels=[0, 1])
    args.update(bad)
    with pytest.raises(ValueError, match=message):
        compare_traces(**args)


def test_fill_gaps_interpolates_in_time():
    t = np.arange(10) / RATE
    x = np.column_stack([3.0 * t + 1.0, np.ones(10)])
    x[[0, 4, 5, 9], 0] = np.nan
    filled, counts = fill_gaps(t, x)
    assert counts.tolist() == [4, 0]
    inside = np.arange(1, 9)
    assert filled[inside, 0] == pytest.approx(3.0 * t[inside] + 1.0)
    assert filled[0, 0] == filled[1, 0] and filled[9, 0] == filled[8, 0]  # ends held
    with pytest.raises(ValueError, match="all NaN"):
        fill_gaps(t, np.full((10, 1), np.nan))


# ---------------------------------------------------------------------------- session files
def test_session_round_trip_with_gaps(sensed, tmp_path):
    roll, a, b, _ = sensed
    raw = a.raw_pa.copy()
    raw[100:112, 6] = np.nan  # a gap in a channel with contact
    raw[:3, 8:] = np.nan  # a late start on the channels not yet touched
    path = session_file(tmp_path / "s.h5", sensed, real_raw=raw)
    res = compare_session(path)
    used = list(a.used_channels)
    gaps = res["session"]["interpolated"]
    assert gaps["real_samples"] == 12 + 3 * 3 and gaps["predicted_samples"] == 0
    assert gaps["real_per_channel"] == {"6": 12, "8": 3, "9": 3, "10": 3}
    assert res["session"]["filtered"] and res["session"]["filter_window"] == 20
    assert res["channels"] == used and res["offset"]["samples"] == 0
    whole = compare_traces(roll.t_s, a.filtered_n, b.filtered_n, RATE, used)
    for got, want in zip(res["per_channel"], whole["per_channel"], strict=True):
        if got["real_peaks"]:
            assert got["r"] == pytest.approx(want["r"], abs=0.01)
    # unfiltered, on two channels
    raw_res = compare_session(path, channels=[6, 7], filtered=False)
    assert raw_res["channels"] == [6, 7] and not raw_res["session"]["filtered"]
    s = load_session(path, filtered=False)
    # calibrated, then re-zeroed on the stream's own rest: the same trace less a constant, and
    # that constant is the trace's mean before the object touched (the first 0.3 s here: the
    # grasp closes after that)
    shift = s.real[:, 7] - a.calibrated_n[:, 7]
    assert np.ptp(shift) < 1e-9
    rest = slice(0, int(0.3 * RATE))
    assert abs(float(np.mean(s.real[rest, 7]))) < 1e-3
    assert s.rest["real"]["rezeroed"] and s.rest["real"]["samples"] >= 0.3 * RATE


def test_a_stream_is_rezeroed_on_its_own_rest(tmp_path):
    """A real strip whose absolute pressure sits 300 Pa above the calibration's intercepts
    (another day's weather, tens of mN) reads zero at rest after loading, and its peak keeps
    its height above rest; a session that starts in contact is left as it was."""
    from twin.taxels import unit

    arr, cal = unit()
    t = np.arange(0, 4.0, 1 / RATE)
    n = len(t)
    real = np.tile(cal.intercept_pa + 300.0, (n, 1))
    bump = np.exp(-0.5 * ((t - 2.0) / 0.3) ** 2)
    real[:, 5] += 0.4 * cal.slope_pa_per_n[5] * bump
    pred = np.tile(cal.intercept_pa, (n, 1))
    pred[:, 5] += 0.4 * cal.slope_pa_per_n[5] * bump
    path = write_session(tmp_path / "s.h5", t, real, pred, cal.slope_pa_per_n,
                         cal.intercept_pa)
    s = load_session(path, filtered=False)
    assert np.abs(s.real[:10]).max() < 1e-3  # the chip noise: 5 Pa at ~7000 Pa/N
    assert s.real[:, 5].max() == pytest.approx(0.4, abs=1e-3)
    res = compare_session(path, filtered=False)
    assert res["median"]["nrmse"] == pytest.approx(0.0, abs=1e-6)
    assert res["loaded_channels"] == [5]
    assert 0 not in res["loaded_channels"] and 1 in res["not_loaded"]
    started_in_contact = write_session(tmp_path / "c.h5", t[80:], real[80:], pred[80:],
                                       cal.slope_pa_per_n, cal.intercept_pa)
    assert not load_session(started_in_contact, filtered=False).rest["real"]["rezeroed"]


def test_the_lag_search_is_bounded_and_says_when_it_is_ambiguous():
    """A trace shifted by 2 s is out of the default +-1 s search: the best lag sits on the
    bound and the alignment is said to be ambiguous; a periodic trace (two identical peaks 3 s
    apart) is ambiguous with the search widened to 4 s; a single peak shifted by 0.2 s is
    found exactly and is not ambiguous."""
    from twinmode.compare import time_offset

    t = np.arange(0, 20.0, 1 / RATE)

    def peak(at: float) -> np.ndarray:
        return np.exp(-0.5 * ((t - at) / 0.4) ** 2)

    lag, _, why = time_offset(peak(12.0), peak(10.0), max_lag=int(1.0 * RATE))
    assert lag == int(1.0 * RATE) and why and "bound" in why
    lag, _, why = time_offset(peak(10.2), peak(10.0), max_lag=int(1.0 * RATE))
    assert lag == 9 and why is None
    twin_peaks = peak(8.0) + peak(11.0)
    lag, _, why = time_offset(twin_peaks, peak(8.0) + peak(11.0) + 0.0, max_lag=int(4 * RATE),
                              separation=int(0.2 * RATE))
    assert lag == 0 and why is None  # the same trace: its own zero lag is unique enough
    lag, _, why = time_offset(peak(11.0), peak(8.0) + peak(14.0), max_lag=int(4 * RATE),
                              separation=int(0.2 * RATE))
    assert abs(lag) == 3 * RATE and why and "within" in why


def test_session_offset_comes_from_the_used_channels(sensed, tmp_path):
    """The predicted stream (other noise) runs 6 samples ahead of the real one: the offset is
    found on the used channels, whichever channels are compared."""
    roll, a, b, _ = sensed
    k, n = 6, roll.t_s.size - 20
    path = session_file(tmp_path / "s.h5", sensed, real_raw=a.raw_pa[10:10 + n],
                        predicted_raw=b.raw_pa[10 + k:10 + k + n], t=roll.t_s[:n])
    for channels in (None, [3], [7, 9]):
        res = compare_session(path, channels=channels)
        assert res["offset"]["samples"] == k and res["offset"]["s"] == pytest.approx(k / RATE)
        assert res["offset"]["channels"] == list(a.used_channels)
    assert res["channels"] == [7, 9]
    assert all(row["r"] > 0.99 for row in res["per_channel"])


def test_load_session_refuses_an_all_nan_channel(sensed, tmp_path):
    raw = sensed[1].raw_pa.copy()
    raw[:, 3] = np.nan
    path = session_file(tmp_path / "s.h5", sensed, real_raw=raw)
    with pytest.raises(SessionError, match="channel 3 has no sample"):
        load_session(path)
    with pytest.raises(SessionError, match="channel 3 has no sample"):
        load_session(path, channels=[5, 6])  # a used channel still gives the offset
    raw[:, 0] = np.nan  # an unused channel without samples: fine
    raw[:, 3] = sensed[1].raw_pa[:, 3]
    path = session_file(tmp_path / "s.h5", sensed, real_raw=raw)
    assert load_session(path).channels == list(sensed[1].used_channels)


def _broken(path, sensed, case):
    session_file(path, sensed)
    with h5py.File(path, "a") as f:
        if case == "format":
            f.attrs["format"] = "etroll-roll"
        elif case == "missing":
            del f["predicted/raw"]
        elif case == "shapes":
            pred = f["predicted/raw"][()]
            del f["predicted/raw"]
            f["predicted/raw"] = pred[:, :11]
        elif case == "nan":
            f["real/raw"][:, 5] = np.nan
        elif case == "rate":
            f.attrs["rate_hz"] = -45.0


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "etroll", "compare", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("case, args, message", [
    ("text", [], "not an HDF5 file"),
    ("format", [], "not an E-TRoll session"),
    ("missing", [], "missing /predicted/raw"),
    ("shapes", [], "/predicted/raw has shape"),
    ("nan", [], "channel 5 has no sample"),
    ("rate", [], "rate_hz"),
    ("good", ["--channels", "12"], "channel 12"),
    ("good", ["--plot", "{tmp}/no-such-dir/out.png"], "does not exist"),
])
def test_bad_input_one_line_exit_2(sensed, tmp_path, case, args, message):
    path = tmp_path / "s.h5"
    if case == "text":
        path.write_text("t,p0\n0,1\n")
    else:
        _broken(path, sensed, case)
    before = sorted(p.name for p in tmp_path.iterdir())
    res = run_cli(str(path), *(a.format(tmp=tmp_path) for a in args))
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("etroll compare: error:"), res.stderr
    assert message in lines[0] and res.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_the_plot_is_checked_before_the_work(sensed, tmp_path, monkeypatch, capsys):
    import twinmode.compare

    def computed(*a, **k):
        raise AssertionError("compared before the outputs were checked")

    monkeypatch.setattr(twinmode.compare, "compare_traces", computed)
    path = session_file(tmp_path / "s.h5", sensed)
    (tmp_path / "old.png").write_bytes(b"x")
    assert main(["compare", str(path), "--plot", str(tmp_path / "old.png")]) == 2
    assert main(["compare", str(path), "--plot", str(tmp_path / "out.txt")]) == 2
    err = capsys.readouterr().err
    assert "old.png exists; pass --force" in err and "unsupported format .txt" in err
    assert (tmp_path / "old.png").read_bytes() == b"x"


def test_cli_table_json_and_plot(sensed, tmp_path, capsys):
    path = session_file(tmp_path / "s.h5", sensed)
    png = tmp_path / "cmp.png"
    assert main(["compare", str(path), "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "offset: +0.000 s (+0 samples" in out and "median" in out
    assert f"written to {png}" in out
    assert len([ln for ln in out.splitlines() if ln.split()[:1] and ln.split()[0].isdigit()]) \
        == len(sensed[1].used_channels)
    head = png.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    assert width > 1000 and height > 600
    assert main(["compare", str(path), "--json", "--raw", "--channels", "6", "7"]) == 0
    res = json.loads(capsys.readouterr().out)  # strict JSON: no NaN
    assert res["channels"] == [6, 7] and res["session"]["filtered"] is False
    assert set(res["per_channel"][0]) >= {"r", "nrmse", "peak_time_error_s", "amplitude_ratio",
                                          "width_ratio", "peaks"}
    assert res["offset"]["convention"].startswith("positive: the real stream lags")
    assert main(["compare", str(path), "--json", "--channels", "0"]) == 0  # no peaks: nulls
    row = json.loads(capsys.readouterr().out)["per_channel"][0]
    assert row["amplitude_ratio"] is None and row["peaks"] == []


def test_a_short_trace_with_more_channels_than_samples():
    x = np.random.default_rng(2).normal(size=(5, 12))
    res = compare_traces(np.arange(5) / RATE, x, x, RATE, list(range(12)))
    assert res["offset"]["samples"] == 0 and res["median"]["r"] == pytest.approx(1.0)


# ---------------------------------------------------------------------------- the noise floor
def test_each_figure_is_shown_beside_its_noise_floor(sensed, tmp_path, capsys):
    """--floor: a second session's real stream against this one's. Against itself the floor is
    r 1 and NRMSE 0; against the same stream plus white noise of sd sigma (N, unfiltered) its
    NRMSE is sigma over the channel's range, as the definition says."""
    _, a, _, _ = sensed
    path = session_file(tmp_path / "a.h5", sensed)
    assert main(["compare", str(path), "--floor", str(path), "--json", "--raw",
                 "--no-object-check"]) == 0
    res = json.loads(capsys.readouterr().out)
    for row in res["per_channel"]:
        if row["loaded"]:
            assert row["floor_r"] == pytest.approx(1.0) and row["floor_nrmse"] == 0.0
    assert res["floor"]["median"]["nrmse"] == 0.0 and res["floor"]["offset_s"] == 0.0
    sigma_n = 0.02
    rng = np.random.default_rng(11)
    noisy = a.raw_pa + rng.normal(0.0, 1.0, a.raw_pa.shape) * sigma_n * \
        a.calibration.slope_pa_per_n
    other = session_file(tmp_path / "b.h5", sensed, real_raw=noisy)
    assert main(["compare", str(path), "--floor", str(other), "--json", "--raw",
                 "--no-object-check"]) == 0
    res = json.loads(capsys.readouterr().out)
    x = (a.raw_pa - a.calibration.intercept_pa) / a.calibration.slope_pa_per_n
    for row in res["per_channel"]:
        if row["loaded"]:
            span = np.ptp(x[:, row["channel"]])
            assert row["floor_nrmse"] == pytest.approx(sigma_n / span, rel=0.15)
    assert main(["compare", str(path), "--floor", str(other), "--no-object-check"]) == 0
    out = capsys.readouterr().out
    assert "r (floor)" in out and "NRMSE (floor)" in out and "noise floor: b.h5" in out
    assert main(["compare", str(path), "--no-object-check"]) == 0
    assert "noise floor: not measured (--floor" in capsys.readouterr().out


def test_a_floor_from_another_rate_is_one_line(sensed, tmp_path):
    roll, a, b, _ = sensed
    path = session_file(tmp_path / "a.h5", sensed)
    cal = a.calibration
    other = write_session(tmp_path / "b.h5", roll.t_s * 0.5, a.raw_pa, b.raw_pa,
                          cal.slope_pa_per_n, cal.intercept_pa, a.used_channels, 2 * RATE)
    res = run_cli(str(path), "--floor", str(other), "--no-object-check")
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "a noise floor needs the same rate" in lines[0], res.stderr
