"""The native controller FMUs (FMI 2.0 and 3.0) as products: self-describing and valid, native code
that needs nothing but libc and libm, sources that build the same controller, states, several
instances per process, and the same bytes in every master: coopcl's own, fmpy's, libcosim's and a
C program with no Python in the process."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, excited_inputs
from coopcl.controller_fmu import parameters as P
from coopcl.controller_fmu.build import CFLAGS, UNITS, cached_fmu
from coopcl.controller_fmu.core import ControllerConfig, parameter_vector, signal_names
from coopcl.controller_fmu.native import NativeController
from coopcl.orchestrator.controllers import ControllerError, FmuController
from coopcl.orchestrator.master import run_scenario

H = 1e-3


@pytest.fixture(scope="session")
def fmu1(fmu_cache):
    return cached_fmu(1)


@pytest.fixture(scope="session")
def fmu2_v3(fmu_cache):
    return cached_fmu(2, fmi_version=3)


# ------------------------------------------------------------------ self-describing, valid

# N = 32 (its build and its 1200-odd variables validated, 10-20 s each) in the slow tier; N = 1, 2, 5 here
@pytest.mark.parametrize("n, version", [*((n, v) for v in (2, 3) for n in (1, 2, 5)),
                                        *(pytest.param(32, v, marks=pytest.mark.slow) for v in (2, 3))])
def test_model_description_is_valid_and_complete(n, version, fmu_cache):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    path = cached_fmu(n, fmi_version=version)
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    assert md.fmiVersion == f"{version}.0" and md.generationTool.startswith("coopcl ")
    assert md.description and "Native code" in md.description and "t + h" in md.description
    cs = md.coSimulation
    assert cs.modelIdentifier == (f"coopcl_controller_n{n}" + ("_fmi3" if version == 3 else ""))
    assert not cs.canHandleVariableCommunicationStepSize
    assert md.defaultExperiment.stepSize == "0.001" or float(md.defaultExperiment.stepSize) == 0.001
    assert cs.canGetAndSetFMUstate and cs.canSerializeFMUstate  # fmpy's names for both versions
    assert {u.name for u in md.unitDefinitions} <= set(UNITS)
    variables = md.modelVariables
    if version == 3:
        assert variables[0].name == "time" and variables[0].causality == "independent"
        assert [v.valueReference for v in variables] == list(range(len(variables)))
    else:  # FMI 2.0: time is implicit (a declared one must have no start, which FMI Library reports)
        assert "time" not in {v.name for v in variables}
        assert [v.valueReference for v in variables] == list(range(1, len(variables) + 1))
    # what tools' default settings need: the whole default experiment (the FMU Compliance Checker steps
    # stopTime / 500), a quantity on every physical variable, a reproducible generation time
    de = md.defaultExperiment
    assert float(de.startTime) == 0.0 and float(de.stopTime) == 500 * H and float(de.stopTime) / 500 == H
    assert all(v.quantity and v.declaredType is not None and v.declaredType.unit == v.unit
               for v in variables if v.unit), [v.name for v in variables if v.unit and not v.quantity]
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", md.generationDateAndTime or "")
    by_name = {v.name: v for v in variables}
    for name, causality, kind, unit, desc in P.signal_table(n):
        v = by_name[name]
        assert v.causality == causality and v.description == desc and (v.unit or "") == unit, name
        assert v.type == ({"Real": "Real", "Boolean": "Boolean"}[kind] if version == 2 else
                          {"Real": "Float64", "Boolean": "Boolean"}[kind]), name
        if causality == "output":
            assert v.variability == "discrete" and v.initial == "exact", name
    assert by_name["cl_active"].type == "Boolean"
    outputs = [u for u in md.outputs]
    assert [u.variable.name for u in outputs] == signal_names(n)[1]
    assert all(u.dependencies == [] for u in outputs)  # no direct feedthrough: computed in doStep
    defaults = parameter_vector(ControllerConfig(n_agents=n))
    for (name, p, _i, _j), default in zip(P.parameter_names(n), defaults):
        v = by_name[name]
        assert v.causality == "parameter" and v.variability == "fixed" and v.description, name
        start = {"true": 1.0, "false": 0.0}.get(str(v.start), None)
        assert (float(v.start) if start is None else start) == default, name
        if p.max is not None:
            assert float(v.max) == p.max, name
        if p.min is not None and not p.min_exclusive:
            assert float(v.min) == p.min, name


def _unzip(fmu: Path, dest: Path) -> Path:
    with zipfile.ZipFile(fmu) as z:
        z.extractall(dest)
    return dest


def test_the_binary_needs_nothing_but_libc_and_libm(tmp_path, fmu2):
    d = _unzip(fmu2, tmp_path)
    binary = d / "binaries" / "linux64" / "coopcl_controller_n2.so"
    undefined = subprocess.run(["nm", "-D", "--undefined-only", str(binary)], capture_output=True, text=True,
                               check=True).stdout
    symbols = {line.split()[-1].split("@")[0] for line in undefined.splitlines() if line.strip()}
    assert not any(s.startswith(("Py", "_Py")) for s in symbols)
    libc_libm = {"calloc", "malloc", "realloc", "free", "memcpy", "memset", "memcmp", "strcmp", "strncmp", "snprintf",
                 "vsnprintf", "strtod", "strtol", "strchr", "atoi", "exp", "sqrt", "floor", "fabs", "fmax", "lround",
                 "__cxa_finalize", "__gmon_start__", "_ITM_deregisterTMCloneTable", "_ITM_registerTMCloneTable",
                 "__stack_chk_fail", "__memcpy_chk", "__vsnprintf_chk", "__snprintf_chk"}
    assert symbols <= libc_libm, symbols - libc_libm
    needed = subprocess.run(["readelf", "-d", str(binary)], capture_output=True, text=True, check=True).stdout
    libs = {line.split("[")[1].split("]")[0] for line in needed.splitlines() if "(NEEDED)" in line}
    assert libs <= {"libc.so.6", "libm.so.6"}, libs
    exported = subprocess.run(["nm", "-D", "--defined-only", str(binary)], capture_output=True, text=True,
                              check=True).stdout.split()
    assert "fmi2DoStep" in exported and not any(s.startswith("cl_") for s in exported)  # only the FMI API


@pytest.mark.parametrize("version", [2, 3])
def test_the_sources_build_the_same_controller(tmp_path, version, fmu_cache):
    """sources/ compiled on their own (as sources/README.txt says, with the build description's options)
    give a binary that steps to the same bytes as the shipped one."""
    fmu = cached_fmu(2, fmi_version=version)
    d = _unzip(fmu, tmp_path / "fmu")
    src = d / "sources"
    readme = (src / "README.txt").read_text()
    assert " ".join(CFLAGS[1:4]) in readme and "buildDescription.xml" in readme
    desc = (src / "buildDescription.xml").read_text()
    c_files = [line.split('"')[1] for line in desc.splitlines() if "<SourceFile " in line]
    assert sorted(c_files) == sorted(p.name for p in src.glob("*.c"))
    platform = "linux64" if version == 2 else "x86_64-linux"
    binary = next((d / "binaries" / platform).glob("*.so"))
    rebuilt = tmp_path / "rebuilt.so"
    subprocess.run(["cc", "-shared", "-fPIC", *CFLAGS[1:5], f"-DFMI_VERSION={version}", "-I", str(src), "-o",
                    str(rebuilt), *[str(src / f) for f in c_files], "-lm"], check=True)
    shipped = FmuController(fmu, ControllerConfig(n_agents=2))
    shutil.copy(rebuilt, binary)
    repacked = tmp_path / fmu.name
    with zipfile.ZipFile(repacked, "w") as z:
        for f in sorted(d.rglob("*")):
            if f.is_file():
                z.write(f, f.relative_to(d).as_posix())
    own = FmuController(repacked, ControllerConfig(n_agents=2))
    try:
        for k in range(1500):
            u = excited_inputs(2, k * H)
            assert shipped.step(k * H, H, u).tobytes() == own.step(k * H, H, u).tobytes(), k
    finally:
        shipped.close()
        own.close()


def replay_with_binary(run_dir: Path, binary: Path, work: Path, host=None, folder: str = "linux64") -> float:
    """Paper example 1 as recorded in run_dir, replayed by the C master (``host``: another build of it)
    through the run's FMU with ``binary`` in binaries/<folder>/: the largest |output - log| (0.0:
    bit-identical)."""
    from c_host import replay

    record = json.loads((run_dir / "fmu.json").read_text())
    d = _unzip(Path(record["fmu"]), work)
    name = next((d / "binaries" / "linux64").glob("*.so")).name
    (d / "binaries" / folder).mkdir(parents=True, exist_ok=True)
    shutil.copy(binary, d / "binaries" / folder / name)
    log, ins, outs = _logged(run_dir)
    got = replay(d, log, step=H, parameters=record["parameters"], inputs=ins, outputs=outs, host=host)
    assert len(got) == len(log)
    return max(float(np.max(np.abs(got[n].to_numpy(dtype=float) - log[n].to_numpy(dtype=float)))) for n in outs)


def test_the_documented_command_builds_sources_that_replay_exactly(recorded_example1, tmp_path):
    """The one command of sources/README.txt (and docs/fmu.md), run as it is written in sources/: the binary
    exports only the FMI functions and replays paper example 1 in the C master to the bit."""
    record = json.loads((recorded_example1 / "fmu.json").read_text())
    src = _unzip(Path(record["fmu"]), tmp_path / "fmu") / "sources"
    command = next(line.strip() for line in (src / "README.txt").read_text().splitlines()
                   if line.startswith("    cc "))
    assert "numtext.c" in command and command in (ROOT / "docs" / "fmu.md").read_text()
    subprocess.run(command.split(), cwd=src, check=True, capture_output=True)
    binary = src / command.split("-o ")[1].split()[0]
    exported = subprocess.run(["nm", "-D", "--defined-only", str(binary)], capture_output=True, text=True,
                              check=True).stdout.split()[2::3]
    assert exported and all(s.startswith("fmi2") for s in exported), [s for s in exported if not s.startswith("fmi2")]
    assert replay_with_binary(recorded_example1, binary, tmp_path / "replay") == 0.0


def test_the_hosts_table_names_the_versions_the_suite_runs():
    """docs/fmu.md's table of hosts: the fmpy, libcosimpy and C compiler versions it names are the ones
    installed here, which the suite's replays ran (a new version makes this fail until the table says so)."""
    from importlib.metadata import version

    import fmpy

    text = (ROOT / "docs" / "fmu.md").read_text()
    table = text[text.index("<!-- BEGIN hosts table"):text.index("<!-- END hosts table -->")]
    rows = {r.split("|")[1].strip(): [c.strip() for c in r.split("|")[2:-1]] for r in table.splitlines()
            if r.startswith("| ") and not r.startswith("| host") and not r.startswith("| ---")}
    assert rows["`fmpy.simulate_fmu`"][0] == f"fmpy {fmpy.__version__}"
    lib = next(k for k in rows if k.startswith("libcosim"))
    assert rows[lib][0] == f"libcosimpy {version('libcosimpy')}"
    cc = subprocess.run(["cc", "--version"], capture_output=True, text=True).stdout.split("\n")[0].split()[-1]
    assert all(v[0] == f"gcc {cc}" for k, v in rows.items() if k.startswith("the C master of the tests"))
    assert "Simulink, Dymola, OMEdit, a Windows or macOS host" in rows and "not tested" in rows[
        "Simulink, Dymola, OMEdit, a Windows or macOS host"]
    assert "Simulink" not in text.split("## Hosts tried")[0]  # no claim of a host nobody ran


