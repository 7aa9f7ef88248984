"""`coopcl animate`: a video of a run folder, read back frame by frame."""

import numpy as np
import pytest

from coopcl.orchestrator.cli import main as coopcl_main

# the module's tests on one pytest-xdist worker (--dist loadgroup): its fixture (example_run) made once
pytestmark = pytest.mark.xdist_group("test_animate")


@pytest.fixture(scope="module")
def example_run(tmp_path_factory, fmu2):
    """runs/paper-example-1, 1.5 s of it, through the FMU."""
    from coopcl.orchestrator.master import run_scenario
    from coopcl.orchestrator.scenario import load_scenario

    scn = load_scenario("paper-example-1", duration=1.5)
    out = tmp_path_factory.mktemp("runs") / "paper-example-1"
    assert run_scenario(scn, out, fmu_path=fmu2).status == "completed"
    return out


def read_mp4(path):
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return meta, [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen]


def pixels_near(img: np.ndarray, rgb, tol: float = 40.0) -> int:
    """How many pixels are within tol (RGB distance) of the colour rgb (0-1 floats)."""
    d = img.astype(float) - 255.0 * np.asarray(rgb[:3], dtype=float)
    return int((np.sqrt((d * d).sum(axis=2)) < tol).sum())


def view_of(img: np.ndarray) -> np.ndarray:
    """The 3-D view: below the time stamp, left of the inset."""
    h, w, _ = img.shape
    return img[int(0.14 * h):int(0.9 * h), :int(0.64 * w)]


def test_animate_writes_a_video_of_the_run_whose_frames_move_and_show_the_bodies(example_run, capsys):
    from coopcl.orchestrator.plots import agent_color

    assert coopcl_main(["animate", str(example_run), "--size", "640x360"]) == 0  # the default fps and speed
    video = example_run / "animation.mp4"
    assert f"{video}: 38 frames (mp4), 1.48 s of the run" in capsys.readouterr().out  # frames every 0.04 s
    assert not list(example_run.glob("*.part"))
    meta, frames = read_mp4(video)
    assert meta["fps"] == 25 and meta["size"] == (640, 360)
    assert len(frames) == 38 and len(frames) / 1.5 >= 10  # frames per simulated second
    first, last = view_of(frames[0]), view_of(frames[-1])
    # the camera follows the payload, so what moves is the world (floor, path) and the arrows of v^d, xdot_c
    assert np.abs(first.astype(int) - last.astype(int)).mean() > 1.0
    for img in (first, last):
        for i in (1, 2):  # each agent, in its colour of the figures
            assert pixels_near(img, agent_color(i, 2)) > 40, i
        assert pixels_near(img, (0.55, 0.45, 0.35), tol=50) > 120  # the payload's box (translucent brown)
    assert pixels_near(view_of(frames[-1]), (0.84, 0.15, 0.16), tol=60) > 20  # the payload's velocity arrow
    assert pixels_near(view_of(frames[0]), (0.84, 0.15, 0.16), tol=60) < 5  # at rest at t = 0: no arrow


def test_animate_writes_a_gif_when_there_is_no_ffmpeg(example_run, tmp_path, capsys, monkeypatch):
    from PIL import Image

    out = tmp_path / "run"
    out.mkdir()
    for f in ("log.csv", "scenario.toml"):
        (out / f).write_bytes((example_run / f).read_bytes())
    monkeypatch.setenv("IMAGEIO_FFMPEG_EXE", str(tmp_path / "no-ffmpeg"))  # imageio-ffmpeg's own override
    assert coopcl_main(["animate", str(out), "--fps", "10", "--duration", "1", "--size", "320x180"]) == 0
    r = capsys.readouterr()
    assert "no ffmpeg found" in r.err and "animation.gif: 11 frames (gif)" in r.out
    im = Image.open(out / "animation.gif")
    assert im.n_frames == 11 and im.size == (320, 180) and im.info["duration"] == 100
    first = np.asarray(im.convert("RGB"))
    im.seek(10)
    assert np.abs(np.asarray(im.convert("RGB")).astype(int) - first).mean() > 0.5
    assert coopcl_main(["animate", str(out), "--out", str(tmp_path / "x.mp4")]) == 2
    assert "no ffmpeg for MP4" in capsys.readouterr().err and not (tmp_path / "x.mp4").exists()


