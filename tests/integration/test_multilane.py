"""Multi-lane scenarios from SUMO files the tests write themselves, in real SUMO (libsumo)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline import store
from pipeline.control.mpc.settings import mpc_settings
from pipeline.workflow import load_workflow
from pipeline.traffic import scenario as scn
from pipeline.traffic.sim import run_scenario
from tests.integration.netfiles import fork_net, on_ramp_net, routes, two_lane_net

pytestmark = pytest.mark.integration
ROOT = Path(__file__).resolve().parents[2]


def _workflow(tmp_path: Path, route_body: str, extra: str = "", study: str = "") -> Path:
    net = two_lane_net(tmp_path / "t.net.xml")
    rou = routes(tmp_path / "t.rou.xml", route_body)
    wf = tmp_path / "t.toml"
    wf.write_text(f"""[study]
name = "t"
out = "{tmp_path / 'out'}"
{study or "duration_s = 20"}
[road]
network = "{net}"
routes = ["{rou}"]
boundary_m = 50
{extra}
[energy]
min_duration_s = 10  # edge a (400 m) takes about 16 s
""")
    return wf


def _fork_workflow(tmp_path: Path, net: Path, rou: Path, penetration: float, flow_vph: int,
                   duration_s: int):
    """A workflow on a test-written fork network and route file (tests below)."""
    path = tmp_path / "f.toml"
    path.write_text(f"""[study]
