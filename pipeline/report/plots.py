"""Figures drawn from stored datasets only (so they can be redrawn from old results)."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on compute machines
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from PIL import Image  # noqa: E402 (matplotlib's own dependency)

from pipeline import catalog, store  # noqa: E402
from pipeline.traffic import metrics  # noqa: E402

DRIVER_COLOURS = {"human": "tab:blue", "cav": "tab:red"}
DPI = 200  # the HTML page embeds these PNGs; 200 dpi prints sharp at column width
PALETTE_ABOVE_BYTES = 1_000_000


def save_png(fig, path: Path) -> Path:
    """Write ``fig`` as a PNG at ``DPI``. A file over ``PALETTE_ABOVE_BYTES`` (hundreds of thin
    lines: speeds, paths) is stored with a 256-colour palette, which looks the same for line
    plots and is 3-6x smaller (the default study's page was 11 MB without it); colour maps stay
    lossless so their scales keep every shade."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=DPI, format="png")
    plt.close(fig)
    if buf.tell() <= PALETTE_ABOVE_BYTES:
        path.write_bytes(buf.getvalue())
        return path
    img = Image.open(buf).convert("RGB").quantize(colors=256, method=Image.Quantize.FASTOCTREE,
                                                  dither=Image.Dither.NONE)
    img.save(path, dpi=(DPI, DPI))
    return path


def _window(out_dir: Path, scenario_id: str) -> tuple[float, float]:
    sc = catalog.read_scenarios(Path(out_dir))
    sc = sc[sc["scenario_id"] == scenario_id] if sc is not None else sc
    if sc is None or sc.empty:
        raise KeyError(f"{out_dir}: scenario {scenario_id!r} is not in the scenario table")
    t0 = float(sc["warmup_end_s"].iloc[0])
    return t0, t0 + float(sc["duration_s"].iloc[0])


def _road_length(out_dir: Path) -> tuple[float, float, float, float]:
    cfg = store.read_json(catalog.manifest.path(out_dir))["config"]["road"]
    return cfg["length_m"], cfg["boundary_m"], cfg["cell_length_m"], cfg["cell_time_s"]


def draw_time_space(ax, out_dir: Path, scenario_id: str, max_window_s: float | None = None,
                    relative: bool = False):
    """Cell-density time-space diagram of one scenario onto ``ax``; returns the image. With
    ``relative`` the time axis is seconds since the measured window began."""
    length_m, boundary_m, cell_m, cell_s = _road_length(out_dir)
    t0, t1 = _window(out_dir, scenario_id)
    if max_window_s:
        t1 = min(t1, t0 + max_window_s)
    traj = catalog.trajectories.read_partition(out_dir, scenario_id,
                                columns=["time_s", "position_m", "speed_mps"])
    t_e, x_e, rho = metrics.cell_density(traj, length_m, cell_m, cell_s, t0, t1)
    shift = t0 if relative else 0.0
    im = ax.pcolormesh(t_e - shift, x_e / 1000.0, rho.T, cmap="viridis_r", vmin=0,
                       vmax=max(60.0, float(np.nanpercentile(rho, 99.5))), shading="flat")
    for x in (boundary_m, length_m - boundary_m):
        ax.axhline(x / 1000.0, color="w", lw=0.8, ls="--")
    draw_waves(ax, traj, boundary_m, length_m - boundary_m, t0, t1, shift)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position (km)")
    ax.set_title(scenario_id)
    return im


def draw_waves(ax, traj: pd.DataFrame, x_in_m: float, x_out_m: float, t0_s: float,
               t1_s: float, shift_s: float = 0.0) -> int:
    """Outline each stop-and-go wave the scenario table counts (``metrics.wave_regions``: the
    same cells, the same rule) and label it with its upstream speed; returns how many."""
    t_e, x_e, _ = metrics.speed_cells(traj, x_in_m, x_out_m, t0_s, t1_s)
    waves = metrics.wave_regions(traj, x_in_m, x_out_m, t0_s, t1_s)
    tc = 0.5 * (t_e[:-1] + t_e[1:]) - shift_s
    xc = 0.5 * (x_e[:-1] + x_e[1:]) / 1000.0
    for k, w in enumerate(waves):
        mask = np.zeros((len(tc), len(xc)))
        it, ix = np.array(w.cells).T
        mask[it, ix] = 1.0
        # pad so a wave touching the window's edge is still a closed outline
        pad = np.pad(mask, 1)
        ax.contour(np.r_[tc[0] - 1, tc, tc[-1] + 1], np.r_[xc[0] - 1, xc, xc[-1] + 1],
                   pad.T, levels=[0.5], colors="tab:red", linewidths=1.0)
        ax.annotate(f"{w.upstream_speed_kmh:.0f} km/h", (w.t_start_s - shift_s,
                    w.x_end_m / 1000.0), fontsize=7, color="tab:red", va="bottom")
    if waves:
        ax.plot([], [], color="tab:red", lw=1.0,
                label=f"{len(waves)} stop-and-go wave{'s' if len(waves) > 1 else ''}")
        ax.legend(loc="upper right", fontsize=7)
    return len(waves)


def time_space_figure(out_dir: Path, scenario_id: str, path: Path,
                      max_window_s: float | None = None) -> Path:
    """One scenario's time-space density diagram as PNG: waves show as dark bands sloping
    down (upstream) over time."""
    fig, ax = plt.subplots(figsize=(10, 4.5), constrained_layout=True)
    im = draw_time_space(ax, out_dir, scenario_id, max_window_s)
    fig.colorbar(im, ax=ax, label="density (veh/km)")
    return save_png(fig, path)


def draw_speeds(ax, out_dir: Path, scenario_id: str, max_window_s: float | None = None,
                max_vehicles: int = 400, relative: bool = False):
    """Speed of every vehicle over time (thin lines by driver type) with the fleet mean; with
    ``relative`` the time axis is seconds since the measured window began."""
    length_m, boundary_m, _, _ = _road_length(out_dir)
    t0, t1 = _window(out_dir, scenario_id)
    if max_window_s:
        t1 = min(t1, t0 + max_window_s)
    traj = catalog.trajectories.read_partition(out_dir, scenario_id,
                                columns=["vehicle_id", "time_s", "position_m", "speed_mps",
                                         "driver"])
    m = metrics.window_mask(traj, boundary_m, length_m - boundary_m, t0, t1)
    traj = traj[m]
    if relative:
        traj = traj.assign(time_s=traj["time_s"] - t0)
    ids = traj["vehicle_id"].unique()
    if len(ids) > max_vehicles:  # keep the plot legible and light; the mean uses everyone
        keep = set(ids[:: int(np.ceil(len(ids) / max_vehicles))])
        shown = traj[traj["vehicle_id"].isin(keep)]
    else:
        shown = traj
    for (vid, drv), g in shown.groupby(["vehicle_id", "driver"], sort=False):
        ax.plot(g["time_s"], g["speed_mps"], lw=0.3, alpha=0.5, color=DRIVER_COLOURS[drv])
    mean = traj.groupby("time_s")["speed_mps"].mean()
    ax.plot(mean.index, mean.values, color="k", lw=1.5, label="fleet mean")
    for drv, c in DRIVER_COLOURS.items():
        ax.plot([], [], color=c, label=drv)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed (m/s)")
    ax.set_title(scenario_id)
    ax.legend(loc="lower left", fontsize=8)


def speed_figure(out_dir: Path, scenario_id: str, path: Path,
                 max_window_s: float | None = None) -> Path:
    fig, ax = plt.subplots(figsize=(10, 4), constrained_layout=True)
    draw_speeds(ax, out_dir, scenario_id, max_window_s)
    return save_png(fig, path)


def draw_paths(ax, out_dir: Path, scenario_id: str, max_window_s: float | None = None,
               relative: bool = False) -> None:
    """Every vehicle's path in (time, position), humans thin blue, CAVs red on top: platoons of
    CAVs and the waves they damp or carry are visible against the human paths."""
    length_m, boundary_m, _, _ = _road_length(out_dir)
    t0, t1 = _window(out_dir, scenario_id)
    if max_window_s:
        t1 = min(t1, t0 + max_window_s)
    traj = catalog.trajectories.read_partition(out_dir, scenario_id,
                                columns=["vehicle_id", "time_s", "position_m", "driver"])
    traj = traj[(traj["time_s"] >= t0) & (traj["time_s"] <= t1)]
    shift = t0 if relative else 0.0
    for drv, lw, z in (("human", 0.35, 1), ("cav", 0.6, 2)):
        for _, g in traj[traj["driver"] == drv].groupby("vehicle_id", sort=False):
            ax.plot(g["time_s"].to_numpy()[::5] - shift, g["position_m"].to_numpy()[::5] / 1000.0,
                    lw=lw, color=DRIVER_COLOURS[drv], zorder=z, rasterized=True)
        ax.plot([], [], color=DRIVER_COLOURS[drv], label="CAV" if drv == "cav" else drv)
    for x in (boundary_m, length_m - boundary_m):
        ax.axhline(x / 1000.0, color="k", lw=0.6, ls="--")
    ax.set_xlabel("time since the measured window began (s)" if relative else "time (s)")
    ax.set_ylabel("position (km)")
    ax.legend(loc="lower right", fontsize=8)


def trajectory_figure(out_dir: Path, scenario_id: str, path: Path,
                      max_window_s: float | None = None) -> Path:
    """Every vehicle's path in (time, position), coloured by speed, CAV paths outlined in black.
    Slow-downs that travel upstream show as red streaks sloping down, against the vehicles'
    upward paths; they are easier to see here than in cell densities, which average over
    50 m x 10 s."""
    length_m, boundary_m, _, _ = _road_length(out_dir)
    t0, t1 = _window(out_dir, scenario_id)
    if max_window_s:
        t1 = min(t1, t0 + max_window_s)
    traj = catalog.trajectories.read_partition(out_dir, scenario_id,
                                columns=["vehicle_id", "time_s", "position_m", "speed_mps",
                                         "driver"])
    traj = traj[(traj["time_s"] >= t0) & (traj["time_s"] <= t1)]
    cav = traj[traj["driver"] == "cav"]
    traj = traj.iloc[:: max(1, len(traj) // 400_000)]  # bounded point count, same look
    fig, ax = plt.subplots(figsize=(10, 4.5), constrained_layout=True)
    sc = ax.scatter(traj["time_s"], traj["position_m"] / 1000.0, c=traj["speed_mps"], s=0.2,
                    cmap="RdYlGn", vmin=0.0, vmax=float(traj["speed_mps"].quantile(0.99)),
                    rasterized=True)
    for _, g in cav.groupby("vehicle_id", sort=False):
        ax.plot(g["time_s"].to_numpy()[::5], g["position_m"].to_numpy()[::5] / 1000.0,
                color="k", lw=0.4, rasterized=True)
    if len(cav):
        ax.plot([], [], color="k", lw=0.8, label="CAV paths")
        ax.legend(loc="lower right", fontsize=8)
    for x in (boundary_m, length_m - boundary_m):
        ax.axhline(x / 1000.0, color="k", lw=0.6, ls="--")
    fig.colorbar(sc, ax=ax, label="speed (m/s)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position (km)")
    ax.set_title(scenario_id)
    return save_png(fig, path)
