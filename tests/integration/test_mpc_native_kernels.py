"""The compiled fleet's speed-ups of OSQP's kernels change no bit (issue 13, mixed traffic).

* The straight-line KKT solves (``native/kkt_codegen.py``) and the fused z/y update
  (``build.py``, ``_FUSE_FILE``) against OSQP's own code, in the same library: a replay of a
  real 50 % run gives identical commands, statuses and iterations.
* The replaced infinity norms (``build.py``, ``_NORM_FILE``) against OSQP's originals, kept in
  the library as ``*_osqp``, and against a maximum computed here with numpy, on vectors with
  NaN, -0.0, infinities and every length 0..40 (the AVX loop's tails).
"""

from __future__ import annotations

import ctypes
import sys

import numpy as np

from pipeline.control.mpc.native import NativeFleet
from pipeline.control.mpc.replay import replay, replay_alternating


def test_straight_line_kkt_solves_and_fused_update_are_bit_identical_to_osqps(recording):
    settings, rec = recording
    fast = NativeFleet(settings)
    assert fast.fast_kkt_solvers() == 4  # every generated pattern matched the compiled-in one
    try:
        out_fast = replay(fast, rec)
        assert fast.use_fast_kernels(False) == 0
        out_osqp = replay(NativeFleet(settings), rec)
    finally:
        assert fast.use_fast_kernels(True) == 4
    assert rec.n_vehicle_steps >= 10_000 and out_fast["iterations"].sum() > 100_000
    for key in ("accel_mps2", "status", "mode", "iterations", "slack_active"):
        np.testing.assert_array_equal(out_fast[key], out_osqp[key], err_msg=key)


def test_alternating_replay_gives_each_fleet_what_a_replay_of_its_own_gives(recording):
    """The A/B benchmarks interleave fleets event by event; fleets are independent, so each
    one's outputs must be those of a replay through it alone."""
    settings, rec = recording
    alone = replay(NativeFleet(settings), rec)
    cpu, outs = replay_alternating({"a": NativeFleet(settings), "b": NativeFleet(settings)}, rec)
    assert cpu["a"] > 0 and cpu["b"] > 0
    for name in ("a", "b"):
        for key in ("accel_mps2", "status", "mode", "iterations", "slack_active"):
            np.testing.assert_array_equal(outs[name][key], alone[key], err_msg=f"{name} {key}")


class _Vec(ctypes.Structure):  # OSQPVectorf_ (algebra_impl.h): values, length (OSQPInt = int)
    _fields_ = [("values", ctypes.POINTER(ctypes.c_double)), ("length", ctypes.c_int)]


def _vec(a: np.ndarray) -> _Vec:
    return _Vec(a.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), len(a))


def test_norm_patch_applies_to_the_pinned_osqp():
    import pipeline.control.mpc.native  # noqa: F401 - the package shadows its build module
    build = sys.modules["pipeline.control.mpc.native.build"]
    text = build._osqp_c_sources()[build._NORM_FILE]
    assert text.endswith(build._NORM_BODY)
    for old, new in build._NORM_RENAME:  # the original renamed; the signature left is ours
        assert text.count(new) == 1 and text.count(old) == 1
        assert text.index(old) > len(text) - len(build._NORM_BODY)


def test_replaced_norms_equal_osqps_and_the_maximum(recording):
    settings, _ = recording
    lib = ctypes.CDLL(str(NativeFleet(settings).library))
    fns = {}
    for name in ("norm_inf", "scaled_norm_inf", "norm_inf_osqp", "scaled_norm_inf_osqp"):
        f = getattr(lib, f"OSQPVectorf_{name}")
        f.restype = ctypes.c_double
        f.argtypes = [ctypes.POINTER(_Vec)] * (2 if name.startswith("scaled") else 1)
        fns[name] = f
    rng = np.random.default_rng(3)
    specials = np.array([np.nan, -0.0, 0.0, np.inf, -np.inf, -1e300, 5e-324])
    checked = 0
    for length in range(41):
        for trial in range(25):
            v = rng.normal(scale=10.0 ** rng.integers(-3, 4), size=length)
            if length and trial % 2:
                pick = rng.random(length) < 0.3
                v[pick] = rng.choice(specials, pick.sum())
            if trial == 3:
                v[:] = -0.0
            s = np.abs(rng.normal(size=length)) + 0.1
            a, b = np.ascontiguousarray(v), np.ascontiguousarray(s)
            # The norm OSQP means: the largest |x_i| that exceeds 0 (NaNs never do), else 0.
            for name, x in (("norm_inf", np.abs(a)), ("scaled_norm_inf", np.abs(b * a))):
                x = x[~np.isnan(x)]
                expected = float(x.max()) if len(x) and x.max() > 0 else 0.0
                args = ((_vec(b), _vec(a)) if name.startswith("scaled") else (_vec(a),))
                got, orig = fns[name](*args), fns[f"{name}_osqp"](*args)
                assert np.float64(got).tobytes() == np.float64(orig).tobytes(), (name, v)
                assert got == expected, (name, v)
                checked += 1
    assert checked == 41 * 25 * 2


def test_fused_update_patch_applies_to_the_pinned_osqp():
    import pipeline.control.mpc.native  # noqa: F401 - the package shadows its build module
    build = sys.modules["pipeline.control.mpc.native.build"]
    text = build._osqp_c_sources()[build._FUSE_FILE]
    solve = text[text.index(b"OSQPInt osqp_solve(OSQPSolver *solver) {"):]
    assert solve.count(b"pipeline_update_zy(solver);") == 1
    assert b"update_z(solver)" not in solve and b"update_y(solver)" not in solve
