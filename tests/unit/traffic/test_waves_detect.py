"""Stop-and-go wave detection (metrics.wave_regions, the scenario table's ``waves``) on
synthetic samples whose wave speed is known."""

import numpy as np
import pandas as pd
import pytest

from pipeline.traffic import metrics

X_IN, X_OUT, T0, T1 = 0.0, 3000.0, 0.0, 600.0


def _samples(band_speed_kmh: float) -> pd.DataFrame:
    """Samples every 20 m and 1 s at 25 m/s, except a 300 m band at 2 m/s whose centre
    starts at 2500 m at t = 100 s and moves at ``band_speed_kmh`` (> 0: upstream) for 200 s."""
    t, x = np.meshgrid(np.arange(T0, T1, 1.0), np.arange(X_IN + 10, X_OUT, 20.0), indexing="ij")
    t, x = t.ravel(), x.ravel()
    centre = 2500.0 - band_speed_kmh / 3.6 * (t - 100.0)
    slow = (np.abs(x - centre) < 150.0) & (t >= 100.0) & (t < 300.0)
    return pd.DataFrame({"time_s": t, "position_m": x, "speed_mps": np.where(slow, 2.0, 25.0)})


def test_a_band_moving_upstream_at_15_kmh_is_one_wave_at_about_that_speed():
    waves = metrics.wave_regions(_samples(15.0), X_IN, X_OUT, T0, T1)
    assert len(waves) == 1
    # 200 s at 15 km/h = 833 m travelled, plus the band's 300 m
    assert waves[0].span_m >= 1000.0 and waves[0].duration_s == pytest.approx(200.0, abs=10.0)
    assert waves[0].upstream_speed_kmh == pytest.approx(15.0, abs=1.5)


@pytest.mark.parametrize("speed_kmh", [0.0, -15.0, 40.0])
def test_a_standing_a_downstream_or_a_too_fast_band_is_not_a_wave(speed_kmh):
    assert metrics.wave_regions(_samples(speed_kmh), X_IN, X_OUT, T0, T1) == []
