"""The figures of a run folder and of a study: every agent, honest axes, legends off the data."""

import numpy as np
import pytest

from coopcl.orchestrator.plots import COLUMNS, agent_color, figures

PER_AGENT = ("velocity.png", "drag_error.png", "contact_force.png", "contact_force_error.png",
             "contact_force_error_setpoint.png", "lambda_min.png", "paths.png")
from coopcl.orchestrator.estimates import ESTIMATE_COLUMNS  # noqa: E402

# the module's tests on one pytest-xdist worker (--dist loadgroup): its fixture (three_run, drawn) made once
pytestmark = pytest.mark.xdist_group("test_plots")

ESTIMATES = tuple(ESTIMATE_COLUMNS)


@pytest.fixture(scope="module")
def three_run(tmp_path_factory):
    """Two seconds of three agents with unequal drag (the controller in-process)."""
    from coopcl.orchestrator.master import run_scenario
    from coopcl.orchestrator.scenario import load_scenario

    scn = load_scenario("three-agents-unequal-drag", duration=2.0)
    out = tmp_path_factory.mktemp("three")
    assert run_scenario(scn, out, controller="inprocess").status == "completed"
    return out


@pytest.fixture(scope="module")
def drawn(three_run):
    """Every figure of the run, drawn: {name: (figure, axes, RGB image)}."""
    out = {}
    for name, fig, axes in figures(three_run):
        fig.canvas.draw()
        out[name] = (fig, axes, np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy())
    yield out
    import matplotlib.pyplot as plt

    plt.close("all")


def pixels_near(img, rgb, tol=30.0) -> int:
    d = img.astype(float) - 255.0 * np.asarray(rgb[:3], dtype=float)
    return int((np.sqrt((d * d).sum(axis=2)) < tol).sum())


def inside(img, fig, ax):
    """The pixels inside an axes (its frame and a pixel more left out)."""
    x0, y0, x1, y1 = ax.get_window_extent().extents
    h = img.shape[0]
    return img[int(h - y1) + 2:int(h - y0) - 2, int(x0) + 2:int(x1) - 2]


def test_the_figures_of_a_run(drawn):
    assert set(drawn) == {*PER_AGENT, "payload_error.png"}


def test_every_agent_is_visible_in_every_per_agent_figure(drawn):
    """Three agents whose curves lie on top of each other for most of the run: each one's colour
    shows inside every axis (the nested bands), not only in the legend."""
    for name in PER_AGENT:
        fig, axes, img = drawn[name]
        for ax in axes.ravel():
            for i in (1, 2, 3):
                assert pixels_near(inside(img, fig, ax), agent_color(i, 3)) > 40, (name, ax.get_ylabel(), i)


def test_every_agent_has_its_line_and_its_data(drawn, three_run):
    import pandas as pd

    df = pd.read_csv(three_run / "log.csv")
    fig, axes, _ = drawn["drag_error.png"]
    C = [[0.15, 0.15, 0.15], [0.25, 0.3, 0.25], [0.4, 0.35, 0.45]]
    for j, (ax, c) in enumerate(zip(axes, "xyz")):
        lines = {line.get_label(): line for line in ax.get_lines()}
        for i in (1, 2, 3):
            line = next(v for k, v in lines.items() if k.startswith(f"agent {i} "))
            assert np.array_equal(line.get_ydata(), C[i - 1][j] - df[f"agent[{i}].C_hat.{c}"].to_numpy())


def test_an_axis_that_cuts_data_off_says_so(drawn):
    clipped = []
    for name, (fig, axes, _) in drawn.items():
        for ax in axes.ravel():
            lo, hi = ax.get_ylim()
            ys = np.concatenate([np.asarray(line.get_ydata(), dtype=float) for line in ax.get_lines()
                                 if len(np.atleast_1d(line.get_ydata())) > 2])
            cut = np.nanmax(ys) > hi or np.nanmin(ys) < lo
            note = ax.get_title(loc="right")
            assert cut == ("axis clipped" in note), (name, ax.get_ylabel(), note)
            if cut:
                clipped.append((name, ax.get_ylabel()))
    # the z contact forces: 0 at t = 0 and a 6.6 N spike, against a 4.9 N share held to 1e-3 N
    assert ("contact_force.png", "$f_i^z$ [N]") in clipped


