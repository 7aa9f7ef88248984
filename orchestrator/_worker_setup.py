"""Dask worker preload for the local cluster of `coopcl sweep`.

Ctrl-C on a terminal reaches every process of the foreground group. The study's
client handles it (keeps finished runs, stops the cluster); the local workers
ignore it, so that they do not die mid-run printing tracebacks before the
client closes them.
"""
import signal


def dask_setup(worker) -> None:  # called by distributed in the worker process
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: nothing to do
        pass