# ------------------------------------------------------------------ the same bytes everywhere

@pytest.mark.parametrize("version", [2, 3])
def test_fmu_equals_inprocess_bit_for_bit(example1, tmp_path, version, fmu_cache):
    """3 s of paper example 1 logged at every step (3001 controller steps): identical bytes."""
    example1 = example1.replace(duration=3.0)
    fmu = cached_fmu(2, fmi_version=version)
    a = run_scenario(example1, tmp_path / "fmu", controller="fmu", fmu_path=fmu, log_every_step=True)
    b = run_scenario(example1, tmp_path / "inproc", controller="inprocess", log_every_step=True)
    assert a.status == b.status == "completed"
    la, lb = (tmp_path / "fmu" / "log.csv").read_bytes(), (tmp_path / "inproc" / "log.csv").read_bytes()
    assert la.count(b"\n") == 3002
    assert la == lb


def _logged(run_dir: Path):
    from c_host import read_csv_exact

    log = read_csv_exact(run_dir / "log.csv")
    ins, outs = signal_names(2)
    return log, ins, outs


def test_a_c_program_with_no_python_replays_a_recorded_run_exactly(recorded_example1):
    """tests/c_host/fmi2_replay.c: dlopen, the FMI 2.0 calls, inputs from a CSV, outputs to a CSV, and no
    Python in the process (it checks): every output equals the log's, to the bit."""
    from c_host import replay

    record = json.loads((recorded_example1 / "fmu.json").read_text())
    log, ins, outs = _logged(recorded_example1)
    got = replay(record["fmu"], log, step=H, parameters=record["parameters"], inputs=ins, outputs=outs)
    assert len(got) == len(log) == 3001
    for name in outs:
        want = log[name].to_numpy(dtype=float)
        assert np.array_equal(got[name].to_numpy(dtype=float), want), name


