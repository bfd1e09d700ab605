"""Run reports: the plotter that draws a mission's plots at its end, two at a time."""

from __future__ import annotations

import numpy as np
import pytest

from uavguide.pipeline import report


def _log(n: int = 40) -> dict[str, np.ndarray]:
    t = np.arange(n) * 0.05
    cols = ("v_true", "v_ref", "v_est", "cross_track", "steer", "steer_cmd", "pos_err",
            "height_agl", "height_meas")  # fmt: skip
    return {"t": t, **{c: np.sin(t + k) for k, c in enumerate(cols)}}


def _map_args(title: str = "tiny") -> tuple:
    s = np.linspace(0.0, 1.0, 30)
    true_xy = np.column_stack([30 * s, 5 * np.sin(3 * s)])
    edges = [true_xy + [0.0, -2.0], true_xy + [0.0, 2.0]]
    return (true_xy, edges, true_xy + 0.3, true_xy[::3] + 0.1, np.full(10, 0.1), title)


def test_inline_plotter_draws_at_submit(tmp_path):
    p = report.Plotter()
    p.submit(report.plot_timeseries, tmp_path / "ts.png", _log(), "inline")
    assert (tmp_path / "ts.png").stat().st_size > 1000
    p.close()


def test_background_plotter_draws_at_close_the_same_files(tmp_path):
    report.plot_map(tmp_path / "map_inline.png", *_map_args())
    report.plot_timeseries(tmp_path / "ts_inline.png", _log(), "x")
    with report.Plotter(background=True) as p:
        p.submit(report.plot_map, tmp_path / "map.png", *_map_args())
        p.submit(report.plot_timeseries, tmp_path / "ts.png", _log(), "x")
        assert not (tmp_path / "map.png").exists()  # recorded, drawn at close
    # the helper drew the map, this process the last job; the same pixels either way
    assert (tmp_path / "map.png").read_bytes() == (tmp_path / "map_inline.png").read_bytes()
    assert (tmp_path / "ts.png").read_bytes() == (tmp_path / "ts_inline.png").read_bytes()
    with pytest.raises(RuntimeError, match="after close"):
        p.submit(report.plot_timeseries, tmp_path / "late.png", _log(), "x")


def test_background_plotter_names_the_plot_that_failed(tmp_path):
    p = report.Plotter(background=True)
    p.submit(report.plot_timeseries, tmp_path / "bad.png", {"t": np.arange(3.0)}, "x")
    p.submit(report.plot_map, tmp_path / "map.png", *_map_args())
    with pytest.raises(RuntimeError, match="plot_timeseries failed: KeyError"):
        p.close()
    assert (tmp_path / "map.png").is_file()  # the other plots are still drawn


def test_plotter_drops_its_jobs_when_the_run_fails(tmp_path):
    with pytest.raises(ZeroDivisionError), report.Plotter(background=True) as p:
        p.submit(report.plot_map, tmp_path / "map.png", *_map_args())
        1 / 0  # noqa: B018 - the run's own error
    assert not (tmp_path / "map.png").exists()
