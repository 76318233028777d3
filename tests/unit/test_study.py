from pipeline.study import _insensitive, _next_speed, _search_done
from pipeline.traffic.stage import Trial
from pipeline.traffic.scenario import Scenario


def test_first_step_scales_speed_by_travel_time_change():
    # 5 % slower than the reference -> ask for 5 % more speed
    assert abs(_next_speed([(20.0, 0.05)], 10, 40) - 21.0) < 1e-9


def test_secant_then_bisection_converge_on_a_monotone_response():
    def change(v):  # travel time ~ L / v, reference reached at v = 23
        return 23.0 / v - 1.0

    h = [(24.59, change(24.59))]
    for _ in range(6):
        v = _next_speed(h, 10, 40)
        h.append((v, change(v)))
    assert abs(h[-1][1]) < 1e-3


def test_a_non_monotone_response_is_searched_in_the_tightest_bracket():
    # Measured (1 h, 2000 veh/h, 10 % ACC, seed 2): faster CAVs made the fleet slower at 24.59
    # than at 20.36 m/s. The bracket is 17.84-20.36 (the nearest speeds on either side), so the
    # next trial is regula falsi inside it, not 20.36 again (which stopped the search).
    h = [(24.587, -0.052), (20.36, -0.110), (17.841, 0.031)]
    expected = 17.841 + 0.031 * (20.36 - 17.841) / (0.031 + 0.110)
    assert abs(_next_speed(h, 15, 33) - expected) < 1e-9


def test_a_flat_last_pair_inside_a_bracket_does_not_end_the_search():
    # Measured (1 h, 2000 veh/h, 10 % MPC, seed 1, in trial order): the last two trials are flat
    # (-3.4 / -3.8 %), which alone reads as "insensitive", but 18.93 m/s was too slow: the
    # response is a step inside 18.93-20.41 m/s, and the next trial is inside it.
    h = [(24.587, -0.0339), (18.928, 0.0356), (21.826, -0.0341), (20.409, -0.0382)]
    knee = 18.9282
    assert _insensitive(h, knee)  # what ended the search before
    assert not _search_done(h, 0.02, knee)
    assert 18.928 < _next_speed(h, 15, 33, knee) < 20.409
    # unbracketed, the same flat pair does end it; within tolerance always
    assert _search_done(h[2:], 0.02, knee) and _search_done([(20.0, 0.01)], 0.02, knee)


def test_speed_is_clipped_to_bounds():
    assert _next_speed([(30.0, 0.9)], 10, 33) == 33


def test_trial_id_carries_speed_grid_id_does_not():
    sc = Scenario(2000.0, 0.3, 1, "mpc", 24.5872)
    tr = Trial(2000.0, 0.3, 1, "mpc", 23.1)
    assert sc.scenario_id == "f2000_p030_s1_mpc"
    assert tr.scenario_id == "f2000_p030_s1_mpc_v23.100"


def test_noisy_secant_step_is_limited():
    # two nearly equal changes would send the secant far away; the step stays near 2 x 2 %
    nxt = _next_speed([(24.6, -0.020), (23.7, -0.019)], 10, 40)
    assert 23.7 * 0.96 - 1e-9 <= nxt < 23.7


def test_search_recognises_a_travel_time_that_ignores_the_cav_speed():
    from pipeline.study import _insensitive

    # measured at 30 % CAVs, 2000 veh/h, 1 h: +5.20 % at 24.59 m/s, +5.24 % at 25.87 m/s
    assert _insensitive([(24.587, 0.0520), (25.865, 0.0524)])
    # a response close to 1/v scaling is sensitive
    assert not _insensitive([(24.587, 0.05), (25.865, 0.0)])
    assert not _insensitive([(24.587, 0.05)])
    # the same response slowing down
    assert not _insensitive([(25.865, 0.0), (24.587, 0.05)])
    # measured, 1 h, 2000 veh/h, 40 % MPC: faster CAVs, a *slower* fleet (noise around a
    # travel time the CAVs' speed does not set); a large change, but the wrong way
    assert _insensitive([(26.20, 0.023), (27.07, 0.046)])
    assert _insensitive([(27.07, 0.046), (26.20, 0.023)])


def test_too_fast_above_the_knee_jumps_to_the_knee():
    # 1250 veh/h, 80 % MPC, 600 s (measured): -8.4 % at the default 24.59 m/s; the reference's
    # space-mean speed is 20.85 m/s. Without the knee the next trial was 24.59 * 0.916 = 22.52.
    assert _next_speed([(24.587, -0.084)], 10, 40, knee_mps=20.85) == 20.85
    # the knee is a bound too
    assert _next_speed([(24.587, -0.084)], 21.0, 40, knee_mps=20.85) == 21.0
    # too slow: no knee (it is below), the usual 1/v step upwards
    assert abs(_next_speed([(24.0, 0.02)], 10, 40, knee_mps=20.85) - 24.48) < 1e-9
    # knee already tried and still too fast: the usual step on from there
    assert abs(_next_speed([(24.587, -0.08), (20.85, -0.03)], 10, 40, knee_mps=20.85)
               - 20.85 * 0.94) < 1e-9


