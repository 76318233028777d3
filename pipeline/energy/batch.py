"""Drive cycles of many vehicles at once: the input checks of :mod:`pipeline.energy.cycle`
run over a whole chunk's arrays in a few numpy calls instead of ~25 calls per vehicle.

The result is the same as calling :func:`pipeline.energy.cycle.build_cycle` on every vehicle
(a test compares the two on clean and corrupt traces):

* the element-wise tests of checks 1-6 (finite values, time steps, speed bounds, speed
  changes, stored acceleration, position residuals) run on the concatenated arrays, checks 2
  and 4-6 through the same functions of :mod:`pipeline.energy.cycle` that ``validate_trace``
  uses on one vehicle's slice, so each element gets the same verdict; differences that straddle
  two vehicles are ignored;
* a vehicle with no flagged element passes every check, so ``validate_trace`` would return
  ``None`` for it: ``build_cycle(..., checked=True)`` goes straight to the control-volume
  clipping;
* a vehicle with a flagged element, or fewer than two samples, is handed to ``build_cycle``
  with every check on, which names its first defect exactly as before. The fast path is thus only
  ever used to *skip* work whose outcome is known, never to decide a status on its own.
"""

from __future__ import annotations

import numpy as np

from pipeline.energy.cycle import (CycleOutcome, CycleRules, accel_mismatch,
                                   accel_out_of_bounds, build_cycle, position_off, step_off_grid)

# The fields the checks read; per-vehicle rules (own control volumes) may differ only in others.
_CHECK_FIELDS = ("dt_s", "speed_max_mps", "accel_min_mps2", "accel_max_mps2")


def _flagged(t, x, v, a, starts: np.ndarray, stops: np.ndarray,
             rules: CycleRules) -> np.ndarray:
    """Per vehicle: whether any element of checks 1-6 is flagged in its slice."""
    n = len(t)
    dt = rules.dt_s
    # Check 1 and 3, per sample.
    bad_sample = ~np.isfinite(t) | ~np.isfinite(x) | ~np.isfinite(v)
    if a is not None:
        bad_sample |= ~np.isfinite(a)
    bad_sample |= (v < 0) | (v > rules.speed_max_mps)
    # Checks 2, 4, 5, 6 on differences k -> k+1 (index k of the diff arrays), with the very
    # element-wise tests the per-vehicle checks use.
    bad_diff = step_off_grid(np.diff(t), dt)
    dvdt = np.diff(v) / dt
    bad_diff |= accel_out_of_bounds(dvdt, rules)
    if a is not None:
        bad_diff |= accel_mismatch(a[1:], dvdt)
    bad_diff |= position_off(np.diff(x), v, dt)
    # Differences that cross from one vehicle to the next belong to neither.
    if n > 1:
        boundary = stops[:-1] - 1
        bad_diff[boundary[(boundary >= 0) & (boundary < n - 1)]] = False
    cum_s = np.concatenate([[0], np.cumsum(bad_sample, dtype=np.int64)])
    cum_d = np.concatenate([[0], np.cumsum(bad_diff, dtype=np.int64)])
    n_bad = cum_s[stops] - cum_s[starts]
    # The diffs inside a slice [s, e) are s .. e-2.
    d_hi = np.maximum(stops - 1, starts)
    n_bad += cum_d[d_hi] - cum_d[starts]
    return (n_bad > 0) | (stops - starts < 2)


def build_cycles(t: np.ndarray, x: np.ndarray, v: np.ndarray, a: np.ndarray | None,
                 starts: np.ndarray, stops: np.ndarray,
                 rules: list[CycleRules], build_one=build_cycle) -> list[CycleOutcome]:
    """``build_cycle(t[s:e], x[s:e], v[s:e], rules[i], a[s:e])`` for every vehicle ``i``.

    ``t, x, v, a`` hold the vehicles one after the other, each in time order; vehicle ``i``
    occupies ``[starts[i], stops[i])``. Every vehicle goes through ``build_one`` (the energy
    stage passes its own reference to ``build_cycle``), with ``checked=True`` when the chunk
    pass found nothing to flag in its trace. Never raises on bad data.
    """
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    a = None if a is None else np.asarray(a, dtype=np.float64)
    starts = np.asarray(starts, dtype=np.int64)
    stops = np.asarray(stops, dtype=np.int64)
    if not rules:
        return []
    base = rules[0]
    same = all(r is base or all(getattr(r, f) == getattr(base, f) for f in _CHECK_FIELDS)
               for r in rules)
    flagged = (_flagged(t, x, v, a, starts, stops, base) if same and len(t)
               else np.ones(len(rules), dtype=bool))
    out = []
    for i, (s, e) in enumerate(zip(starts.tolist(), stops.tolist())):
        out.append(build_one(t[s:e], x[s:e], v[s:e], rules[i], None if a is None else a[s:e],
                             checked=not flagged[i]))
    return out
