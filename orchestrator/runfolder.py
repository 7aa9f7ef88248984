"""Run and study folders that cannot mix, and runs that replace a folder's content only when they are done.

A folder given as ``--out`` must be a folder (or not exist yet) on a real file system, not
a file, not a dangling symbolic link and not in a pseudo-file system such as /proc or /sys.
While a run (or a study) writes into it, it holds an exclusive lock (``filelock`` on
``.coopcl.lock`` in the folder, which names the holder: pid, host, start time); a second run
into the same folder is refused at once, naming the holder. The lock goes when the process
ends, however it ends (the operating system drops it), so a crash never leaves a folder
locked; the file itself is removed on a normal exit.

A run is a transaction (:class:`RunTransaction`, git's and SQLite's rule: a failed operation
leaves the previous state intact): it writes into a fresh staging folder and replaces what a
previous run wrote (``RUN_FILES``, ``FIGURE_FILES``, and only those: a user's own files stay)
when it has a result: completed, diverged, failed or interrupted, its status in summary.json.
A run refused, or one that cannot start (an FMU that does not load), or whose writes fail,
leaves the folder byte for byte as it was. A completed or diverged run of another scenario is
not replaced without ``overwrite`` (:func:`check_replaceable`). A folder that holds a
``log.csv`` or ``summary.json`` but no ``scenario.toml`` (which every run writes) was not
written by coopcl and is refused.

Every problem is a :class:`RunFolderError` (a :class:`ScenarioError`: one line, exit 2).
This module knows nothing about what a run computes.
"""
from __future__ import annotations

import datetime
import json
import os
import platform
import shutil
import sys
from pathlib import Path

from .scenario import ScenarioError

__all__ = ["RunFolderError", "FolderLock", "RunTransaction", "check_out_dir", "check_replaceable", "run_status",
           "RUN_FILES", "FIGURE_FILES", "LOCK_NAME", "write_text_whole"]

LOCK_NAME = ".coopcl.lock"
# Everything a run writes into its folder (plots.plot_run writes FIGURE_FILES; a test checks the list).
RUN_FILES = ("scenario.toml", "fmu.json", "log.csv", "summary.json")
FIGURE_FILES = ("velocity.png", "drag_error.png", "payload_error.png", "contact_force.png", "contact_force_error.png",
                "contact_force_error_setpoint.png", "lambda_min.png", "paths.png", "attitude_rotors.png",
                "animation.mp4", "animation.gif")  # coopcl animate's default video of the folder's run
# File systems that are not storage: writing a run there fails half-way or writes into the kernel.
PSEUDO_FS = frozenset({"proc", "sysfs", "devtmpfs", "devpts", "cgroup", "cgroup2", "debugfs", "tracefs",
                       "securityfs", "pstore", "bpf", "configfs", "fusectl", "mqueue", "efivarfs", "binfmt_misc",
                       "autofs", "rpc_pipefs", "nsfs"})
PSEUDO_ROOTS = ("/proc", "/sys")


class RunFolderError(ScenarioError):
    """An --out folder cannot be used: one line naming the folder and the reason (exit 2)."""


def _mount_fstype(path: str) -> str | None:
    """The file system type of the mount holding ``path`` (Linux), or None when unknown."""
    try:
        with open("/proc/self/mountinfo") as fh:
            lines = fh.read().splitlines()
    except OSError:
        return None
    best, fstype = "", None
    for line in lines:
        head, sep, tail = line.partition(" - ")
        fields = head.split()
        if not sep or len(fields) < 5 or not tail:
            continue
        mnt = fields[4].encode().decode("unicode_escape")  # \040 for a space, as the kernel writes it
        if (path == mnt or path.startswith(mnt.rstrip("/") + "/")) and len(mnt) >= len(best):
            best, fstype = mnt, tail.split()[0]
    return fstype


