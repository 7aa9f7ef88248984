"""The ``coopcl`` command's entry point: what the process needs set before numpy is imported, then the CLI.

numpy's OpenBLAS starts one thread per core when numpy is imported, and those threads spin for a while
waiting for work: a 10-ms run spent about 110 ms of CPU on another core for them (bench/README.md), and a
batch of runs started side by side multiplies that by the cores. The matrices of a run are 3 x 3 to
3N x 3N, far below what BLAS threads pay for, so the command runs BLAS on one thread, as Dask's workers do
(their nanny sets the same variables), unless the user has chosen a thread count: OpenBLAS reads
``OPENBLAS_NUM_THREADS``, then ``GOTO_NUM_THREADS``, then ``OMP_NUM_THREADS``. Only the command does this;
``import coopcl`` leaves a Python session's environment alone.
"""
from __future__ import annotations

import os
from collections.abc import MutableMapping

BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")


def prepare_environment(environ: MutableMapping[str, str] = os.environ) -> None:
    """One BLAS thread, unless ``environ`` already sets a thread count OpenBLAS reads."""
    if not any(name in environ for name in BLAS_THREAD_VARIABLES):
        environ["OPENBLAS_NUM_THREADS"] = "1"


def main() -> None:
    prepare_environment()
    from coopcl.orchestrator.cli import console_main

    console_main()