name = "f"
out = "{tmp_path / 'out'}"
penetrations = [{penetration}]
flows_vph = [{flow_vph}]
duration_s = {duration_s}
[road]
network = "{net}"
routes = ["{rou}"]
boundary_m = 50
""")
    return load_workflow(path)


CUT_IN = """    <route id="ab" edges="a b"/>
    <vehicle id="follower" route="ab" depart="0" departLane="0" departPos="30" departSpeed="22"/>
    <vehicle id="merger" route="ab" depart="0" departLane="1" departPos="50" departSpeed="22"/>"""


def test_cut_in_cav_brakes_within_limits_and_does_not_collide(tmp_path):
    # Lane 1 of edge a ends: the human on it must merge into lane 0, 20 m (front to front)
    # ahead of the CAV, far inside the CAV's planned gap (T_H v + d_r = 1.4 * 22 + 2 = 33 m).
    path = _workflow(tmp_path, CUT_IN, study="penetrations = [0.5]\nduration_s = 20")
    wf = load_workflow(path)
    # A seed whose CAV lottery makes the follower the CAV and the merger a human (the lottery
    # is drawn once per vehicle, in file order).
    seed = next(s for s in range(1, 200)
                if list(scn.make_demand(wf, scn.Scenario(wf.study.flows_vph[0], 0.5, s, "mpc",
                                                         wf.cav.max_speed_mps)).is_cav)
                == [True, False])
    sc = scn.Scenario(wf.study.flows_vph[0], 0.5, seed, "mpc", wf.cav.max_speed_mps)
    run = run_scenario(wf, sc)
    traj = run.trajectory.to_pandas()
    cav = traj[traj["driver"] == "cav"].sort_values("time_s")
    human = traj[traj["driver"] == "human"].sort_values("time_s")
    cav_id, human_id = cav["vehicle_id"].iloc[0], human["vehicle_id"].iloc[0]
    # The cut-in happened: the human changed to lane 0 on edge a and became the CAV's leader
    # at a gap shorter than the CAV's planned one.
    assert ((human["edge_id"] == "a") & (human["lane_index"] == 0)).any()
    led = cav[cav["leader_id"] == human_id]
    assert len(led)
    first = led.iloc[0]
    params = mpc_settings(wf).anticipative
    planned_m = params.time_headway_s * first["speed_mps"] + params.distance_ref_m
    assert first["gap_m"] < planned_m - 10.0
    # No collision, the CAV never closer than its leader's rear, its braking within u_min.
    assert run.collisions == 0
    assert (led["gap_m"] > 0.5).all()
    settings = mpc_settings(wf)
    assert cav["accel_mps2"].min() >= settings.accel_min_mps2 - 1e-3
    # The gap is reopened by firm, not emergency, braking (the human cut in at about the
    # CAV's speed, so nothing physically demands more): the chance constraint is relaxed.
    assert cav["accel_mps2"].min() >= -settings.cut_in_decel_mps2 - 0.5
    assert not cav["qp_status"].str.startswith("fallback").any()
    assert not (cav["qp_status"] == "safety_override").any()
    # Positions are distances along the route: continuous through the lane change and the
    # junction (the energy stage integrates them).
    for g in (cav, human):
        assert (np.diff(g["position_m"].to_numpy()) >= -1e-9).all()
        assert g["position_m"].max() > 400.0
    assert cav_id != human_id


def _cli(args, cwd=ROOT, timeout=900):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def test_pipeline_runs_on_a_network_written_by_the_test(tmp_path):
    body = """    <flow id="f" from="a" to="b" begin="0" end="400" period="exp(0.5)"/>
    <vehicle id="v" depart="1" departLane="1"><route edges="a b"/></vehicle>"""
    path = _workflow(tmp_path, body, extra='measure_edges = ["a"]',
                     study="penetrations = [0.0, 1.0]\nflows_vph = [1500]\nduration_s = 60")
    out = tmp_path / "out"
    proc = _cli(["run", "study", "-w", str(path), "--out", str(out), "--workers", "2", "-q"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    scen = pd.read_parquet(out / "scenarios.parquet").set_index("penetration")
    assert set(scen.index) == {0.0, 1.0}
    assert (scen["collisions"] == 0).all() and (scen["teleports"] == 0).all()
    # The files hold 0.5 veh/s + 1 vehicle over 400 s = 1809 veh/h; 1500 veh/h thins them.
    assert scen["supported_flow_vph"].between(800, 2200).all()
    assert scen["mean_travel_time_s"].notna().all()
    # Edge a (400 m) at no more than the 25 m/s limit (x 1.09 for the fastest humans).
    assert (scen["mean_travel_time_s"] > 400 / (25 * 1.1)).all()
    traj = store.read_dataset(out, "trajectories", columns=["scenario_id", "vehicle_id",
                                                            "edge_id", "lane_index", "driver"])
    assert set(traj["edge_id"]) >= {"a", "b"} and set(traj["lane_index"]) == {0, 1}
    energy = store.read_dataset(out, "energy")
    vehicles = traj.drop_duplicates(["scenario_id", "vehicle_id"])
    assert len(energy) == 3 * len(vehicles)  # every vehicle, lane changers included
    assert (out / "report" / "index.md").exists()


BAD = [
    # (what, route body, [road] extra, expected words in the one-line message)
    ("missing network", None, "", ["nope.net.xml", "not found"]),
    ("edge not in net", '<vehicle id="v" depart="0"><route edges="a x"/></vehicle>', "",
     ["t.rou.xml", "<vehicle id='v'>", "edge 'x'"]),
    ("route not connected", '<vehicle id="v" depart="0"><route edges="b a"/></vehicle>', "",
     ["t.rou.xml", "<vehicle id='v'>", "no connection from edge 'b' to edge 'a'"]),
    ("no path for trip", '<trip id="t" depart="0" from="b" to="a"/>', "",
     ["t.rou.xml", "<trip id='t'>", "no path"]),
    ("bad measure edge", '<vehicle id="v" depart="0"><route edges="a b"/></vehicle>',
     'measure_edges = ["zz"]', ["road.measure_edges", "'zz'", "t.net.xml"]),
    ("unsupported element", '<person id="p" depart="0"/>', "", ["<person id='p'>", "not supported"]),
    ("bad xml", "<vehicle id='v' depart='0'>", "", ["t.rou.xml", "not valid XML"]),
]


@pytest.mark.parametrize("what,body,extra,words", BAD, ids=[b[0] for b in BAD])
def test_bad_road_files_exit_2_with_one_line(tmp_path, what, body, extra, words):
    path = _workflow(tmp_path, body or '<vehicle id="v" depart="0"><route edges="a b"/></vehicle>',
                     extra=extra)
    if body is None:
        text = path.read_text().replace(str(tmp_path / "t.net.xml"), str(tmp_path / "nope.net.xml"))
        path.write_text(text)
    proc = _cli(["run", "traffic", "-w", str(path), "--out", str(tmp_path / "o")], timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    for w in words:
        assert w in lines[0], lines[0]
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").rglob("*.parquet"))


LANE_END = """    <vehicle id="lead" depart="0" departLane="1" departPos="85" departSpeed="20"><route edges="a c"/></vehicle>
    <vehicle id="follow" depart="0" departLane="1" departPos="55" departSpeed="20"><route edges="a b"/></vehicle>
    <vehicle id="block" depart="0" departLane="0" departPos="55" departSpeed="20"><route edges="a b"/></vehicle>"""


def test_leader_ahead_does_not_hide_the_lane_end(tmp_path):
    # Three CAVs at the same desired speed. The follower's lane (lane 1 of edge a) does not go
    # where it is going (edge b): it must change to lane 0, where a CAV drives alongside it, so
    # it stays blocked until it falls back. Its leader drives on to edge c and leaves the lane
    # without a lane change. Before the fix the leader hid the lane end until it had left:
    # the follower then braked at u_min (-7 m/s^2) ~30 m before the end (on freeway3 SUMO
    # halted such CAVs at the lane end: one-step speed drops of -30..-190 m/s^2).
    net = fork_net(tmp_path / "f.net.xml")
    rou = routes(tmp_path / "f.rou.xml", LANE_END)
    # flow: the file's 3 vehicles over 1 s, so scale 1 keeps each once
    wf = _fork_workflow(tmp_path, net, rou, 1.0, 10800, 20)
    run = run_scenario(wf, scn.Scenario(10800.0, 1.0, 1, "mpc", wf.cav.max_speed_mps))
    traj = run.trajectory.to_pandas().sort_values(["vehicle_id", "time_s"])
    # Vehicles are renamed in departure order (ties by route): a-b (follow), a-b (block), a-c.
    routes_of = {v: tuple(g["edge_id"].unique()) for v, g in traj.groupby("vehicle_id")}
    assert sorted(routes_of.values()) == [("a", "b"), ("a", "b"), ("a", "c")]
    lanes_a = {v: set(g.loc[g["edge_id"] == "a", "lane_index"]) for v, g in traj.groupby("vehicle_id")}
    follow = next(v for v, r in routes_of.items() if r == ("a", "b") and lanes_a[v] == {0, 1})
    lead = next(v for v, r in routes_of.items() if r == ("a", "c"))
    f = traj[traj["vehicle_id"] == follow]
    # The situation happened: the leader led the follower on lane 1 within the follower's
    # lane-end braking distance (v^2 / (2 * 3 m/s^2) + 20 m, about 110 m at 23 m/s).
    on1 = f[(f["edge_id"] == "a") & (f["lane_index"] == 1)]
    near = on1[on1["position_m"] > 400.0 - (on1["speed_mps"] ** 2 / 6.0 + 20.0)]
    assert (near["leader_id"] == lead).any()
    # It changed lane in time, braking no harder than firm, comfortable braking (3 m/s^2, with
    # 1 m/s^2 for the MPC's rounding of it), and nothing stopped it at the lane end.
    dv = np.diff(f["speed_mps"].to_numpy()) / wf.road.step_s
    assert dv.min() >= -4.0, dv.min()
    assert (f["edge_id"] == "b").any()
    assert not f["sumo_intervened"].any()
    assert run.collisions == 0 and run.sumo_interventions == 0


def test_freeway3_humans_do_not_rear_end_in_the_merge_queue():
    # All-human freeway3 at its top flow, a window where, with SUMO's W99 and the single-lane
    # study's 0.8 s decision interval, a driver rear-ended its leader in the merge queue (seed
    # 5: main_1 lane 1 at t = 333.5 s, 2.0 m/s into 0.2 m/s). The compiled human model (issue
    # 18, humans.model = w99, the default) drives here untuned, with SUMO's lane changes and its
    # own longitudinal control.
    wf = load_workflow(ROOT / "workflows" / "freeway3.toml", ["study.duration_s=200"])
    assert wf.humans.model == "w99"
    run = run_scenario(wf, scn.Scenario(max(wf.study.flows_vph), 0.0, 5, "none",
                                        wf.cav.max_speed_mps))
    traj = run.trajectory.to_pandas()
    # The merge queue was there: ramp vehicles merged into main_1 lane 1 at walking pace.
    merge = traj[(traj["edge_id"] == "main_1") & (traj["lane_index"] == 1)]
    assert (merge["speed_mps"] < 2.0).any()
    assert run.end_s > 333.5
    assert run.collisions == 0
    assert run.teleports == 0


def test_humans_merge_from_an_on_ramp_without_collisions(tmp_path):
    # A two-lane road with an on-ramp written as a user would (test-written network, flows in
    # the route file, every workflow key at its default): issue 18's compiled human model (the
    # default), untuned for merges, over a short all-human window at 3600 veh/h
    # (2900 on the mainline, 700 from the ramp) that queues at the merge.
    net = on_ramp_net(tmp_path / "r.net.xml")
    rou = routes(tmp_path / "r.rou.xml", """\
    <flow id="main" begin="0" end="600" period="exp(0.8)" departLane="best"><route edges="in merge out"/></flow>
    <flow id="ramp" begin="0" end="600" period="exp(0.2)"><route edges="ramp merge out"/></flow>""")
    w = tmp_path / "r.toml"
    w.write_text(f"""[study]
