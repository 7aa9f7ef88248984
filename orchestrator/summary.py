"""Score a run against the plant's truth: final errors and times to converge.

Everything is computed from ``log.csv`` and the resolved scenario (which holds
the truth), so any log, including a committed reference, can be re-scored.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from controller_fmu.core import ControllerConfig

__all__ = ["summarise", "truth_vectors", "settling_time", "mass_truth"]

VEL_TOL = 1e-2  # m/s, the paper-claim threshold of issue 2
REL_TOL = 0.01  # 1 % for the estimates


def truth_vectors(scn: dict) -> dict:
    n = len(scn["agents"])
    F_d = np.array(scn["payload"]["disturbance"])
    M = scn["payload"]["mass"]
    if scn.get("payload_change", {}).get("mass") is not None:
        M = scn["payload_change"]["mass"]  # the truth at the end of the run
    g = scn["gravity"]
    planar = scn["dimension"] == 2
    F_c = F_d + (np.zeros(3) if planar else np.array([0.0, 0.0, M * g]))  # eq. (9)
    if planar:
        F_c[2] = 0.0
    return {"F_d": F_d, "M": M, "C": np.array([a["drag"] for a in scn["agents"]]), "f_d": F_c / n, "n": n}


def mass_truth(scn: dict, t: np.ndarray) -> np.ndarray:
    """The true payload mass at each time (it may change once: [payload_change])."""
    M_t = np.full(len(t), float(scn["payload"]["mass"]))
    pc = scn.get("payload_change", {})
    if pc.get("time") is not None:
        M_t[np.asarray(t) >= pc["time"]] = pc["mass"]
    return M_t


def settling_time(t: np.ndarray, err: np.ndarray, tol: float) -> float | None:
    """The first logged time after which |err| stays <= tol to the end (None: never)."""
    if len(t) == 0:
        return None
    bad = np.flatnonzero(~(np.abs(err) <= tol))
    if bad.size == 0:
        return float(t[0])
    if bad[-1] == len(t) - 1:
        return None
    return float(t[bad[-1] + 1])


def summarise(scn: dict, log_path: str | Path, cfg: ControllerConfig | None = None) -> dict:
    log_path = Path(log_path)
    with open(log_path) as fh:
        header = fh.readline().strip().split(",")
    try:
        data = np.loadtxt(log_path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError:
        data = np.zeros((0, len(header)))
    col = {name: j for j, name in enumerate(header)}
    if data.shape[0] == 0:
        return {"rows": 0}
    tv = truth_vectors(scn)
    n = tv["n"]
    t = data[:, col["time"]]
    dims = 2 if scn["dimension"] == 2 else 3
    ax = "xyz"[:dims]
    V = lambda prefix: np.stack([data[:, col[f"{prefix}.{c}"]] for c in "xyz"], axis=1)  # noqa: E731
    vd = V("v_d")
    out: dict = {"rows": int(data.shape[0]), "t_final": float(t[-1]), "tolerances": {
        "velocity_m_per_s": VEL_TOL, "estimate_relative": REL_TOL}}
    vel = {}
    for i in range(1, n + 1):
        e = np.linalg.norm((V(f"agent[{i}].vel") - vd)[:, :dims], axis=1)
        vel[f"agent[{i}]"] = {"final": float(e[-1]), "t_converge": settling_time(t, e, VEL_TOL)}
    e = np.linalg.norm((V("payload.vel") - vd)[:, :dims], axis=1)
    vel["payload"] = {"final": float(e[-1]), "t_converge": settling_time(t, e, VEL_TOL)}
    out["velocity_error"] = vel
    drag = {}
    for i in range(1, n + 1):
        C_hat = V(f"agent[{i}].C_hat")
        for j, c in enumerate(ax):
            truth = tv["C"][i - 1, j]
            err = C_hat[:, j] - truth
            rel = err / truth if truth != 0 else err
            drag[f"agent[{i}].{c}"] = {"truth": float(truth), "final": float(C_hat[-1, j]),
                                       "rel_error": float(rel[-1]) if truth != 0 else None,
                                       "abs_error": float(err[-1]),
                                       "t_1pct": settling_time(t, rel, REL_TOL) if truth != 0 else None}
    out["drag"] = drag
    pay = {}
    Fd_hat = V("payload.F_d_hat")
    for j, c in enumerate(ax):
        truth = tv["F_d"][j]
        err = Fd_hat[:, j] - truth
        entry = {"truth": float(truth), "final": float(Fd_hat[-1, j]), "abs_error": float(err[-1])}
        if truth != 0:
            entry["rel_error"] = float(err[-1] / truth)
            entry["t_1pct"] = settling_time(t, err / truth, REL_TOL)
        pay[f"F_d.{c}"] = entry
    M_hat = data[:, col["payload.M_hat"]]
    pc = scn.get("payload_change", {})
    M_t = mass_truth(scn, t)
    rel = (M_hat - M_t) / M_t
    pay["M"] = {"truth": float(tv["M"]), "final": float(M_hat[-1]), "rel_error": float(rel[-1]),
                "t_1pct": settling_time(t, rel, REL_TOL)}
    out["payload"] = pay
    if pc.get("time") is not None:
        after = t >= pc["time"]
        t_re = settling_time(t[after], rel[after], REL_TOL)
        out["payload_change"] = {"time": pc["time"], "mass_before": scn["payload"]["mass"], "mass_after": pc["mass"],
                                 "t_reconverge_1pct": t_re,
                                 "reconverge_after_s": None if t_re is None else t_re - pc["time"]}

    force = {}
    for i in range(1, n + 1):
        f = V(f"agent[{i}].f")[:, :dims]
        fdh = V(f"agent[{i}].f_d_hat")[:, :dims]
        e_set = np.linalg.norm(f - fdh, axis=1)
        e_true = np.linalg.norm(f - tv["f_d"][None, :dims], axis=1)
        force[f"agent[{i}]"] = {"final_vs_setpoint": float(e_set[-1]), "final_vs_true_setpoint": float(e_true[-1]),
                                "t_converge_0.05N": settling_time(t, e_set, 0.05)}
    out["contact_force_error"] = force
    cl = data[:, col["cl_active"]]
    on = np.flatnonzero(cl > 0.5)
    out["cl_on_at"] = float(t[on[0]]) if on.size else None
    return out