def test_fmpy_simulate_fmu_replays_a_recorded_run_exactly(recorded_example1):
    """fmpy's own master with the logged measurements as its input table. fmpy stamps the outputs read
    after doStep(t_k, h) with t_k + h, so its row k + 1 is our row k; the FMU steps on its own t_k = k h,
    so fmpy's time arithmetic leaves no trace."""
    import fmpy

    record = json.loads((recorded_example1 / "fmu.json").read_text())
    log, ins, outs = _logged(recorded_example1)
    t = log["time"].to_numpy()
    table = np.zeros(len(t), dtype=[("time", np.float64)] + [(n, np.float64) for n in ins])
    table["time"] = t
    for n in ins:
        table[n] = log[n].to_numpy(dtype=float)
    steps = len(t) - 1
    res = fmpy.simulate_fmu(record["fmu"], stop_time=steps * H, step_size=H, output_interval=H, input=table,
                            start_values=record["parameters"], output=outs)
    assert len(res) == steps + 1
    for name in outs:
        assert np.array_equal(res[name][1:].astype(float), log[name].to_numpy(dtype=float)[:steps]), name


def test_libcosimpy_replays_a_recorded_run_exactly(recorded_example1):
    """Open Simulation Platform's libcosim (C++) as the master, through examples/replay_libcosimpy.py (the
    hand-over recipe for users of other tools, with nothing of coopcl installed): exactly the log's outputs."""
    pytest.importorskip("libcosimpy", reason="libcosimpy is not installed (it comes with .[test] on Linux x86_64)")
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "replay_libcosimpy.py"), str(recorded_example1),
                        "--tol", "0"], capture_output=True, text=True, cwd=recorded_example1)
    assert r.returncode == 0, r.stdout + r.stderr[-2000:]
    assert "3001 steps of 0.001 s, 26 outputs: max |y - y_log| = 0.000e+00" in r.stdout
    assert "FMI Library" not in r.stdout + r.stderr  # FMI Library finds nothing to report in the model description


