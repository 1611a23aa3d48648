"""The study's figures read as their captions say (found by review: fig. 4's four modes on one panel
read as two lines; fig. 5 labelled trials 0.75, 1.25, 1.75)."""

from __future__ import annotations

import numpy as np

from study.figures import insertion_depth_figure, mean_force_figure
from study.modes import PAPER_MODES


def test_each_modes_insertion_depth_has_its_own_panel_even_where_two_modes_insert_alike():
    t = np.linspace(0.0, 10.0, 500)
    same = 0.012 * (1 - np.exp(-t))  # the adaptive and the plain trial of one seed: the same depth
    fig = insertion_depth_figure({mode: (t, same, 1) for mode in PAPER_MODES})
    axes = fig.get_axes()
    assert [ax.get_title(loc="left") for ax in axes] == [f"{m}, trial 1" for m in PAPER_MODES]
    assert all(len(ax.get_lines()) == 1 for ax in axes)
    assert len({ax.get_ylim() for ax in axes}) == 1  # shared axes: the panels compare


def test_the_mean_force_per_trial_is_on_whole_trial_numbers():
    results = [{"mode": m, "trial": k, "mean_fs_N": 0.05 + 0.01 * k} for m in PAPER_MODES for k in (1, 2)]
    adaptive = [m for m in PAPER_MODES if m.startswith("adaptive")]
    fig = mean_force_figure(results, adaptive)
    fig.canvas.draw()
    for ax in fig.get_axes():
        ticks = [x for x in ax.get_xticks() if ax.get_xlim()[0] <= x <= ax.get_xlim()[1]]
        assert ticks and all(float(x).is_integer() for x in ticks), ticks