def check_out_dir(out_dir: str | Path, what: str = "run folder") -> Path:
    """Refuse an --out that cannot hold a run: empty, a file, or in a pseudo-file system.

    Returns the folder as a Path. Creates nothing.
    """
    s = str(out_dir)
    if not s.strip():
        raise RunFolderError(f"--out: an empty path is not a {what}")
    path = Path(s)
    if os.path.islink(s) and not os.path.exists(s):
        raise RunFolderError(f"{s}: is a symbolic link to {os.readlink(s)}, which does not exist; not a {what}")
    real = os.path.realpath(s)
    fstype = _mount_fstype(real)
    if any(real == r or real.startswith(r + "/") for r in PSEUDO_ROOTS) or fstype in PSEUDO_FS:
        raise RunFolderError(f"{s}: is in a pseudo-file system ({fstype or real.split('/')[1]}), not storage for a "
                             f"{what}")
    # The nearest existing ancestor must be a folder: "a file/x" is refused here, not by mkdir's traceback.
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        where = "is a file" if probe == path else f"cannot be created: {probe} is a file"
        raise RunFolderError(f"{s}: {where}, not a {what}")
    return path


_HELD: set = set()


class FolderLock:
    """An exclusive lock on a folder, held from ``acquire`` to ``release`` (or the process's end).

    ``filelock`` on ``FOLDER/.coopcl.lock`` (``flock`` on POSIX, ``msvcrt.locking`` on Windows);
    the file holds the holder's pid, host and start time, for the message that refuses the next
    one. Creates the folder if needed (``created``: the folders it made, deepest first).
    """

    def __init__(self, folder: str | Path, what: str = "run"):
        self.folder = Path(folder)  # as given, for messages
        self.what = what
        self.path = Path(os.path.abspath(self.folder / LOCK_NAME))  # what the process's working folder does not move
        self.created: list[Path] = []
        self._lock = None

    def acquire(self) -> FolderLock:
        import filelock

        p = Path(os.path.abspath(self.folder))
        created = []
        while not os.path.lexists(p) and p != p.parent:
            created.append(p)
            p = p.parent
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RunFolderError(f"{self.folder}: cannot create the folder ({exc.strerror})") from None
        self.created = created
        for _attempt in range(100):
            lock = filelock.FileLock(str(self.path), timeout=0)
            try:
                lock.acquire()
            except filelock.Timeout:
                self._forget_created()
                holder = _read_holder(self.path)
                raise RunFolderError(f"{self.folder}: in use by another coopcl {holder or 'process'}; wait for "
                                     f"it to finish or choose another --out") from None
            except OSError as exc:
                self._forget_created()
                raise RunFolderError(f"{self.folder}: cannot lock the folder ({exc.strerror or exc})") from None
            # The previous holder removes the file while it still holds it (release): a lock won on the
            # file it removed is a lock nobody else will see. Start again on the file now at the path.
            if self.path.is_file():
                break
            lock.release()
        else:
            raise RunFolderError(f"{self.folder}: cannot lock the folder (its lock file keeps disappearing)")
        self._lock = lock
        _HELD.add(self)  # held until release or the process's end, even by a caller that drops the object
        started = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
        try:
            with open(self.path, "r+") as fh:  # under the lock: nobody else writes it
                fh.truncate(0)
                fh.write(f"{self.what} (pid {os.getpid()} on {platform.node()}, started {started})\n")
        except OSError:  # a platform whose lock forbids a second handle: the lock still holds, unnamed
            pass
        return self

    def _forget_created(self) -> None:
        """Remove the folders acquire made for a lock it did not get (empty ones only)."""
        for folder in self.created:
            try:
                folder.rmdir()
            except OSError:
                break
        self.created = []

    def release(self) -> None:
        if self._lock is None:
            return
        try:
            self.path.unlink(missing_ok=True)  # still holding the lock: see acquire's check
        except OSError:
            pass
        self._lock.release()
        self._lock = None
        _HELD.discard(self)

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> bool:
        self.release()
        return False


def write_text_whole(path: Path, text: str) -> None:
    """Write ``path`` so that it is whole whenever it exists: the text goes to ``NAME.part`` beside it, renamed
    over it once written (a write that fails leaves the previous file as it was)."""
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(text)
    os.replace(tmp, path)


def _read_holder(path: Path) -> str:
    try:
        with open(path, "rb") as fh:
            return fh.read(200).decode(errors="replace").strip()
    except OSError:
        return ""


def _ours(name: str) -> bool:
    """A file a run writes (or its .part), or the lock: what a new run's result replaces."""
    base = name[:-5] if name.endswith(".part") else name
    return base in RUN_FILES or base in FIGURE_FILES or name == LOCK_NAME