@pytest.mark.parametrize("args, expect", [
    (["--fps", "0"], "--fps: must be a whole number from 1 to 240, got 0"),
    (["--speed", "-1"], "--speed: must be > 0"),
    (["--duration", "0"], "--duration: must be > 0"),
    (["--start", "99"], "--start: 99 s is outside the log"),
    (["--size", "321x180"], "--size: width and height must be even"),
    (["--out", "{tmp}/video.avi"], "the name must end in .mp4 or .gif"),
    (["--out", "{tmp}/nowhere/video.mp4"], "no folder"),
])
def test_animate_refuses_bad_options_in_one_line(example_run, tmp_path, capsys, args, expect):
    args = [a.format(tmp=tmp_path) for a in args]
    assert coopcl_main(["animate", str(example_run), "--out", str(tmp_path / "v.mp4"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("coopcl: ") and expect in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_animate_refuses_a_folder_without_a_run(tmp_path, capsys):
    assert coopcl_main(["animate", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == f"coopcl: {tmp_path}: no log.csv in this folder (is it a run folder?)"
    (tmp_path / "log.csv").write_text("time\n")
    assert coopcl_main(["animate", str(tmp_path)]) == 2
    assert "no scenario.toml" in capsys.readouterr().err


def test_frame_rows_sample_the_log_at_the_video_rate():
    from coopcl.orchestrator.animate import frame_rows

    t = np.round(np.arange(0, 151) * 0.01, 12)  # 1.5 s logged every 10 ms
    assert list(frame_rows(t, 25, 1.0, 0.0, None)) == list(range(0, 151, 4))  # 0.04 s per frame
    assert list(frame_rows(t, 25, 2.0, 0.0, None)) == list(range(0, 151, 8))
    assert list(frame_rows(t, 10, 1.0, 0.5, 0.5)) == list(range(50, 101, 10))
    assert list(frame_rows(t, 200, 1.0, 0.0, 0.02)) == [0, 0, 1, 1, 2]  # faster than the log: rows repeat
    assert frame_rows(t, 25, 1.0, 0.0, 99.0)[-1] == 148  # 1.48 s: the last frame time within the log


def test_attitudes_are_drawn_in_the_logged_convention():
    """rotation_zyx inverts the plant's euler_zyx (the log's roll, pitch, yaw), so a drawn quadrotor
    has the attitude the plant had."""
    from coopcl.orchestrator.animate import rotation_zyx
    from coopcl.plant.flight import euler_zyx

    rng = np.random.default_rng(3)
    ang = np.stack([rng.uniform(-3, 3, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(-3, 3, 50)], axis=1)
    R = rotation_zyx(*ang.T)
    assert np.allclose(np.einsum("kji,kjl->kil", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(euler_zyx(R), ang, atol=1e-12)


def test_a_log_without_estimates_is_animated_without_an_inset(example_run, tmp_path):
    import pandas as pd

    from coopcl.orchestrator.animate import _Renderer, load_scene

    df = pd.read_csv(example_run / "log.csv")
    keep = [c for c in df.columns if not any(k in c for k in ("_hat", "lambda_min", "cl_active"))]
    df[keep].to_csv(tmp_path / "log.csv", index=False)
    (tmp_path / "scenario.toml").write_bytes((example_run / "scenario.toml").read_bytes())
    scene = load_scene(tmp_path)
    assert scene.errors == [] and scene.cl_on is None
    r = _Renderer(scene, (320, 180))
    assert r.inset is None and r.draw(len(scene.t) - 1).shape == (180, 320, 4)


def test_an_interrupted_animation_leaves_no_video(example_run, tmp_path):
    """Ctrl-C while frames are being written: exit 130, and neither the video nor its .part stays."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from conftest import ROOT

    out = tmp_path / "v.mp4"
    # A foreground process gets SIGINT from Ctrl-C; a child inherits an ignored SIGINT from its parent (a test
    # worker may have it so), and Python then installs no handler of its own: start it as a terminal would.
    proc = subprocess.Popen([sys.executable, "-m", "coopcl.orchestrator.cli", "animate", str(example_run), "--out", str(out),
                             "--speed", "0.02", "--size", "320x180"], cwd=ROOT, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    part = out.with_name(out.name + ".part")
    deadline = time.time() + 60
    while not (part.exists() and part.stat().st_size > 0) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read()  # 1876 frames: still drawing
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "coopcl: interrupted", err
    assert list(tmp_path.iterdir()) == []
