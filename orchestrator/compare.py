"""Compare two run logs signal by signal, aligned on time.

``B`` is interpolated linearly onto ``A``'s time grid where the grids differ
(only inside ``B``'s time span). A signal passes when, at every compared time,
|a - b| <= atol + rtol * scale, where ``scale`` is the largest |a| of that
signal over the run: a relative band on the signal's own size, so that a signal
crossing zero is not held to an impossible relative bound. Missing columns,
non-monotonic time and NaN are failures, never passes.
"""
from __future__ import annotations

import fnmatch
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["compare_logs", "Deviation", "CompareError"]


class CompareError(Exception):
    """A log cannot be compared (unreadable, no time column, non-monotonic time)."""


@dataclass
class Deviation:
    signal: str
    max_abs: float
    at_time: float
    allowed: float
    ok: bool
    reason: str = ""


def _read(path: Path) -> tuple[list[str], np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise CompareError(f"{path}: no such file")
    with open(path) as fh:
        header = fh.readline().strip().split(",")
    if not header or header[0] != "time":
        raise CompareError(f"{path}: first column must be 'time'")
    try:
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as exc:
        raise CompareError(f"{path}: malformed CSV ({exc})") from None
    if data.shape[0] and np.any(np.diff(data[:, 0]) <= 0):
        raise CompareError(f"{path}: time is not strictly increasing")
    if np.isnan(data[:, 0]).any():
        raise CompareError(f"{path}: NaN in time")
    return header, data


def compare_logs(a_path, b_path, rtol: float = 1e-6, atol: float = 1e-12,
                 signals: str | None = None) -> list[Deviation]:
    ha, a = _read(a_path)
    hb, b = _read(b_path)
    ia = {n: j for j, n in enumerate(ha)}
    ib = {n: j for j, n in enumerate(hb)}
    names = [n for n in ha[1:] if signals is None or any(fnmatch.fnmatchcase(n, p) for p in signals.split(","))]
    if signals is not None:
        names += [n for n in hb[1:] if n not in ia and any(fnmatch.fnmatchcase(n, p) for p in signals.split(","))]
    ta, tb = a[:, 0], b[:, 0]
    same_grid = len(ta) == len(tb) and np.array_equal(ta, tb)
    if same_grid:
        sel = np.ones(len(ta), dtype=bool)
    else:
        sel = (ta >= tb[0] - 1e-12) & (ta <= tb[-1] + 1e-12)
        if not sel.any():
            raise CompareError(f"{a_path} and {b_path}: time ranges do not overlap")
    out = []
    for n in names:
        if n not in ia or n not in ib:
            where = b_path if n not in ib else a_path
            out.append(Deviation(n, float("nan"), float("nan"), 0.0, False, f"missing in {where}"))
            continue
        va = a[sel, ia[n]]
        vb = b[:, ib[n]] if same_grid else np.interp(ta[sel], tb, b[:, ib[n]])
        if np.isnan(va).any() or np.isnan(vb).any():
            out.append(Deviation(n, float("nan"), float("nan"), 0.0, False, "NaN in the data"))
            continue
        diff = np.abs(va - vb)
        j = int(np.argmax(diff)) if diff.size else 0
        scale = float(np.max(np.abs(va))) if va.size else 0.0
        allowed = atol + rtol * scale
        dmax = float(diff[j]) if diff.size else 0.0
        out.append(Deviation(n, dmax, float(ta[sel][j]) if diff.size else float("nan"), allowed,
                             bool(dmax <= allowed)))
    return out