@pytest.mark.parametrize("version", [2, 3])
def test_fmpy_simulate_fmu_runs_it(version, fmu_cache):
    """fmpy's master with nothing set: agents at rest, v_d = 0, a weightless payload estimate: F = m g e3."""
    import fmpy

    res = fmpy.simulate_fmu(str(cached_fmu(2, fmi_version=version)), stop_time=0.05,
                            output=["agent[1].F.z", "cl_active"])
    assert len(res) == 51  # the DefaultExperiment's step, 1 ms
    assert res["agent[1].F.z"][0] == 0.0
    np.testing.assert_allclose(res["agent[1].F.z"][1:], 0.75 * 9.81, rtol=1e-15)
    assert not res["cl_active"].any()


# ------------------------------------------------------------------ states, instances

def _run(ctl, n, k0, k1):
    return np.array([ctl.step(k * H, H, excited_inputs(n, k * H)).copy() for k in range(k0, k1)])


@pytest.mark.parametrize("version", [2, 3])
def test_fmu_state_save_restore_replays_identically(version, fmu_cache):
    """Save at t = 3 s, run to 5 s, restore, run to 5 s again: identical outputs; also through the
    serialised bytes into a fresh instance with other parameters; and equal to the C controller in-process."""
    fmu = cached_fmu(2, fmi_version=version)
    names = ("getFMUstate", "setFMUstate", "serializeFMUstate", "deSerializeFMUstate", "freeFMUstate") \
        if version == 2 else ("getFMUState", "setFMUState", "serializeFMUState", "deserializeFMUState",
                              "freeFMUState")
    get, put, ser, deser, free = names
    ctl = FmuController(fmu, ControllerConfig(n_agents=2))
    try:
        _run(ctl, 2, 0, 3000)
        state = getattr(ctl.fmu, get)()
        first = _run(ctl, 2, 3000, 5000)
        assert first[0, -1] == 1.0 and first[0, -2] > 0  # cl_active, payload lambda_min: a full state
        getattr(ctl.fmu, put)(state)
        assert _run(ctl, 2, 3000, 5000).tobytes() == first.tobytes()
        blob = getattr(ctl.fmu, ser)(state)
        getattr(ctl.fmu, free)(state)
    finally:
        ctl.close()
    fresh = FmuController(fmu, ControllerConfig(n_agents=2, K=[10.0, 10.0]), instance_name="fresh")
    try:
        _run(fresh, 2, 0, 10)
        restored = getattr(fresh.fmu, deser)(blob)
        getattr(fresh.fmu, put)(restored)
        third = _run(fresh, 2, 3000, 5000)
        getattr(fresh.fmu, free)(restored)
    finally:
        fresh.close()
    assert third.tobytes() == first.tobytes()
    core = NativeController(2, parameter_vector(ControllerConfig(n_agents=2)))
    _run(core, 2, 0, 3000)
    assert _run(core, 2, 3000, 5000).tobytes() == first.tobytes()


