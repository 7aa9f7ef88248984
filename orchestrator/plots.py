"""Figures of a run folder, mirroring the paper's Figs. 2-5 (and 6-8 for example 2).

Reads only ``log.csv`` and ``scenario.toml``; writes PNGs into the run folder.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_run", "plot_cl_comparison", "plot_excitation"]


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, axes, title: str, path, legend: dict | None = None) -> Path:
    """Grid and legend on every axis, the time label, the title; write the PNG and close the figure."""
    axes = np.atleast_1d(axes)
    for a in axes:
        a.grid(True, alpha=0.3)
        a.legend(**(legend or {"loc": "best", "fontsize": 8}))
    axes[-1].set_xlabel("time t [s]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_run(run_dir: str | Path) -> list[Path]:
    plt = _pyplot()
    import pandas as pd

    from .scenario import load_scenario
    from .summary import mass_truth, truth_vectors

    run = Path(run_dir)
    scn = load_scenario(run / "scenario.toml")
    df = pd.read_csv(run / "log.csv")
    t = df["time"].to_numpy()
    tv = truth_vectors(scn)
    name = scn["name"]
    dims = 2 if scn["dimension"] == 2 else 3
    ax_names = "xyz"[:dims]
    on = df.index[df["cl_active"] > 0.5]
    t_on = float(t[on[0]]) if len(on) else None
    paths = []

    def finish(fig, axes, fname, title):
        if t_on is not None:
            for a in np.atleast_1d(axes):
                a.axvline(t_on, color="0.5", ls=":", lw=1, label="CL on")
        paths.append(_save(plt, fig, axes, f"{title}\n{name}", run / fname))

    # Fig. 2 / 6: velocities of agent 1 and the payload against v^d
    fig, axes = plt.subplots(dims, 1, figsize=(7, 2.2 * dims), sharex=True)
    for j, c in enumerate(ax_names):
        a = axes[j]
        a.plot(t, df[f"v_d.{c}"], "k--", lw=1, label="$v^d$")
        a.plot(t, df[f"agent[1].vel.{c}"], lw=1.2, label="agent 1")
        a.plot(t, df[f"payload.vel.{c}"], lw=1, ls="-.", label="payload")
        a.set_ylabel(f"$\\dot x_{c}$ [m/s]")
    finish(fig, axes, "velocity.png", "Velocities of agent 1 and the payload (paper Fig. 2/6)")

    # Fig. 3: drag-coefficient estimation errors of agent 1
    fig, axes = plt.subplots(1, 1, figsize=(7, 3.2))
    for j, c in enumerate(ax_names):
        axes.plot(t, tv["C"][0, j] - df[f"agent[1].C_hat.{c}"], label=f"$\\tilde C_1^{c}$")
    axes.set_ylabel("$C_1 - \\hat C_1$ [kg/m]")
    finish(fig, axes, "drag_error.png", "Drag-coefficient estimation errors, agent 1 (paper Fig. 3)")

    # Fig. 4 / 7: payload disturbance and mass estimation errors
    fig, axes = plt.subplots(2, 1, figsize=(7, 4.8), sharex=True)
    for j, c in enumerate(ax_names):
        axes[0].plot(t, tv["F_d"][j] - df[f"payload.F_d_hat.{c}"], label=f"$\\tilde F_d^{c}$")
    axes[0].set_ylabel("$F_d - \\hat F_d$ [N]")
    axes[1].plot(t, mass_truth(scn, t) - df["payload.M_hat"], color="C3", label="$\\tilde M_c$")
    axes[1].set_ylabel("$M_c - \\hat M_c$ [kg]")
    finish(fig, axes, "payload_error.png", "Payload disturbance and mass estimation errors (paper Fig. 4/7)")

    # Fig. 5 / 8: contact-force error of agent 1
    fig, axes = plt.subplots(1, 1, figsize=(7, 3.2))
    for j, c in enumerate(ax_names):
        axes.plot(t, df[f"agent[1].f.{c}"] - df[f"agent[1].f_d_hat.{c}"], label=f"$f_1^{c} - \\hat f_1^{{d,{c}}}$")
    axes.set_ylabel("contact-force error [N]")
    lim = np.nanpercentile(np.abs(df[[f"agent[1].f.{c}" for c in ax_names]].to_numpy()
                                  - df[[f"agent[1].f_d_hat.{c}" for c in ax_names]].to_numpy()), 99.5)
    if np.isfinite(lim) and lim > 0:
        axes.set_ylim(-1.2 * lim, 1.2 * lim)
    finish(fig, axes, "contact_force_error.png", "Contact-force error, agent 1 (paper Fig. 5/8)")

    # History stacks: lambda_min
    fig, axes = plt.subplots(1, 1, figsize=(7, 3.2))
    for i in range(1, tv["n"] + 1):
        axes.semilogy(t, np.maximum(df[f"agent[{i}].lambda_min"], 1e-12), lw=1, label=f"agent {i}")
    axes.semilogy(t, np.maximum(df["payload.lambda_min"], 1e-12), "k", lw=1.2, label="payload")
    axes.set_ylabel("$\\lambda_{min}(\\mathscr{G})$")
    finish(fig, axes, "lambda_min.png", "Smallest eigenvalue of the history stacks")

    if "agent[1].roll" in df.columns:  # quadrotor plant: attitudes, rotor speeds, thrust
        n = tv["n"]
        q = scn["quadrotor"]
        fig, axes = plt.subplots(4, 1, figsize=(7, 9), sharex=True)
        for i in range(1, n + 1):
            ls = "-" if i == 1 else "--"
            for a, c in zip(("roll", "pitch", "yaw"), ("C0", "C1", "C2")):
                axes[0].plot(t, np.degrees(df[f"agent[{i}].{a}"]), color=c, ls=ls, lw=1, label=f"{a} {i}")
            axes[3].plot(t, df[f"agent[{i}].thrust"], ls=ls, lw=1, label=f"thrust {i}")
        axes[0].set_ylabel("attitude [deg]")
        for k, i in enumerate((1, n)[: 1 if n == 1 else 2]):
            a = axes[1 + k]
            for j in range(1, 5):
                a.plot(t, df[f"agent[{i}].omega[{j}]"], lw=1, label=f"rotor {j}")
            for lim in (q["omega_min"], q["omega_max"]):
                a.axhline(lim, color="k", lw=0.8, ls="--")
            sat = df[f"agent[{i}].saturated"].to_numpy() > 0.5
            if sat.any():
                a.fill_between(t, 0, 1, where=sat, transform=a.get_xaxis_transform(), color="C3", alpha=0.2,
                               label="saturated")
            a.set_ylabel(f"agent {i} $\\omega_j$ [rad/s]")
        if n == 1:
            axes[2].set_visible(False)
        axes[3].set_ylabel("thrust $T_i$ [N]")
        finish(fig, axes, "attitude_rotors.png", "Quadrotor attitudes, rotor speeds and thrust")
    return paths


def _load(run):
    import pandas as pd

    from .scenario import load_scenario
    from .summary import truth_vectors

    run = Path(run)
    scn = load_scenario(run / "scenario.toml")
    return scn, pd.read_csv(run / "log.csv"), truth_vectors(scn)


def plot_cl_comparison(run_on, run_off, out_png) -> Path:
    """Parameter errors of the same run with and without concurrent learning (the paper's claim)."""
    plt = _pyplot()

    fig, axes = plt.subplots(3, 1, figsize=(7.5, 7.5), sharex=True)
    for run, ls, label in ((run_on, "-", "CL on"), (run_off, "--", "CL off")):
        scn, df, tv = _load(run)
        t = df["time"]
        for j, c in enumerate("xyz"):
            axes[0].plot(t, (df[f"agent[1].C_hat.{c}"] - tv["C"][0, j]) / tv["C"][0, j], ls=ls, color=f"C{j}",
                         label=f"$\\hat C_1^{c}$, {label}")
        for j, c in enumerate("xy"):
            axes[1].plot(t, (df[f"payload.F_d_hat.{c}"] - tv["F_d"][j]) / tv["F_d"][j], ls=ls, color=f"C{j}",
                         label=f"$\\hat F_d^{c}$, {label}")
        axes[2].plot(t, (df["payload.M_hat"] - tv["M"]) / tv["M"], ls=ls, color="C3", label=f"$\\hat M_c$, {label}")
    axes[0].set_ylabel("drag: relative error")
    axes[1].set_ylabel("disturbance: relative error")
    axes[2].set_ylabel("mass: relative error")
    for a in axes:
        a.axhline(0, color="k", lw=0.5)
        a.set_ylim(-1.3, 1.3)
    return _save(plt, fig, axes, "Parameter convergence without persistent excitation: concurrent learning on vs off\n"
                 "paper-example-1 vs paper-example-1-no-cl (same run, cl_enabled = false)", out_png,
                 legend={"fontsize": 7, "ncol": 2, "loc": "best"})


def plot_excitation(run_dither, run_none, out_png) -> Path:
    """C_hat^z with and without the z dither, and what the dither costs in contact-force error."""
    plt = _pyplot()

    fig, axes = plt.subplots(3, 1, figsize=(7.5, 7), sharex=True)
    for run, ls, label in ((run_dither, "-", "with z dither"), (run_none, "--", "no excitation")):
        scn, df, tv = _load(run)
        t = df["time"]
        axes[0].plot(t, df["v_d.z"], ls=ls, label=f"$v^d_z$, {label}")
        axes[1].plot(t, (df["agent[1].C_hat.z"] - tv["C"][0, 2]) / tv["C"][0, 2], ls=ls, label=label)
        e = np.linalg.norm(df[[f"agent[1].f.{c}" for c in "xyz"]].to_numpy()
                           - df[[f"agent[1].f_d_hat.{c}" for c in "xyz"]].to_numpy(), axis=1)
        axes[2].semilogy(t, np.maximum(e, 1e-6), ls=ls, label=label)
    axes[0].set_ylabel("$v^d_z$ [m/s]")
    axes[1].set_ylabel("$(\\hat C_1^z - C_1^z)/C_1^z$")
    axes[2].set_ylabel("$\\|f_1 - \\hat f_1^d\\|$ [N]")
    return _save(plt, fig, axes, "z-drag identifiability with the payload estimate initialised at the truth\n"
                 "excitation-dither vs excitation-none", out_png)