def test_first_trial_from_half_penetration_is_the_knee():
    from pipeline.config import NormalisationConfig
    from pipeline.study import _first_speed

    n = NormalisationConfig()
    assert _first_speed(Scenario(2000.0, 1.0, 1, "mpc", 24.5872), 20.44, n) == 20.44
    assert _first_speed(Scenario(2000.0, 0.5, 1, "mpc", 24.5872), 20.44, n) == 20.44
    assert _first_speed(Scenario(2000.0, 0.4, 1, "mpc", 24.5872), 20.44, n) == 24.5872
    assert _first_speed(Scenario(2000.0, 1.0, 1, "mpc", 24.5872), 3.0, n) == n.speed_min_mps


def test_first_trial_is_the_knee_at_every_share_when_the_reference_waves():
    from pipeline.config import NormalisationConfig
    from pipeline.study import _first_speed

    n = NormalisationConfig()
    sc = Scenario(2000.0, 0.1, 1, "mpc", 24.5872)
    assert _first_speed(sc, 18.93, n, reference_waves=3) == 18.93
    assert _first_speed(sc, 18.93, n, reference_waves=0) == 24.5872
    assert _first_speed(sc, 18.93, n, reference_waves=float("nan")) == 24.5872


def test_a_pair_across_the_knee_is_not_called_insensitive():
    from pipeline.study import _insensitive

    # -5.0 % at 24.59 then -3.0 % at the knee 20.85: a weak response across the flat part is
    # not evidence that the CAV speed does not govern the travel time below the knee
    pair = [(24.587, -0.05), (20.85, -0.03)]
    assert _insensitive(pair)  # without a knee the 1/v rule calls it insensitive
    assert not _insensitive(pair, knee_mps=20.85 + 1e-4)


def test_traffic_batches_start_with_the_costliest_scenarios():
    from pipeline.traffic.cost import expected_cost

    grid = [Scenario(500.0, 0.0, 1, "none", 24.6), Scenario(2000.0, 0.7, 1, "mpc", 24.6),
            Scenario(2000.0, 0.7, 1, "acc", 24.6), Scenario(1000.0, 0.7, 1, "mpc", 24.6),
            Scenario(2000.0, 1.0, 1, "mpc", 24.6)]
    order = [sc.scenario_id for sc in sorted(grid, key=expected_cost, reverse=True)]
    # measured CPU per paper scenario at 2000 veh/h (pipeline/traffic/cost.py): MPC 70 % 93 s,
    # MPC 100 % 46 s, ACC ~19 s; half the flow, half the vehicles
    assert order == ["f2000_p070_s1_mpc", "f1000_p070_s1_mpc", "f2000_p100_s1_mpc",
                     "f2000_p070_s1_acc", "f0500_p000_s1_human"]


def test_an_accepted_copy_with_its_fingerprint_is_kept_and_a_stale_one_rewritten(tmp_path):
    """Issue 23.5: the accepted trial's trajectory file is stored once (a hard link, its
    fingerprint that of the grid point), kept on a rerun, replaced when stale."""
    from dataclasses import asdict

    from pipeline.ledger import ManifestBatch

    import pyarrow as pa

    from pipeline import catalog, store
    from pipeline.workflow import load_workflow
    from pipeline.study import _copy_accepted
    from pipeline.traffic import stage

    wf = load_workflow(None, [])
    trial = Trial(2000.0, 0.7, 1, "mpc", 21.5)
    grid_id = "f2000_p070_s1_mpc"
    search, out = tmp_path / "normalisation", tmp_path
    fp = stage.fingerprint(wf, trial)
    store.write_partition(search, "trajectories", trial.scenario_id,
                          pa.table({"time_s": [0.0, 0.1], "speed_mps": [20.0, 20.1]}), fp)
    store.write_table_atomic(pa.table({"scenario_id": [trial.scenario_id], "x": [1.0]}),
                             catalog.scenario_rows.path(search, trial.scenario_id), fp)
    def accept():
        with ManifestBatch(out) as batch:
            _copy_accepted(wf, search, out, trial, grid_id, batch)

    accept()
    dst = store.partition_path(out, "trajectories", grid_id)
    src = store.partition_path(search, "trajectories", trial.scenario_id)
    assert dst.stat().st_ino == src.stat().st_ino and src.stat().st_nlink == 2  # stored once
    assert store.read_fingerprint(dst) == stage.fingerprint(wf, Scenario(**asdict(trial)))
    row = catalog.scenario_rows.path(out, grid_id)
    assert store.read_table(row).column("scenario_id").to_pylist() == [grid_id]
    first = (dst.stat().st_ino, dst.stat().st_mtime_ns, row.stat().st_ino)
    accept()  # a study rerun: same trial, same code
    assert (dst.stat().st_ino, dst.stat().st_mtime_ns, row.stat().st_ino) == first
    # a copy made under other settings (another fingerprint) is replaced
    other = stage.fingerprint(load_workflow(None, ["road.boundary_m=400"]), trial)
    store.write_partition(out, "trajectories", grid_id, pa.table({"time_s": [9.0]}), other)
    accept()
    assert store.read_fingerprint(dst) == stage.fingerprint(wf, Scenario(**asdict(trial)))
    assert store.read_table(dst).column("time_s").to_pylist() == [0.0, 0.1]
    assert store.read_json(out / "manifest.json")["partitions"]