def test_instances_in_one_process_are_independent(fmu2, fmu1, fmu2_v3):
    """Two teams (different parameters, different measurements) of the FMI 2.0 FMU, the FMI 3.0 FMU and an
    N = 1 FMU beside them, stepped interleaved: each equals its own in-process controller bit for bit."""
    cfg_a = ControllerConfig(n_agents=2)
    cfg_b = ControllerConfig(n_agents=2, agent_mass=[1.0, 0.5], K=[120.0, 90.0], k_payload=0.01)
    cfg_c = ControllerConfig(n_agents=1)
    fmus = [FmuController(fmu2, cfg_a, "team_a"), FmuController(fmu2, cfg_b, "team_b"),
            FmuController(fmu1, cfg_c, "solo"), FmuController(fmu2_v3, cfg_b, "team_b3")]
    cores = [NativeController(c.n_agents, parameter_vector(c)) for c in (cfg_a, cfg_b, cfg_c, cfg_b)]
    shift = [0.0, 0.37, 1.1, 0.37]
    try:
        for k in range(2000):
            for f, c, s, n in zip(fmus, cores, shift, (2, 2, 1, 2)):
                u = excited_inputs(n, k * H + s)
                assert f.step(k * H, H, u).tobytes() == c.step(k * H, H, u).tobytes()
    finally:
        for f in fmus:
            f.close()


def test_each_instance_gets_its_own_messages(fmu2):
    gone = FmuController(fmu2, ControllerConfig(n_agents=2), "gone")
    gone.close()
    del gone
    a = FmuController(fmu2, ControllerConfig(n_agents=2), "team_a")
    b = FmuController(fmu2, ControllerConfig(n_agents=2), "team_b")
    try:
        u = excited_inputs(2, 0.0)
        a.step(0.0, H, u)
        u[5] = float("nan")  # agent[1].pos.z
        with pytest.raises(ControllerError, match=r"non-finite value nan in agent\[1\]\.pos\.z"):
            b.step(0.0, H, u)
        assert not any("non-finite" in m for m in a.messages)
    finally:
        a.close()
        b.close()


def test_fmu_step_after_close_is_an_error_not_a_crash(fmu2):
    ctl = FmuController(fmu2, ControllerConfig(n_agents=2))
    ctl.step(0.0, H, np.zeros(33))
    ctl.close()
    with pytest.raises(ControllerError, match="closed"):
        ctl.step(H, H, np.zeros(33))


# ------------------------------------------------------------------ loading: errors, the cache

