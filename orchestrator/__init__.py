"""The co-simulation master of coopcl and its command line (``coopcl``); ``import coopcl`` is the Python API."""
from __future__ import annotations

import functools
import os
import re
import sys


@functools.lru_cache(maxsize=None)  # read once per process
def installed_version() -> str:
    """coopcl's version from the installed package's metadata (``coopcl --version``, ``coopcl.__version__``);
    "0+unknown" in a source tree that is not installed."""
    return distribution_version("coopcl") or "0+unknown"


@functools.lru_cache(maxsize=None)
def distribution_version(name: str) -> str | None:
    """The installed version of the distribution ``name``, the one ``importlib.metadata.version`` gives (None
    where it raises): the ``Version`` line of the first ``NAME-*.dist-info/METADATA`` along ``sys.path``.

    ``importlib.metadata`` costs more to import (email, csv, zipfile, ...) than the rest of a short run's
    provenance, and parses each METADATA whole; this reads the header only. Anything else along the path
    that ``importlib.metadata`` would also consider (an ``.egg-info``, a zip archive, a METADATA without a
    Version line) is left to ``importlib.metadata`` itself, so the answer is the same (tests/test_startup.py)."""
    norm = _normalised(name)
    for entry in sys.path:
        folder = entry or "."
        if os.path.isfile(folder):  # a zip archive on the path
            return _metadata_version(name)
        found = _distributions(folder).get(norm)
        if found is None:
            continue
        if len(found) == 1 and found[0].lower().endswith(".dist-info"):
            version = _version_line(os.path.join(folder, found[0], "METADATA"))
            return version if version is not None else _metadata_version(name)
        if found:  # an egg, or more than one candidate in one folder: importlib.metadata's own rules decide
            return _metadata_version(name)
    return _metadata_version(name)


@functools.lru_cache(maxsize=None)
def _distributions(folder: str) -> dict[str, list[str]]:
    """The metadata folders (and eggs) in one folder of ``sys.path``, by normalised distribution name."""
    out: dict[str, list[str]] = {}
    try:
        names = os.listdir(folder)
    except OSError:
        return out
    for n in names:
        if n.lower().endswith((".dist-info", ".egg-info", ".egg")):
            out.setdefault(_normalised(n.rsplit(".", 1)[0].split("-", 1)[0]), []).append(n)
    return out


def _normalised(name: str) -> str:
    return re.sub(r"[-_.]+", "_", name).lower()


def _version_line(path: str) -> str | None:
    """The ``Version:`` field of a core-metadata file's header (None if it has none or cannot be read)."""
    try:
        with open(path, encoding="utf-8") as fh:
            for line in fh:
                if not line.strip():
                    break  # the end of the header: the description follows
                key, sep, value = line.partition(":")
                if sep and key.strip().lower() == "version":
                    return value.strip()
    except (OSError, UnicodeDecodeError):
        return None
    return None


def _metadata_version(name: str) -> str | None:
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:  # PackageNotFoundError, or metadata that cannot be read
        return None
