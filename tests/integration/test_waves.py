"""Stop-and-go waves in real SUMO (libsumo).

The stream: the default human model (humans.model = "w99") forms, from nothing but traffic at
2000 veh/h, slow regions spanning 400 m that travel upstream at an empirical stop-and-go speed
(10-25 km/h, pipeline.traffic.metrics, the scenario table's wave rule); SUMO's own W99
(humans.model = "sumo-w99", the model before issue 18) forms none.

The platoon behind one braking leader tests the start-up rule: at own-speed share 1 (the model
before the calibration) the disturbance grows down the platoon to stop-and-go, and the
stopped drivers move off one start-up delay after their leader, so the line where they start
again moves upstream at an empirical speed. At the calibrated default (share 0.5) this single
disturbance grows only from 10.1 to 11-13 m/s over 40 drivers and stops nobody
(docs/calibration.md, "Result"): its waves need the stream's heterogeneity near capacity."""

import numpy as np
import pytest

from pipeline.workflow import load_workflow
from pipeline.traffic import scenario as scn
from pipeline.traffic.metrics import WAVE_UPSTREAM_KMH, wave_measures, wave_regions
from pipeline.traffic.commanded import HumanLoop
from pipeline.traffic.sim import run_scenario

pytestmark = pytest.mark.integration

# The scenario seed of the drivers' random draws (benchmarks/probes/seeds2.py varies it).
SEED = 1
N = 40
V0 = 22.0
HEADWAY_S = 1.3
LEAD_MIN_MPS = 12.0  # the leader's braking floor
# The w99 model before the calibration (own speed seen as late as the gap, 0.65-1.05 s), for
# the platoon's start-up test.
W99_SHARE_1 = ["humans.own_speed_delay_share=1.0", "humans.reaction_min_s=0.65",
               "humans.reaction_max_s=1.05"]


