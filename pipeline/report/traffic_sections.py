"""The report's traffic sections, one function per figure or table (docs/method.md section 7's
figures 1, 2, 3, 7 and 8, then the time-space paths, the fundamental diagram and the
speed-acceleration distributions). Each takes the loaded study and the document."""

from __future__ import annotations

import pandas as pd

from pipeline import catalog
from pipeline.quantities import VEHICLE_LENGTH_M
from pipeline.report import figures, lanes, stats, traffic_figures
from pipeline.report.inputs import StudyData
from pipeline.report.tables import columns_like, pivot, write_table
from pipeline.traffic import metrics

# An hour of a thousand speed traces is a solid smear; the first 15 minutes of the window keep
# individual waves readable (aggregates elsewhere use the full window).
SPEED_WINDOW_S = 900.0
PATHS_WINDOW_S = 300.0  # time-space paths: five minutes show single vehicles and platoons


def suffix(d: StudyData, ctrl: str) -> str:
    return f"_{ctrl}" if len(d.ctrls) > 1 else ""


def geometry(d: StudyData) -> tuple[float, float, float]:
    length_m = float(d.road["length_m"])
    return float(d.road["boundary_m"]), length_m - float(d.road["boundary_m"]), length_m


def fig1_travel_time(doc, d: StudyData) -> None:
    p = figures.per_flow_lines(d.tt_sum, "travel_time_change_pct",
                               "travel-time change vs all-human (%)", "Travel time",
                               d.rep / "fig1_travel_time_change.png", d.ctrls, hline=0.0,
                               band=d.tol_pct if d.norm is not None else None,
                               flag_col="converged")
    doc.figure(p, "Figure 1: travel-time change vs all-human",
               "Change of the fleet's mean travel time through the control volume against the "
               "all-human run at the same flow and seed, over CAV penetration; one line per "
               f"input flow, band = 95 % CI over seeds; every scenario of the grid "
               f"({len(d.scen)} runs). "
               + (f"Grey: the ±{d.tol_pct:g} % normalisation target; crosses: search did not "
                  "converge." if d.norm is not None else "No normalisation record."))
    write_table(doc, d.rep, "travel_time_change", "Table 1: travel-time change (%)", d.tt_sum,
                pivot(d.tt_sum, "travel_time_change_pct", ["controller", "penetration"],
                      "flow_vph"),
                "Rows: controller and CAV share; columns: input flow (veh/h).")


def fig2_supported_flux(doc, d: StudyData) -> None:
    p = figures.per_flow_lines(d.tt_sum, "supported_flow_vph", "flow (veh/h)", "Supported flux",
                               d.rep / "fig2_supported_flux.png", d.ctrls,
                               reference="demanded_flow_vph",
                               reference_label="realised demand (dashed)")
    doc.figure(p, "Figure 2: supported flux against the realised demand",
               "Solid: vehicles actually inserted per hour during the measured window. Dashed, "
               "same colour: the realised demand, i.e. the vehicles the random arrivals "
               "generated in that window, per hour (it differs from the nominal input flow "
               "and between runs). Solid below dashed means demand queued outside the road; "
               "the table gives inserted / demanded. Over CAV penetration, one line per input "
               "flow, every scenario of the grid.")
    cols = columns_like(d.tt_sum, ("controller", "flow", "penetration", "supported",
                                   "demanded", "inserted", "converged"))
    show = pivot(d.tt_sum, "supported_flow_vph", ["controller", "penetration"], "flow_vph",
                 digits=0)
    ratio = pivot(d.tt_sum, "inserted_over_demanded_pct", ["controller", "penetration"],
                  "flow_vph", digits=1)
    show = show.merge(ratio, on=["controller", "CAVs (%)"], suffixes=("", " inserted/demanded %"))
    write_table(doc, d.rep, "supported_flux", "Table 2: supported flux (veh/h) and inserted / "
                "demanded (%)", cols, show,
                "Rows: controller and CAV share; columns: input flow (veh/h) supported flux, "
                "then inserted over demanded vehicles in the window (%).")


def _headways(d: StudyData, ids: list[str]) -> pd.DataFrame:
    x_in, x_out, length_m = geometry(d)
    veh_len = float(d.cfg.get("vehicle", {}).get("length_m", VEHICLE_LENGTH_M))
    frames = []
    for sid in ids:
        t0, t1 = d.window(sid)
        traj = catalog.trajectories.read_partition(d.out_dir, sid,
                                    columns=["vehicle_id", "time_s", "position_m", "gap_m",
                                             "driver"])
        frames.append(metrics.space_headways(traj, veh_len, x_in, x_out, t0, t1))
    return pd.concat(frames, ignore_index=True)