def test_legends_are_outside_the_axes(drawn):
    for name, (fig, axes, _) in drawn.items():
        assert all(ax.get_legend() is None for ax in axes.ravel()), name
        assert len(fig.legends) == 1, name
        box = fig.legends[0].get_window_extent()
        for ax in axes.ravel():
            assert not box.overlaps(ax.get_window_extent()), (name, ax.get_ylabel())


def names_of(made) -> list[str]:
    import matplotlib.pyplot as plt

    for _, fig, _ in made:
        plt.close(fig)
    return sorted(name for name, _, _ in made)


def test_a_log_without_estimates_gets_the_plant_figures(three_run, tmp_path):
    """A controller that outputs only agent[i].F: its log has no estimate columns, and its run folder
    still gets velocity, contact-force and path figures (and nothing that needs an estimate)."""
    import pandas as pd

    df = pd.read_csv(three_run / "log.csv")
    patterns = [COLUMNS[k].format(i="{i}", c="{c}") for k in ESTIMATES]
    estimate_cols = [c for c in df.columns
                     if any(c == p.format(i=i, c=x) for p in patterns for i in (1, 2, 3) for x in "xyz")]
    assert len(estimate_cols) == 3 * 6 + 4 + 4 + 1  # C_hat, f_d_hat per agent; F_d_hat, M_hat; lambda_min; cl_active
    (tmp_path / "scenario.toml").write_bytes((three_run / "scenario.toml").read_bytes())
    df.drop(columns=estimate_cols).to_csv(tmp_path / "log.csv", index=False)
    assert names_of(figures(tmp_path)) == ["contact_force.png", "paths.png", "velocity.png"]
    # one estimate missing: only its figure goes
    df.drop(columns=[c for c in df.columns if c.endswith("lambda_min")]).to_csv(tmp_path / "log.csv", index=False)
    names = set(names_of(figures(tmp_path)))
    assert "lambda_min.png" not in names and {"drag_error.png", "contact_force_error.png"} <= names


def test_more_than_four_agents_are_small_multiples(tmp_path):
    import math

    from coopcl.orchestrator.master import run_scenario
    from coopcl.orchestrator.scenario import load_scenario

    scn = load_scenario("paper-example-1", duration=0.3, agents=[
        {"mass": 0.75, "attach": [0.2 * math.cos(k), 0.2 * math.sin(k), 0.0], "drag": [0.1 + 0.05 * k] * 3}
        for k in range(6)])
    run_scenario(scn, tmp_path, controller="inprocess")
    made = figures(tmp_path)
    names_of(made)
    figs = {name: axes for name, _, axes in made}
    vel = [ax for ax in figs["velocity.png"].ravel() if ax.get_visible()]
    assert [ax.get_title(loc="left") for ax in vel] == [f"agent {i}" for i in range(1, 7)] + ["payload"]
    assert len([ax for ax in figs["drag_error.png"].ravel() if ax.get_visible()]) == 6


# ------------------------------------------------------------------ a study with runs that diverged
STUDY = """base = "paper-example-1"
[set]
duration = 0.3
physics_substeps = 1  # the physics step h = 1 ms, for the omega h below
"controller.mode" = "inprocess"
[grid]
"payload.mass" = [1.0, 2.0]
"contact.stiffness" = [2.5e4, 1.0e7]  # 1e7 N/m: omega h = 3.7 > 2, PyBullet's integrator is unstable
"""


def test_a_study_figure_says_which_runs_diverged(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    from coopcl.orchestrator.master import run_scenario
    from coopcl.orchestrator.sweep import _csv_text, load_study, plot_study, run_folder, study_rows

    (tmp_path / "s.toml").write_text(STUDY)
    study = load_study(tmp_path / "s.toml")
    out = tmp_path / "out"
    status = [run_scenario(spec.scenario, run_folder(out, spec)).status for spec in study.runs]
    assert status == ["completed", "diverged", "completed", "diverged"]
    (out / "study.csv").write_text(_csv_text(study, study_rows(study, out)))
    kept = []
    monkeypatch.setattr(plt, "close", kept.append)  # keep the figures to read their words
    assert [p.name for p in plot_study(study, out)] == ["study_convergence.png", "study_heatmap.png"]
    conv, heat = kept
    assert "2 diverged" in conv._suptitle.get_text()
    legend = [t.get_text() for t in conv.axes[0].get_legend().get_texts()]
    assert "diverged (2)" in legend
    cells = [t.get_text() for ax in heat.axes for t in ax.texts]
    assert cells.count("diverged") == 4 and cells.count("never") == 4  # 0.3 s: the others never converged
