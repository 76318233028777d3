"""Acceleration capability map of the CV model (and the EV's and HEV's), against the MPC's
linear powertrain bounds.

The numbers come from each FMU's own binary (its exported ``vm_max_acceleration_mps2``, which
evaluates the model's equations with its default parameters), so the map cannot drift from the
model the energy stage runs.
"""

from __future__ import annotations

import ctypes
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import fmus

#: MPC powertrain bounds (METHOD 3.4): u <= b_i + m_i v.
MPC_BOUNDS = ((0.285, 2.00), (-0.121, 4.83))


def mpc_accel_bound_mps2(speed_mps: np.ndarray) -> np.ndarray:
    """The tighter of the MPC's two linear acceleration bounds at each speed."""
    v = np.asarray(speed_mps, dtype=float)
    return np.minimum.reduce([b + m * v for m, b in MPC_BOUNDS])


def _max_accel_function(name: str, fmu_dir: Path, tmp: str):
    """The model's own exported ``vm_max_acceleration_mps2(v, gear)`` from its built FMU."""
    fmu = fmus.ensure_built(fmu_dir)[name]
    so = Path(tmp) / f"{name}_capability.so"
    with zipfile.ZipFile(fmu) as zf, open(so, "wb") as out:
        shutil.copyfileobj(zf.open(f"binaries/{fmus.PLATFORM}/{name}.so"), out)
    f = ctypes.CDLL(str(so)).vm_max_acceleration_mps2
    f.restype = ctypes.c_double
    f.argtypes = [ctypes.c_double, ctypes.c_int]
    return f


def capability_table(speed_mps: np.ndarray | None = None, fmu_dir: Path = fmus.REPO_ROOT / "fmus") -> pd.DataFrame:
    """Max acceleration on a flat road (m/s^2) per gear and overall, from the CV FMU, plus the
    EV's and HEV's (they share the traffic's one capability, METHOD 2; how close they come to
    it decides how well they can follow the traces).

    Columns: ``speed_mps``, ``gear_1_mps2`` ... ``gear_8_mps2`` (NaN where the gear cannot run
    at that speed), ``max_accel_mps2`` (CV, best gear), ``ev_max_accel_mps2``,
    ``hev_max_accel_mps2``, ``mpc_bound_mps2``, ``margin_mps2`` (CV capability minus bound).
    """
    v = np.arange(0.0, 50.01, 0.25) if speed_mps is None else np.asarray(speed_mps, dtype=float)
    n_gears = len(fmus.load_parameters("cv")["parameters"]["gear_ratios"]["value"])
    with tempfile.TemporaryDirectory(prefix="capability_") as tmp:
        f = _max_accel_function("cv", fmu_dir, tmp)
        data = {"speed_mps": v}
        for g in range(1, n_gears + 1):
            data[f"gear_{g}_mps2"] = np.array([f(x, g) for x in v])
        data["max_accel_mps2"] = np.array([f(x, 0) for x in v])
        for name in ("ev", "hev"):
            g = _max_accel_function(name, fmu_dir, tmp)
            data[f"{name}_max_accel_mps2"] = np.array([g(x, 0) for x in v])
    df = pd.DataFrame(data)
    df["mpc_bound_mps2"] = mpc_accel_bound_mps2(v)
    df["margin_mps2"] = df["max_accel_mps2"] - df["mpc_bound_mps2"]
    return df


def write_capability_map(out_dir: Path, fmu_dir: Path = fmus.REPO_ROOT / "fmus") -> tuple[Path, Path]:
    """Write ``cv_capability.csv`` and ``cv_capability.png`` into ``out_dir``; returns both paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    df = capability_table(fmu_dir=fmu_dir)
    csv_path = out_dir / "cv_capability.csv"
    df.to_csv(csv_path, index=False, float_format="%.5g")

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    v = df["speed_mps"].to_numpy()
    gear_cols = [c for c in df.columns if c.startswith("gear_")]
    for i, c in enumerate(gear_cols):
        ax.plot(v, df[c], lw=0.9, color=plt.cm.viridis(i / max(1, len(gear_cols) - 1)), label=f"gear {i + 1}")
    ax.plot(v, df["max_accel_mps2"], color="k", lw=2.2, label="CV capability (best gear)")
    ax.plot(v, df["ev_max_accel_mps2"], color="tab:blue", lw=1.4, ls="-.", label="EV capability")
    ax.plot(v, df["hev_max_accel_mps2"], color="tab:orange", lw=1.4, ls="-.", label="HEV capability")
    for (m, b), style in zip(MPC_BOUNDS, ("--", ":")):
        ax.plot(v, b + m * v, "r" + style, lw=1.4, label=f"MPC bound u <= {b:.2f} {'+' if m >= 0 else '-'} {abs(m):.3f} v")
    ax.fill_between(v, 0, df["mpc_bound_mps2"], color="r", alpha=0.08, label="MPC admissible")
    worst = df.loc[df["margin_mps2"].idxmin()]
    ax.set_title(f"CV max acceleration, flat road (min margin {worst.margin_mps2:.2f} m/s$^2$ at {worst.speed_mps:.1f} m/s)")
    ax.set_xlabel("speed (m/s)")
    ax.set_ylabel("acceleration (m/s$^2$)")
    ax.set_xlim(0, v.max())
    ax.set_ylim(0, max(6.0, float(np.nanmax(df["max_accel_mps2"])) * 1.05))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    fig.tight_layout()
    png_path = out_dir / "cv_capability.png"
    fig.savefig(png_path, dpi=130)
    plt.close(fig)
    return csv_path, png_path
