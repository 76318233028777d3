from pipeline.study import Trial, _next_speed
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