def fig3_headways(doc, d: StudyData, ctrl: str) -> None:
    panels = [(t, _headways(d, ids)) for t, ids in d.picks(ctrl, True)]
    p = figures.driver_histograms(panels, "space_headway_m", "mean space headway (m)", "m",
                                  d.rep / f"fig3_headways{suffix(d, ctrl)}.png", ncols=1,
                                  share_columns=True)
    doc.figure(p, f"Figure 3: space headways ({stats.controller_label(ctrl)})",
               f"Per-vehicle mean space headway (front to front, m) in the control volume at "
               f"{d.top_flow:g} veh/h, human (blue) vs CAV (red), pooled over seeds; "
               "penetrations nearest to 0/30/70/100 %. Values beyond the 0.5-99.5 percentile "
               "range are counted in the grey marks at the edges.")


def fig7_time_space(doc, d: StudyData, ctrl: str) -> None:
    ids = [(t, i[0]) for t, i in d.picks(ctrl, False)]
    span = min(float(d.scen.set_index("scenario_id").at[s, "duration_s"]) for _, s in ids)
    p = figures.time_space_panels(d.out_dir, ids, d.rep / f"fig7_time_space{suffix(d, ctrl)}.png",
                                  max_window_s=span)
    doc.figure(p, f"Figure 7: time-space density ({stats.controller_label(ctrl)})",
               f"Cell density (veh/km; {d.road.get('cell_length_m', 0):g} m x "
               f"{d.road.get('cell_time_s', 0):g} s cells) over position and time since each "
               f"run's measured window began (one axis and colour scale for all panels), at "
               f"{d.top_flow:g} veh/h, lowest seed; dark bands sloping down are stop-and-go "
               "waves travelling upstream. Red outlines: the waves found by the rule of the "
               f"scenario table's `waves` column (a connected region of "
               f"{metrics.WAVE_CELL_M:g} m x {metrics.WAVE_CELL_S:g} s cells with mean speed "
               f"below {metrics.WAVE_SPEED_MPS:g} m/s spanning at least "
               f"{metrics.WAVE_MIN_SPAN_M:g} m and moving upstream at "
               f"{metrics.WAVE_UPSTREAM_KMH[0]:g}-{metrics.WAVE_UPSTREAM_KMH[1]:g} km/h), "
               "labelled with their speed; dashed lines bound the control volume.")


def fig8_speeds(doc, d: StudyData, ctrl: str) -> None:
    ids = [(t, i[0]) for t, i in d.picks(ctrl, False)]
    p = figures.speed_panels(d.out_dir, ids, d.rep / f"fig8_speeds{suffix(d, ctrl)}.png",
                             max_window_s=SPEED_WINDOW_S)
    doc.figure(p, f"Figure 8: vehicle speeds ({stats.controller_label(ctrl)})",
               f"Speed (m/s) of every vehicle in the control volume over time since the "
               f"measured window began, at {d.top_flow:g} veh/h (thin lines: human blue, CAV "
               "red; at most 400 vehicles drawn) with the fleet mean (black), lowest seed, "
               f"first {SPEED_WINDOW_S:g} s of the measured window.")


def fig9_paths(doc, d: StudyData, ctrl: str) -> None:
    ids = [(t, i[0]) for t, i in d.picks(ctrl, False)]
    p = traffic_figures.path_panels(d.out_dir, ids, d.rep / f"fig9_paths{suffix(d, ctrl)}.png",
                                    PATHS_WINDOW_S)
    doc.figure(p, f"Figure 9: vehicle paths, CAVs highlighted ({stats.controller_label(ctrl)})",
               f"Position over time of every vehicle (human blue, CAV red, drawn on top) in the "
               f"first {PATHS_WINDOW_S:g} s of the measured window at {d.top_flow:g} veh/h, "
               "lowest seed; flatter stretches are slow traffic; dashed lines bound the control "
               "volume.")