def check_replaceable(folder: str | Path, scenario_text: str, overwrite: bool = False,
                      label: str | None = None) -> None:
    """Refuse (RunFolderError) a folder a run of the scenario ``scenario_text`` must not replace.

    Refused: a study folder; a log.csv or summary.json with no scenario.toml beside it (not written by
    a coopcl run); a folder where a run writes a file; and, unless ``overwrite``, a completed or
    diverged run (a result) of another scenario: its scenario.toml is not ``scenario_text``. A run of
    the same scenario, an interrupted or failed one, or a folder without a run is replaced.
    """
    folder = Path(folder)
    name = label or str(folder)
    present = {p.name for p in folder.iterdir()} if folder.is_dir() else set()
    if "study.toml" in present or "study.csv" in present:
        raise RunFolderError(f"{name}: holds a study (study.toml, study.csv); a run needs a folder of its own")
    foreign = [f for f in ("log.csv", "summary.json") if f in present]
    if foreign and "scenario.toml" not in present:
        raise RunFolderError(f"{name}: holds {' and '.join(foreign)} but no scenario.toml: not a coopcl run "
                             f"folder, so nothing in it is replaced; choose another --out")
    for f in sorted(n for n in present if _ours(n) and n != LOCK_NAME):
        if (folder / f).is_dir() and not (folder / f).is_symlink():
            raise RunFolderError(f"{name}: {f} is a folder; a run writes a file of that name")
    if overwrite or "scenario.toml" not in present:
        return
    status = run_status(folder)
    if status not in ("completed", "diverged"):
        return
    try:
        old = (folder / "scenario.toml").read_text()
    except (OSError, UnicodeDecodeError):
        old = None
    if old == scenario_text:
        return
    raise RunFolderError(f"{name}: holds a {status} run of another scenario ({_differs(old, scenario_text)}); "
                         f"--overwrite replaces it, --out chooses another folder")