name = "ramp"
out = "{tmp_path / 'out'}"
flows_vph = [3600]
duration_s = 120
[road]
network = "{net}"
routes = ["{rou}"]
""")
    wf = load_workflow(w, [])
    assert wf.humans.model == "w99"
    run = run_scenario(wf, scn.Scenario(3600.0, 0.0, 1, "none", wf.cav.max_speed_mps))
    traj = run.trajectory.to_pandas()
    ramp = traj[traj["vehicle_id"].isin(traj.loc[traj["edge_id"] == "ramp", "vehicle_id"])]
    merged = ramp[(ramp["edge_id"] == "out")]["vehicle_id"].nunique()
    assert merged >= 10  # ramp vehicles did change lanes into the mainline
    assert (traj.loc[traj["edge_id"] == "merge", "speed_mps"] < 10.0).any()  # a merge queue
    assert run.collisions == 0 and run.teleports == 0
    assert run.human_interventions == 0  # SUMO applied every human command exactly


def _stream_with_exit_cav() -> str:
    # Eight CAVs for edge b on lane 0 of edge a (the lane that leads to b), 35 m apart (front to
    # front, about the MPC's planned gap 1.4 s * 22 m/s + 2 m behind 5 m vehicles), and one CAV
    # for b alongside them on lane 1 (which leads to c), all at 22 m/s.
    stream = "\n".join(
        f'    <vehicle id="s{k}" depart="0" departLane="0" departPos="{10 + 35 * k}" '
        f'departSpeed="22"><route edges="a b"/></vehicle>' for k in range(8))
    return stream + ('\n    <vehicle id="exit" depart="0" departLane="1" departPos="150" '
                     'departSpeed="22"><route edges="a b"/></vehicle>')


def test_blocked_exit_cav_gets_a_gap_instead_of_stopping_at_the_lane_end(tmp_path):
    # Issue 12: CAVs under MPC speed control never get SUMO's lane-change speed adjustments,
    # so a CAV whose strategic change is blocked by CAVs at its own speed drove on to the end
    # of its lane and stood there until the stream had passed (on freeway3 at 100 % CAVs the
    # exit-bound ones queued at the diverge). Now the blocking CAV follower opens the gap and
    # the changer drops behind the blocking leader (netsim: COOPERATE_M), as LC2013's drivers
    # do by speed.
    net = fork_net(tmp_path / "f.net.xml", a_m=500.0)
    rou = routes(tmp_path / "f.rou.xml", _stream_with_exit_cav())
    # flow: the file's 9 vehicles over 1 s, so scale 1 keeps each once
    wf = _fork_workflow(tmp_path, net, rou, 1.0, 32400, 40)
    run = run_scenario(wf, scn.Scenario(32400.0, 1.0, 1, "mpc", wf.cav.max_speed_mps))
    traj = run.trajectory.to_pandas().sort_values(["vehicle_id", "time_s"])
    assert traj["vehicle_id"].nunique() == 9
    lanes_a = {v: set(g.loc[g["edge_id"] == "a", "lane_index"]) for v, g in traj.groupby("vehicle_id")}
    changers = [v for v, s in lanes_a.items() if 1 in s]
    assert len(changers) == 1  # only the exit CAV was ever on lane 1
    ego = traj[traj["vehicle_id"] == changers[0]]
    on_a = ego[ego["edge_id"] == "a"]
    # It reached b (every vehicle did) without standing at the lane end: its lowest speed on
    # a stays above 10 m/s (on the old code it stopped: 0 m/s at the end of lane 1, and changed
    # lane only after the stream had passed), it left lane 1 before the end of a (500 m), and
    # nobody was stopped by SUMO or collided.
    assert set(traj.groupby("vehicle_id")["edge_id"].agg(set).map(lambda s: "b" in s)) == {True}
    assert on_a["speed_mps"].min() > 10.0, on_a["speed_mps"].min()
    last_on_1 = on_a[on_a["lane_index"] == 1]["position_m"].max()
    assert last_on_1 < 500.0 - 20.0, last_on_1
    assert run.collisions == 0 and run.sumo_interventions == 0 and run.teleports == 0


SLOW_AHEAD = """    <vehicle id="ego" depart="0" departLane="0" departPos="100" departSpeed="20"><route edges="a b"/></vehicle>
    <vehicle id="slow" depart="0" departLane="0" departPos="160" departSpeed="20"><route edges="a b"/></vehicle>"""


def test_exit_bound_cav_does_not_overtake_into_a_lane_that_leaves_its_route(tmp_path):
    # Issue 12: on freeway3 an exit-bound CAV moved left for speed gain into a lane that does
    # not lead to the off-ramp, could not get back and stood at the lane end. Within
    # EXIT_CALM_M (3000 m) of where the lane to its left leaves its route, a CAV makes no
    # speed-gain changes (lane-change mode bits 4-5 off). Here a CAV for b (only lane 0 of a
    # leads there; lane 1 leads to c) is behind a slow human on lane 0 with lane 1 free, 2.7 km
    # before the fork (on the old code it overtook on lane 1 at about 700 m and came back).
    net = fork_net(tmp_path / "f.net.xml", a_m=2800.0)
    rou = routes(tmp_path / "f.rou.xml", SLOW_AHEAD)
    # flow: the file's 2 vehicles over 1 s (scale 1); 150 s: 2.8 km at 21 m/s takes 133 s
    wf = _fork_workflow(tmp_path, net, rou, 0.5, 7200, 150)
    # A seed whose lottery makes the ego the CAV and the human ahead slow: desired speed below
    # 21.5 m/s, 3 m/s under the CAV's (the range is 25 - 4.47 .. 25 + 2.24 m/s).
    def fits(s):
        d = scn.make_demand(wf, scn.Scenario(7200.0, 0.5, s, "mpc", wf.cav.max_speed_mps))
        return list(d.is_cav) == [True, False] and d.desired_speed_mps[1] < 21.5
    seed = next(s for s in range(1, 1000) if fits(s))
    run = run_scenario(wf, scn.Scenario(7200.0, 0.5, seed, "mpc", wf.cav.max_speed_mps))
    traj = run.trajectory.to_pandas()
    cav = traj[traj["driver"] == "cav"].sort_values("time_s")
    human = traj[traj["driver"] == "human"].sort_values("time_s")
    # The situation happened: the CAV caught up with the human (its leader, closer than its
    # free-driving horizon) on lane 0 ...
    assert (cav["leader_id"] == human["vehicle_id"].iloc[0]).any()
    assert (cav["speed_mps"] < wf.cav.max_speed_mps - 2.0).any()
    # ... and stayed on lane 0 of a, on to b.
    assert set(cav.loc[cav["edge_id"] == "a", "lane_index"]) == {0}
    assert (cav["edge_id"] == "b").any()
    assert run.collisions == 0
