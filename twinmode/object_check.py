"""Which object the real traces fit: a recorded run (or a session) mirrored again with each
candidate object, its predicted taxels scored against the real ones.

A twin told the wrong object still runs to the end: its joints follow the real ones whatever
the object, and only the taxels disagree. So each candidate is mirrored through
:func:`twinmode.mirror.replay` (the observer on, as ``etroll twin`` runs) and scored by the median
NRMSE over the loaded taxels (:mod:`twinmode.trace_metrics`; both streams calibrated, re-zeroed on
their own rest, filtered by the paper's moving average). The run fits the object with the
smallest; the named object is *not* the one when another fits by at least ``MARGIN`` (its
NRMSE at most 1 / 1.25 of the named one's). ``sureness`` says by how much: the named object's
NRMSE over the best one's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from twin.sensor import moving_average
from twinmode.trace_metrics import loaded, nrmse, rezero

#: The objects of the paper (III-A), the default candidates.
PAPER_OBJECTS = ("cylinder", "hexagon", "square")
#: Another object fits better when its NRMSE is at most the named one's / MARGIN.
MARGIN = 1.25


@dataclass(frozen=True)
class ObjectFit:
    """The result of :func:`check_object`."""

    named: str
    scores: dict[str, float] = field(default_factory=dict)  # median NRMSE per candidate

    @property
    def best(self) -> str:
        finite = {k: v for k, v in self.scores.items() if np.isfinite(v)}
        return min(finite, key=finite.get) if finite else self.named

    @property
    def sureness(self) -> float:
        """The named object's NRMSE over the best one's (1: the named object fits best)."""
        b = self.scores.get(self.best, np.nan)
        n = self.scores.get(self.named, np.nan)
        return float(n / b) if b and np.isfinite(b) and np.isfinite(n) else float("nan")

    @property
    def mismatch(self) -> bool:
        return self.best != self.named and self.sureness >= MARGIN

    def message(self) -> str:
        order = sorted(self.scores.items(), key=lambda kv: (not np.isfinite(kv[1]), kv[1]))
        table = ", ".join(f"{k} {v:.3f}" for k, v in order)
        if self.mismatch:
            return (f"the real taxels fit a {self.best}, not the {self.named} named "
                    f"(median NRMSE {table}: the {self.named}'s is {self.sureness:.1f}x the "
                    f"{self.best}'s)")
        return f"the real taxels fit the {self.named} named (median NRMSE {table})"

    def as_dict(self) -> dict:
        return {"named": self.named, "best": self.best, "mismatch": self.mismatch,
                "sureness": self.sureness, "median_nrmse": dict(self.scores)}


def score(out: dict) -> float:
    """The median NRMSE over the loaded used taxels of one replay (:func:`twinmode.mirror.replay`'s
    dict), NaN when none was loaded."""
    cal = out["calibration"]
    used = list(out["used_channels"])
    real = cal.apply(np.asarray(out["real_raw"], dtype=float))
    pred = cal.apply(np.asarray(out["predicted_raw"], dtype=float))
    real, _, _ = rezero(real)
    pred, _, _ = rezero(pred)
    ok = np.isfinite(real).all(axis=1)
    if ok.sum() < 20:  # the moving average's window
        return float("nan")
    r = moving_average(real[ok][:, used], 20)
    p = moving_average(pred[ok][:, used], 20)
    keep = loaded(r)
    if not keep.any():
        return float("nan")
    return float(np.nanmedian(nrmse(r, p)[keep]))


def check_object(record: dict, candidates=PAPER_OBJECTS, known: dict | None = None,
                 sensor_unit=None, **replay_kw) -> ObjectFit:
    """Mirror ``record`` (what :func:`twinmode.mirror.replay` takes) with each candidate object and
    score it (module docstring); ``known``: replays already made, by object name (e.g. the
    session's own: ``{named: replay_dict}``), not made again; ``sensor_unit``: the strip
    (BarometerArray, Calibration) to predict with, e.g. a params file's (default the
    project's unit); ``replay_kw`` go to every replay (params, observe, ...)."""
    import copy

    from twinmode.mirror import replay

    named = str(record["config"]["object_name"])
    names = list(dict.fromkeys([named, *candidates]))
    scores = {k: score(v) for k, v in (known or {}).items()}
    for name in names:
        if name in scores:
            continue
        rec = dict(record)
        rec["config"] = copy.deepcopy(record["config"])
        rec["config"]["object_name"] = name
        sensor = None
        if sensor_unit is not None:
            from twin.taxels import StreamingSensor

            sensor = StreamingSensor(name, *sensor_unit, None, with_drift=False,
                                     rate_hz=float(record["rate_hz"]))
        scores[name] = score(replay(rec, sensor=sensor, **replay_kw))
    return ObjectFit(named=named, scores=scores)