def _platoon(tmp_path, model: str, overrides: list[str] = ()
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time_s, position_m [steps x vehicles], speed_mps) of the platoon, leader first."""
    import libsumo as traci

    wf = load_workflow(None, [f"humans.model={model}", *overrides])
    h, veh = wf.humans, wf.vehicle
    length = 9000.0
    net = tmp_path / "road.net.xml"
    net.write_text(scn.network_xml(length, 30.0))
    spacing = veh.length_m + HEADWAY_S * V0
    ids = [f"v{i:02d}" for i in range(N)]
    action = f'actionStepLength="{h.action_step_s}"' if model == "sumo-w99" else ""
    types = "\n".join(
        f'<vType id="t{i}" carFollowModel="W99" length="{veh.length_m}" minGap="{h.cc0_m}" '
        f'cc1="1.2" cc2="{h.cc2_m}" cc3="{h.cc3_s}" cc4="{h.cc4_mps}" cc5="{h.cc5_mps}" '
        f'cc6="{h.cc6}" cc7="{h.cc7_mps2}" cc8="{h.cc8_mps2}" cc9="{h.cc9_mps2}" '
        f'decel="{veh.decel_mps2}" emergencyDecel="{veh.emergency_decel_mps2}" '
        f'speedFactor="1" speedDev="0" maxSpeed="30" {action}/>' for i in range(N))
    vehs = "\n".join(
        f'<vehicle id="{v}" type="t{i}" route="r" depart="0" departSpeed="{V0}" '
        f'departPos="{5000.0 - i * spacing:.2f}"/>' for i, v in enumerate(ids))
    rou = tmp_path / "p.rou.xml"
    rou.write_text(f'<routes>\n{types}\n<route id="r" edges="{scn.EDGE_ID}"/>\n{vehs}\n</routes>\n')
    traci.start(["sumo", "-n", str(net), "-r", str(rou), "--step-length", str(wf.road.step_s),
                 "--step-method.ballistic", "true", "--collision.action", "warn",
                 "--no-step-log", "true", "--no-warnings", "true", "--seed", "1"])
    demand = scn.Demand(ids, np.zeros(N), np.zeros(N, bool), np.full(N, 25.0),
                        np.full(N, 1.2))
    sc = scn.Scenario(2000.0, 0.0, SEED, "none", wf.cav.max_speed_mps)
    veh_api = traci.vehicle
    loop = HumanLoop(wf, sc, demand, veh_api, veh_api.setAcceleration) \
        if model == "w99" else None
    ts, xs, vs = [], [], []
    collisions = 0
    try:
        traci.simulationStep()
        veh_api.setSpeedMode(ids[0], 0)
        for step in range(1, 1200):
            t = step * wf.road.step_s
            traci.simulationStep()
            collisions += len(traci.simulation.getCollisions())
            x = np.array([veh_api.getLanePosition(v) for v in ids])
            v = np.array([veh_api.getSpeed(v) for v in ids])
            a = np.array([veh_api.getAcceleration(v) for v in ids])
            # the leader: brakes at 2 m/s^2 from V0 towards LEAD_MIN_MPS at t = 10 s until t = 20 s, recovers
            a_lead = -2.0 if 10.0 <= t and v[0] > LEAD_MIN_MPS and t < 20.0 else (
                1.0 if t > 19.0 and v[0] < V0 else 0.0)
            veh_api.setAcceleration(ids[0], a_lead, wf.road.step_s)
            if loop is not None:
                gap = np.r_[np.nan, x[:-1] - veh.length_m - x[1:]]
                lead = np.r_[-1, np.arange(N - 1)]
                loop.step(t, np.arange(1, N), np.arange(N), x, v, a, gap, lead)
            ts.append(t)
            xs.append(x)
            vs.append(v)
    finally:
        traci.close()
    assert collisions == 0
    return np.array(ts), np.array(xs), np.array(vs)


def _disturbance(ts, xs, vs):
    """Per vehicle: the speed drop below V0, and (time, position) of its first restart: the
    first moment after its first stop (below 2 m/s) that it is faster again (NaN if it never
    stopped). Later stops belong to later waves."""
    drop = V0 - vs.min(axis=0)
    n = vs.shape[1]
    t = np.full(n, np.nan)
    x = np.full(n, np.nan)
    for j in range(n):
        slow = np.flatnonzero(vs[:, j] < 2.0)
        if len(slow) == 0:
            continue
        after = np.flatnonzero(vs[slow[0]:, j] >= 2.0)
        if len(after):
            k = slow[0] + after[0]
            t[j], x[j] = ts[k], xs[k, j]
    return drop, t, x


@pytest.fixture(scope="module")
def w99_platoon(tmp_path_factory):
    return _platoon(tmp_path_factory.mktemp("w99"), "w99", W99_SHARE_1)


def _front_speed_kmh(ts, xs, vs) -> float:
    """Upstream speed of the line where the stopped vehicles start again (km/h, > 0 upstream)."""
    _, t_go, x_go = _disturbance(ts, xs, vs)
    ok = ~np.isnan(t_go)
    return -np.polyfit(t_go[ok], x_go[ok], 1)[0] * 3.6


def test_share_1_disturbance_grows_to_stop_and_go_travelling_upstream(w99_platoon):
    ts, xs, vs = w99_platoon
    drop, t_go, x_go = _disturbance(ts, xs, vs)
    # The leader slows by 10 m/s; the disturbance grows down the platoon until its last ten
    # vehicles come to a stop (stop-and-go), and the stops travel upstream.
    assert drop[0] == pytest.approx(10.0, abs=0.5)
    assert (drop[-10:] > 0.9 * V0).all(), drop
    assert _front_speed_kmh(ts, xs, vs) > 0.0


def test_share_1_jam_front_travels_at_an_empirical_speed(w99_platoon):
    # The stopped drivers move off one start-up delay after their leader departed
    # (slow-to-start, docs/calibration.md "The jam's shape"), so the line where they start
    # again moves upstream at a measured stop-and-go speed. With the first version's rule
    # (humans.start_rule = "speed") drivers restarted on their own, by W99's close-up, one
    # delay after their own stop, and the line moved at 40 km/h.
    lo, hi = WAVE_UPSTREAM_KMH
    assert lo <= _front_speed_kmh(*w99_platoon) <= hi


def test_sumo_w99_disturbance_does_not_grow_to_stop_and_go(tmp_path):
    ts, xs, vs = _platoon(tmp_path, "sumo-w99")
    drop, _, _ = _disturbance(ts, xs, vs)
    assert not (drop[-10:] > 0.9 * V0).any(), drop


# The stream: the single-lane study road at 2000 veh/h, all-human, seed 1, 20 min measured. In
# the 1 h calibration runs of seeds 1-6 the default model's first wave starts 360-1110 s into
# the window (docs/calibration.md, "Result"), so the test does not hang on one seed's luck.
STREAM_S = 1200


def _stream(model: str):
    """(trajectory, x_in_m, x_out_m, t0_s, t1_s) of the stream's measured window."""
    wf = load_workflow(None, [f"humans.model={model}", f"study.duration_s={STREAM_S}"])
    run = run_scenario(wf, scn.Scenario(2000.0, 0.0, 1, "none", wf.cav.max_speed_mps))
    assert run.collisions == 0
    x_in, x_out = wf.road.boundary_m, wf.road.length_m - wf.road.boundary_m
    return (run.trajectory.to_pandas(), x_in, x_out, run.warmup_end_s,
            run.warmup_end_s + STREAM_S)


def test_default_model_stream_forms_waves_travelling_upstream():
    wf = load_workflow(None, [])
    assert wf.humans.model == "w99"  # the default, as a user gets it
    # the scenario table's rule: slow regions spanning 400 m, upstream at 10-25 km/h
    waves = wave_regions(*_stream("w99"))
    assert waves
    # a stop-and-go wave lives for minutes and sweeps the road upstream, not one slow cell
    assert max(r.duration_s for r in waves) >= 120.0


def test_sumo_w99_stream_forms_no_slow_region():
    assert wave_measures(*_stream("sumo-w99"))["congested_regions_400m"] == 0