def run_status(folder: Path) -> str | None:
    """The status summary.json of a run folder gives, or None (no summary, or not one)."""
    try:
        s = json.loads((Path(folder) / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return s.get("status") if isinstance(s, dict) and isinstance(s.get("status"), str) else None


def _differs(old: str | None, new: str) -> str:
    """Which keys of two scenario.toml texts differ, for a message: 'payload.mass, duration differ'."""
    import tomllib

    if old is None:
        return "its scenario.toml cannot be read"
    try:
        a, b = _flat(tomllib.loads(old)), _flat(tomllib.loads(new))
    except tomllib.TOMLDecodeError:
        return "its scenario.toml is not valid TOML"
    keys = sorted(k for k in {*a, *b} if a.get(k, a) != b.get(k, b))
    if not keys:
        return "its scenario.toml is written differently"
    shown = ", ".join(keys[:3]) + (f" and {len(keys) - 3} more" if len(keys) > 3 else "")
    return f"{shown} differ{'s' if len(keys) == 1 else ''}"


def _flat(doc, prefix: str = "") -> dict:
    out = {}
    for k, v in doc.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for i, x in enumerate(v, start=1):
                out.update(_flat(x, f"{key}[{i}]."))
        else:
            out[key] = v
    return out


STAGING_TAG = ".coopcl-staging-"


class RunTransaction:
    """A run's writes as one transaction on its folder: staged beside it, swapped in whole at the end.

    ``begin`` locks ``--out`` (made if missing), refuses what :func:`check_replaceable` refuses,
    removes what a killed run left behind, and makes a fresh staging folder for the run to write
    into: beside the folder (same file system) when the folder holds nothing but a run's files, so
    that ``commit`` swaps the two folders in one ``rename`` (``renameat2(RENAME_EXCHANGE)`` on Linux;
    elsewhere two renames, the old folder kept until the new one is in place); inside it, hidden,
    when it also holds a user's own files (or is the working folder or a mount point), and then
    ``commit`` moves the previous run's files out and the new ones in, one rename each. ``abort``
    (an exception before ``commit``: a run that could not start, a write that failed, an interrupt
    before the loop) removes the staging folder: the folder is exactly as it was, the lock gone,
    and a folder that the lock made is removed again. Signals wait for the end of ``commit``.
    """

    def __init__(self, out: str | Path, what: str, scenario_text: str, overwrite: bool = False):
        self.given = Path(out)
        self.out = Path(os.path.realpath(out))
        self.what = what
        self.scenario_text = scenario_text
        self.overwrite = overwrite
        self.lock = FolderLock(self.given, what)
        self.staging: Path | None = None
        self.swap = False

    def __enter__(self) -> RunTransaction:
        self.lock.acquire()
        try:
            self.out = Path(os.path.realpath(self.given))
            check_replaceable(self.out, self.scenario_text, self.overwrite, str(self.given))
            self._recover()
            self.swap = self._can_swap()
            tag = f"{STAGING_TAG}{os.getpid()}-{os.urandom(4).hex()}"
            self.staging = (self.out.with_name(f".{self.out.name}{tag}") if self.swap else self.out / tag)
            self.staging.mkdir()
        except BaseException:
            self._release()
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self.staging is not None:  # not committed
            shutil.rmtree(self.staging, ignore_errors=True)
            self.staging = None
        self._release()
        return False

    def _release(self) -> None:
        self.lock.release()
        self.lock._forget_created()

    def _can_swap(self) -> bool:
        if any(not _ours(p.name) for p in self.out.iterdir()):
            return False
        try:
            if os.path.samefile(self.out, os.getcwd()):
                return False
            return os.stat(self.out).st_dev == os.stat(self.out.parent).st_dev and self.out.parent != self.out
        except OSError:
            return False

    def _recover(self) -> None:
        """What a killed run left: its staging folder (inside, or beside: then with anything not a run's
        moved back into the folder, should it have died in the middle of a commit)."""
        for stale in self.out.glob(f"{STAGING_TAG}*"):
            shutil.rmtree(stale, ignore_errors=True)
        for stale in self.out.parent.glob(f".{self.out.name}{STAGING_TAG}*"):
            for entry in list(stale.iterdir()) if stale.is_dir() else []:
                if not _ours(entry.name) and not os.path.lexists(self.out / entry.name):
                    try:
                        os.rename(entry, self.out / entry.name)
                    except OSError:
                        pass
            shutil.rmtree(stale, ignore_errors=True)

    def commit(self, keep_figures: bool = False) -> None:
        """Replace the folder's previous run by the staged one. ``keep_figures``: the previous run's figures
        and video stay (the caller knows they show the same log)."""
        staged = self.staging
        with _signals_deferred():
            for f in FIGURE_FILES:
                if not (self.out / f).is_file() or (staged / f).exists():
                    continue
                if keep_figures and self.swap:
                    _link_or_copy(self.out / f, staged / f)
                elif not keep_figures and not self.swap:
                    (self.out / f).unlink()  # a figure of a log that is no longer there
            if self.swap:
                _exchange(staged, self.out)  # staged now holds the previous run, and the lock file we hold
                self.staging = None
                self.lock.path = staged / LOCK_NAME  # not the new folder's: another run may lock that one now
                shutil.rmtree(staged, ignore_errors=True)
            else:
                for p in sorted(self.out.iterdir()):
                    if p.name.endswith(".part") and _ours(p.name):
                        p.unlink()
                for p in sorted(staged.iterdir(), key=lambda p: p.name == "summary.json"):  # summary.json last
                    os.replace(p, self.out / p.name)
                self.staging = None
                shutil.rmtree(staged, ignore_errors=True)


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _exchange(a: Path, b: Path) -> None:
    """Swap two folders: one atomic rename where the platform has one (Linux's RENAME_EXCHANGE), else
    b to a name of its own, a to b, that name to a: b exists under its name at every moment but one."""
    if _renameat2(a, b):
        return
    aside = b.with_name(b.name + STAGING_TAG + "old-" + os.urandom(4).hex())
    os.rename(b, aside)
    try:
        os.rename(a, b)
    except OSError:
        os.rename(aside, b)
        raise
    os.rename(aside, a)


def _renameat2(a: Path, b: Path) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):  # a libc without it (glibc < 2.28, musl)
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    return fn(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0


class _signals_deferred:
    """SIGINT and SIGTERM wait until the block is done, then act as they would have (main thread only)."""

    def __enter__(self):
        import signal

        self._got, self._old = [], {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, lambda signum, frame: self._got.append(signum))
            except (ValueError, OSError):  # not the main thread
                pass
        return self

    def __exit__(self, *exc) -> bool:
        import signal

        for sig, old in self._old.items():
            signal.signal(sig, old)
        if self._got:
            old = self._old.get(self._got[0])
            if callable(old):
                old(self._got[0], None)
            elif old != signal.SIG_IGN:
                raise KeyboardInterrupt
        return False