def fig12_fundamental(doc, d: StudyData) -> None:
    x_in, x_out, _ = geometry(d)
    cell_m, cell_s = float(d.road["cell_length_m"]), float(d.road["cell_time_s"])
    cells = []
    for _, r in d.tagged.drop_duplicates("scenario_id").iterrows():
        if r["seed"] != min(d.scen["seed"]) or r["_pen"] not in d.pens:
            continue
        t0, t1 = d.window(r["scenario_id"])
        traj = catalog.trajectories.read_partition(d.out_dir, r["scenario_id"],
                                    columns=["time_s", "position_m", "speed_mps"])
        cells.append((f"{100 * r['_pen']:g} % CAVs", r["_flow"],
                      traffic_figures.edie_cells(traj, x_in, x_out, t0, t1, cell_m, cell_s)))
    p = traffic_figures.fundamental_diagram(cells, d.rep / "fig12_fundamental_diagram.png")
    doc.figure(p, "Figure 12: fundamental diagram from the cell data",
               f"Each point is one {cell_m:g} m x {cell_s:g} s cell of the control volume in the "
               "measured window: flow (veh/h) and space-mean speed (m/s) over density (veh/km) "
               "by Edie's definitions (total distance and total time of the vehicles in the "
               "cell over its area). Colour: input flow; marker: CAV share (the penetrations "
               "nearest to 0/30/70/100 %), lowest seed, every controller.")


def fig13_speed_accel(doc, d: StudyData, ctrl: str) -> None:
    x_in, x_out, _ = geometry(d)
    panels = []
    for title, ids in d.picks(ctrl, True):
        total = None
        for sid in ids:
            t0, t1 = d.window(sid)
            traj = catalog.trajectories.read_partition(d.out_dir, sid,
                                        columns=["time_s", "position_m", "speed_mps",
                                                 "accel_mps2", "driver"])
            c = traffic_figures.speed_accel_counts(traj, x_in, x_out, t0, t1)
            total = c if total is None else {k: total[k] + c[k] for k in c}
        panels.append((title, total))
    p = traffic_figures.speed_accel_heatmaps(
        panels, d.rep / f"fig13_speed_accel{suffix(d, ctrl)}.png")
    doc.figure(p, f"Figure 13: speed-acceleration distributions ({stats.controller_label(ctrl)})",
               "Share of driving time (%, log scale) per 0.5 m/s x 0.25 m/s² bin of speed and "
               f"stored acceleration, in the control volume and measured window at "
               f"{d.top_flow:g} veh/h, pooled over seeds; left humans, right CAVs; rows: "
               "penetrations nearest to 0/30/70/100 %. Samples beyond the axes are counted in "
               "the panel.")


def network_section(doc, d: StudyData) -> None:
    """A user's network (``road.network``): measures table and time-space per lane (the
    single-lane road's position-based figures do not apply to routes with different origins)."""
    tab = lanes.network_table(d.scen)
    write_table(doc, d.rep, "network_measures", "Table: network measures", tab, tab,
                "Per scenario: supported flow, control-volume travel time, lane changes per "
                "vehicle-km, SUMO teleports, collisions and the share of CAV steps on an MPC "
                "fallback (pipeline/traffic/metrics.py).")
    for ctrl in d.ctrls:
        for title, ids in d.picks(ctrl, False):
            sid = ids[0]

            def fig(sid=sid, title=title):
                t0, t1 = d.window(sid)
                p = lanes.lane_time_space_figure(
                    d.out_dir, sid, title, d.rep / f"lanes_time_space_{sid}.png", t0, t1,
                    float(d.road["cell_length_m"]), float(d.road["cell_time_s"]))
                doc.figure(p, f"Time-space per lane: {title}",
                           "Cell density (veh/km) per lane, counted from the left, over time "
                           "and position along the most travelled route; dark bands sloping "
                           "down are waves travelling upstream (pipeline/report/lanes.py).")

            doc.attempt(f"Time-space per lane: {title}", fig)


SCENARIO_COLUMNS = ["scenario_id", "flow_vph", "penetration", "seed", "cav_controller",
                    "cav_max_speed_mps", "duration_s", "demanded", "inserted",
                    "supported_flow_vph", "mean_travel_time_s", "mean_speed_mps", "collisions",
                    "n_vehicles", "n_cav", "converged", "note"]


def scenario_list(doc, d: StudyData) -> None:
    tab = d.scen[[c for c in SCENARIO_COLUMNS if c in d.scen.columns]].sort_values(
        ["cav_controller", "flow_vph", "penetration", "seed"])
    show = tab.assign(penetration=(100 * tab["penetration"]).round(1)).rename(
        columns={"penetration": "CAVs (%)"})
    doc.heading("Scenarios", 2)
    write_table(doc, d.rep, "scenarios", "Table: every scenario reported", tab,
                show.round(3), "One row per SUMO run in this report (the run at the tuned CAV "
                "speed where the normalisation tried several); `converged` is the travel-time "
                "search's verdict.")