def _coopcl(*args, env=None):
    return subprocess.run([sys.executable, "-m", "coopcl.orchestrator.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=ROOT, env=env, timeout=300)




@pytest.mark.parametrize("what", ["missing", "empty", "truncated", "not_a_zip", "other_agents", "no_binary"])
def test_a_bad_fmu_is_one_line_exit_2_and_leaves_nothing(tmp_path, fmu2, fmu1, what):
    fmu = tmp_path / "x.fmu"
    if what == "empty":
        fmu.write_bytes(b"")
    elif what == "truncated":
        fmu.write_bytes(fmu2.read_bytes()[:5000])
    elif what == "not_a_zip":
        fmu.write_bytes(b"PK\x03\x04 this is not an FMU" * 10)
    elif what == "other_agents":
        shutil.copy(fmu1, fmu)
    elif what == "no_binary":
        with zipfile.ZipFile(fmu2) as zin, zipfile.ZipFile(fmu, "w") as zout:
            for item in zin.infolist():
                if not item.filename.startswith("binaries/"):
                    zout.writestr(item, zin.read(item.filename))
    tmp = tmp_path / "tmp"  # the run's own temporary folder: nothing of it may be left behind
    tmp.mkdir()
    r = _coopcl("run", "paper-example-1", "--fmu", fmu, "--out", tmp_path / "run", "--quiet",
                env={**os.environ, "TMPDIR": str(tmp)})
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"coopcl: {fmu}: ") and "Traceback" not in r.stderr
    expect = {"missing": "no such FMU file", "empty": "not an FMU (not a zip archive)",
              "truncated": "not an FMU (not a zip archive)", "not_a_zip": "not an FMU (not a zip archive)",
              "other_agents": "an FMU for 1 agent, the scenario has 2", "no_binary": "cannot load the FMU"}[what]
    assert expect in lines[0], lines[0]
    assert list(tmp.iterdir()) == []  # no temporary folder left behind
    assert not (tmp_path / "run" / "log.csv").exists()


@pytest.mark.slow  # a cache of its own: the controller and the FMU compiled again, and a CLI run
def test_a_damaged_cached_fmu_is_rebuilt_not_used(tmp_path):
    cache = tmp_path / "cache"
    env = {**os.environ, "COOPCL_CACHE": str(cache)}
    first = cached_fmu(2, cache)
    digest = first.read_bytes()
    first.write_bytes(digest[:len(digest) // 2])  # truncated, e.g. by a full disk
    from coopcl.controller_fmu.build import CacheWarning

    with pytest.warns(CacheWarning, match=r"coopcl_controller_n2.fmu is not the file built there"):
        again = cached_fmu(2, cache)
    assert again == first and again.read_bytes() == digest
    again.write_bytes(b"garbage")
    r = _coopcl("run", "paper-example-1", "--out", tmp_path / "run", "--quiet", env={**env})
    assert r.returncode == 0, r.stderr
    rebuilt = json.loads((tmp_path / "run" / "fmu.json").read_text())
    assert rebuilt["fmu"] == str(first.resolve()) and first.read_bytes() == digest


# ------------------------------------------------------------------ fmu-info and the README

def test_fmu_info_prints_every_variable(fmu2, tmp_path):
    r = _coopcl("fmu-info", fmu2)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("coopcl_controller_n2.fmu: coopcl_controller_n2 (FMI 2.0 Co-Simulation")
    assert "canGetAndSetFMUstate" in r.stdout
    header = next(line for line in lines if line.startswith("name "))
    assert header.split() == ["name", "causality", "type", "unit", "start", "description"]
    rows = {line.split()[0]: line.split() for line in lines[lines.index(header) + 2:]}
    assert len(rows) == len(P.signal_table(2)) + len(P.parameter_names(2))  # FMI 2.0: no declared time
    assert rows["agent[2].F.y"][1:4] == ["output", "Real", "N"]
    assert rows["cl_active"][1:4] == ["output", "Boolean", "false"]
    assert rows["agent[1].m"][1:5] == ["parameter", "Real", "kg", "0.75"]
    assert rows["stack_size"][1:4] == ["parameter", "Integer", "10"]
    bad = _coopcl("fmu-info", tmp_path / "none.fmu")
    assert bad.returncode == 2 and bad.stderr.strip() == f"coopcl: {tmp_path / 'none.fmu'}: no such file"


def test_the_documented_signal_table_is_generated_and_current(fmu2):
    from coopcl.orchestrator.fmu_info import readme_block

    assert readme_block(fmu2) in (ROOT / "docs" / "fmu.md").read_text(), "run `make docs`"


def test_build_fmu_refuses_an_unknown_platform_in_one_line(tmp_path):
    r = _coopcl("build-fmu", "--agents", "2", "--platforms", "x86_64-linux,vax-vms", "--out", str(tmp_path / "out"))
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == ("coopcl: --platforms: 'vax-vms' is not a platform: use host, all, or a comma-separated "
                                "list of x86_64-linux, aarch64-linux, x86_64-windows, x86_64-darwin, aarch64-darwin")
    assert not (tmp_path / "out").exists()
