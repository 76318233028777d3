"""Figure 7 outlines the waves the scenario table counts (same rule, same cells)."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from pipeline.report import plots  # noqa: E402
from tests.unit.traffic.test_waves_detect import T0, T1, X_IN, X_OUT, _samples  # noqa: E402


def test_the_figure_outlines_each_detected_wave():
    fig, ax = plt.subplots()
    n = plots.draw_waves(ax, _samples(15.0), X_IN, X_OUT, T0, T1)
    labels = [t.get_text() for t in ax.texts]
    assert n == 1 and len(ax.collections) == 1 and labels == ["15 km/h"]
    assert ax.get_legend().get_texts()[0].get_text() == "1 stop-and-go wave"
    plt.close(fig)
    fig, ax = plt.subplots()
    assert plots.draw_waves(ax, _samples(0.0), X_IN, X_OUT, T0, T1) == 0 and not ax.collections
    plt.close(fig)
