"""Issue #17's reproductions, one regression test each (docs/security.md has the table).

Pickles are parsed, never unpickled; weights configs are checked and bounded before anything
is built; .npz members are bounded in number and in total; SIGTERM/SIGKILL leave no temporary;
numeric flags and pose values are checked up front; OS errors are one line, exit 2; a run
folder is not silently overwritten and a stopped training does not exit 0.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import torch

from generator.contract.constants import SAMPLE_RATE
from generator.contract.errors import InputError
from generator.contract.files import STALE_SECONDS, TEMP_PREFIX, atomic_path
from generator.contract.poses import PoseSequence
from generator.contract.weights import load_weights, read_metadata, save_weights
from renderer.app.cli import main
from train.cli import main as train_main
from train.data.pkl_reader import PickleRefused, loads
import hostile_inputs as hostile  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
GB = 1 << 30


def one_line_error(capfd, needle: str = "") -> str:
    err = capfd.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err and "error:" in err, err
    assert needle in err, err
    return err


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# --- 1. AIST++ pickles -------------------------------------------------------------------------


def test_numpy_dtypes_bypass_is_refused_and_writes_nothing(tmp_path):
    target = tmp_path / "evil.pth"
    with pytest.raises(PickleRefused, match="numpy.dtypes.BytesDType.type.tofile"):
        loads(hostile.numpy_dtypes_bypass(str(target)))
    assert not target.exists()


def test_every_hostile_pickle_is_refused(tmp_path):
    target = tmp_path / "owned"
    for name, data in hostile.hostile_pickles(str(target)):
        with pytest.raises(PickleRefused):
            loads(data)
        assert not target.exists(), name


def test_aist_training_on_the_bypass_exits_2_and_writes_nothing(tmp_path, capfd):
    data, target = tmp_path / "aist", tmp_path / "site-packages" / "evil.pth"
    (data / "keypoints2d").mkdir(parents=True)
    target.parent.mkdir()
    (data / "keypoints2d" / "gPO_sBM_cAll_d01_mPO0_ch01.pkl").write_bytes(hostile.numpy_dtypes_bypass(str(target)))
    assert train_main(["generator", "--data", str(data), "--source", "aist", "-o", str(tmp_path / "run")]) == 2
    one_line_error(capfd, "refusing to unpickle numpy.dtypes")
    assert not target.exists() and not list(target.parent.iterdir())


# --- 2. configs inside weights files -----------------------------------------------------------


def _renderer_file(path: Path, config: dict, tensors=None) -> Path:
    save_weights(path, tensors or {"w": torch.zeros(2)}, "renderer", config)
    return path


@pytest.mark.parametrize("name,config", hostile.renderer_config_bombs(), ids=lambda v: v if isinstance(v, str) else "")
def test_renderer_config_bomb_is_one_line(tmp_path, name, config):
    from renderer.render import Renderer

    with pytest.raises(InputError) as err:
        Renderer.from_pretrained(_renderer_file(tmp_path / "bomb.safetensors", config), device="cpu", precision="fp32")
    assert "\n" not in str(err.value) and "bomb.safetensors" in str(err.value)


@pytest.mark.parametrize("name,change", hostile.generator_config_bombs(), ids=lambda v: v if isinstance(v, str) else "")
def test_generator_config_bomb_is_one_line(tmp_path, name, change):
    from generator.sampling import DanceGenerator

    tensors, config, extra = load_weights(ROOT / "generator/weights/default.safetensors", "generator")
    path = tmp_path / "bomb.safetensors"
    save_weights(path, tensors, "generator", dict(config, **change), extra=extra)
    with pytest.raises(InputError, match="bomb.safetensors"):
        DanceGenerator.from_pretrained(path)


def test_changed_feature_stats_shape_and_nan_weights_are_refused(tmp_path):
    from generator.sampling import DanceGenerator
    from renderer.render import Renderer

    tensors, config, extra = load_weights(ROOT / "generator/weights/default.safetensors", "generator")
    path = tmp_path / "g.safetensors"
    save_weights(path, dict(tensors, **{"feature_stats.mean": torch.zeros(35)}), "generator", config, extra=extra)
    with pytest.raises(InputError, match=r"feature_stats.mean has shape \(35,\)"):
        DanceGenerator.from_pretrained(path)
    tensors, config, extra = load_weights(ROOT / "renderer/weights/fast.safetensors", "renderer")
    name = next(iter(tensors))
    tensors[name] = tensors[name].clone().fill_(float("nan"))
    save_weights(path, tensors, "renderer", config, extra=extra)
    with pytest.raises(InputError, match="NaN or infinite"):
        Renderer.from_pretrained(path, device="cpu", precision="fp32")


# --- 2-3. memory stays bounded for small hostile inputs -----------------------------------------


def test_hostile_inputs_under_10_mb_stay_under_1_gb(tmp_path):
    """The issue's worst cases, each in a fresh process: peak RSS under 1 GB. The child reads
    its own high-water mark (VmHWM): ru_maxrss survives exec and would count the forked copy of
    a large pytest process."""
    bomb = tmp_path / "multi.npz"
    bomb.write_bytes(hostile.npz_multi_member_bomb())  # 2.6 MB -> 2.6 GB if read
    many = tmp_path / "many.npz"
    many.write_bytes(hostile.npz_many_members())
    wide = dict(
        hostile.RENDERER_CONFIG,
        generator=dict(hostile.RENDERER_CONFIG["generator"], ngf=256, max_channels=1024, n_blocks=32, n_downsample=8),
    )
    deep = dict(hostile.RENDERER_CONFIG, generator=dict(hostile.RENDERER_CONFIG["generator"], n_downsample=100000))
    _renderer_file(tmp_path / "wide.safetensors", wide)
    _renderer_file(tmp_path / "deep.safetensors", deep)
    assert max(p.stat().st_size for p in tmp_path.iterdir()) < 10 << 20
    code = textwrap.dedent(f"""
        import resource, sys
        from pathlib import Path
        from generator.contract.errors import InputError
        from generator.contract.poses import PoseSequence
        from renderer.render import Renderer
        tmp = Path({str(tmp_path)!r})
        for load, name in ((PoseSequence.load, "multi.npz"), (PoseSequence.load, "many.npz"),
                           (Renderer.from_pretrained, "wide.safetensors"), (Renderer.from_pretrained, "deep.safetensors")):
            try:
                load(tmp / name)
                sys.exit(name + " was accepted")
            except InputError:
                pass
        hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")]
        print(int(hwm[0].split()[1]) * 1024 if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
    """)
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert int(out.stdout.split()[-1]) < GB


def test_npz_member_count_and_total_are_bounded(tmp_path):
    for name, data, why in (
        ("multi", hostile.npz_multi_member_bomb(), "would decompress to 2642416640 bytes"),
        ("many", hostile.npz_many_members(), "holds 5000 arrays"),
    ):
        path = tmp_path / f"{name}.npz"
        path.write_bytes(data)
        with pytest.raises(InputError, match=why):
            PoseSequence.load(path)


# --- 4. SIGTERM / SIGKILL leftovers --------------------------------------------------------------

_WRITER = """
import sys, time
from pathlib import Path
from generator.contract.files import atomic_path
with atomic_path(Path(sys.argv[1])) as tmp:
    tmp.write_bytes(b"partial")
    print(tmp, flush=True)
    time.sleep(60)
"""


def _start_writer(out: Path) -> tuple[subprocess.Popen, Path]:
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(out)], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    tmp = Path(proc.stdout.readline().strip())
    assert tmp.is_file() and tmp.parent.parent == out.parent
    return proc, tmp


def test_sigterm_removes_the_temporary_and_sigkill_leftovers_are_swept(tmp_path):
    out = tmp_path / "out.mp4"
    proc, tmp = _start_writer(out)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(30) == 128 + signal.SIGTERM
    assert leftovers(tmp_path) == [] and not out.exists()
    proc, tmp = _start_writer(out)
    proc.kill()
    proc.wait(30)
    assert leftovers(tmp_path) == [tmp.parent.name]  # no handler runs on SIGKILL ...
    with atomic_path(tmp_path / "other.mp4") as t:  # (a fresh one is kept: its pid may be reused)
        t.write_bytes(b"x")
    assert leftovers(tmp_path) == [tmp.parent.name]
    old = time.time() - STALE_SECONDS - 60
    for p in (tmp, tmp.parent):
        os.utime(p, (old, old))
    live, live_tmp = _start_writer(tmp_path / "busy.mp4")  # (a live writer's temporary is not stale)
    with atomic_path(tmp_path / "other.mp4") as t:  # ... a later write into the folder sweeps it
        t.write_bytes(b"x")
    assert leftovers(tmp_path) == [live_tmp.parent.name] and (tmp_path / "other.mp4").read_bytes() == b"x"
    live.kill()
    live.wait(30)


def test_temporary_lives_in_a_private_folder(tmp_path):
    with atomic_path(tmp_path / "poses.npz") as tmp:
        folder = tmp.parent
        assert folder.parent == tmp_path and folder.name.startswith(TEMP_PREFIX)
        assert folder.stat().st_mode & 0o777 == 0o700 and not tmp.exists()
        tmp.write_bytes(b"x")
    assert not folder.exists() and (tmp_path / "poses.npz").read_bytes() == b"x"


# --- 6-7. the CLI: numbers, poses, OS errors, output == input ------------------------------------


def _song(path: Path, seconds: float = 2.0) -> Path:
    t = np.arange(int(seconds * SAMPLE_RATE)) / SAMPLE_RATE
    sf.write(str(path), (0.2 * np.sin(2 * np.pi * 330 * t)).astype(np.float32), SAMPLE_RATE)
    return path


@pytest.mark.parametrize(
    "flag",
    [
        ["--fps", "0"],
        ["--fps", "-5"],
        ["--fps", "1e9"],
        ["--fps", "nan"],
        ["--size", "0"],
        ["--size", "100000"],
        ["--seed", "-1"],
    ],
)
def test_make_refuses_bad_numbers_before_any_work(tmp_path, capfd, flag):
    out = tmp_path / "out.mp4"
    code = main(["make", str(tmp_path / "no_song.wav"), "-o", str(out), *flag])
    assert code == 2 and not out.exists()
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and flag[0] in err


def _poses(**change) -> dict:
    arrays = hostile.pose_arrays()
    arrays.update(change)
    return arrays


@pytest.mark.parametrize(
    "name,arrays",
    [
        ("coordinates 1e30", _poses(keypoints=np.full((12, 21, 2), 1e30, np.float32))),
        ("all confidences 0", _poses(confidence=np.zeros((12, 21), np.float32))),
        ("int64 2**62", _poses(keypoints=np.full((12, 21, 2), 2**62, np.int64))),
        ("fps 1e-6", _poses(fps=np.float64(1e-6))),
        ("fps 1e9", _poses(fps=np.float64(1e9))),
        ("size float", _poses(size=np.asarray([256.5, 256.0]))),
    ],
    ids=lambda v: v if isinstance(v, str) else "",
)
def test_render_refuses_bad_pose_values(tmp_path, capfd, name, arrays):
    poses, out = tmp_path / "p.npz", tmp_path / "out.mp4"
    poses.write_bytes(hostile.npz(arrays))
    assert main(["render", str(poses), "-o", str(out)]) == 2
    one_line_error(capfd, "p.npz")
    assert not out.exists() and leftovers(tmp_path) == []


def test_output_equal_to_input_is_refused(tmp_path, capfd):
    clip = tmp_path / "clip.mp4"
    clip.write_bytes(b"my only copy")
    assert main(["make", str(clip), "-o", str(tmp_path / "." / "clip.mp4")]) == 2
    one_line_error(capfd, "same file as the input")
    poses = tmp_path / "p.npz"
    poses.write_bytes(hostile.npz(hostile.pose_arrays()))
    assert main(["make", str(clip), "-o", str(tmp_path / "v.mp4"), "--poses-out", str(clip)]) == 2
    one_line_error(capfd)
    assert main(["features", str(clip), "-o", str(tmp_path / "x.mp4")]) == 2
    one_line_error(capfd, "must end in .npz")
    assert clip.read_bytes() == b"my only copy" and not (tmp_path / "x.mp4").exists()


def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(args[0]) if args else None)


def test_disk_full_is_one_line_exit_2_and_leaves_nothing(tmp_path, capfd, monkeypatch):
    song = _song(tmp_path / "song.wav")
    monkeypatch.setattr(np, "savez_compressed", _enospc)
    assert main(["features", str(song), "-o", str(tmp_path / "f.npz")]) == 2
    one_line_error(capfd, "No space left on device")
    assert main(["generate", str(song), "-o", str(tmp_path / "p.npz")]) == 2
    one_line_error(capfd, "No space left on device")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["song.wav"]


def test_failed_make_leaves_neither_video_nor_poses_out(tmp_path, capfd, monkeypatch):
    from renderer.app import pipeline

    song = _song(tmp_path / "song.wav")
    monkeypatch.setattr(pipeline.DanceResult, "save", lambda self, path, **kw: _enospc(path))
    code = main(
        ["make", str(song), "-o", str(tmp_path / "v.mp4"), "--poses-out", str(tmp_path / "p.npz"), "--dancer", "fast"]
    )
    assert code == 2
    one_line_error(capfd, "No space left on device")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["song.wav"]


# --- 7. training runs ----------------------------------------------------------------------------


def test_run_folder_with_a_checkpoint_needs_resume_or_overwrite(tmp_path, capfd):
    from train.run.checkpoint import CHECKPOINT, prepare_run_dir, save_checkpoint

    run, data = tmp_path / "run", tmp_path / "data"
    data.mkdir()
    model = torch.nn.Linear(2, 2)
    save_checkpoint(run, 3, {"m": model}, {"o": torch.optim.SGD(model.parameters(), lr=0.1)})
    (run / "log.csv").write_text("step,seconds\n1,0.5\n")
    for command in (
        ["renderer", "--data", str(data), "-o", str(run)],
        ["generator", "--data", str(data), "-o", str(run)],
    ):
        assert train_main(command) == 2
        one_line_error(capfd, "--resume")
    assert (run / CHECKPOINT).is_file()
    with pytest.raises(InputError, match="exclude"):
        prepare_run_dir(run, resume=True, overwrite=True)
    prepare_run_dir(run, resume=False, overwrite=True)
    assert not (run / CHECKPOINT).exists() and not (run / "log.csv").exists()


def test_stopped_training_exits_non_zero():
    from train.run.checkpoint import StopFlag, stopped_status

    with StopFlag() as stop:
        assert stopped_status() == 0
        stop.request(signal.SIGTERM)
    assert stopped_status() == 128 + signal.SIGTERM
    StopFlag().restore()  # a new run starts unstopped
    assert stopped_status() == 0


def test_log_seconds_keep_counting_across_resume(tmp_path):
    from train.run.checkpoint import CsvLog

    path = tmp_path / "log.csv"
    with CsvLog(path, ["step", "seconds"]) as log:
        for step in (1, 2, 3):
            log.write({"step": step, "seconds": 10.0 * step})
    with CsvLog(path, ["step", "seconds"]) as log:  # resumed from the checkpoint of step 2
        log.rewind(2)
        log.write({"step": 3, "seconds": 4.0})
    rows = [ln.split(",") for ln in path.read_text().split()[1:]]
    assert [r[0] for r in rows] == ["1", "2", "3"]
    assert [float(r[1]) for r in rows] == [10.0, 20.0, 24.0]


# --- 7. metadata, MediaPipe's log lines -----------------------------------------------------------


def test_saved_weights_carry_no_absolute_paths(tmp_path):
    path = tmp_path / "w.safetensors"
    save_weights(
        path,
        {"w": torch.zeros(1)},
        "renderer",
        {},
        extra={
            "training": {"init": "/home/me/runs/g_final.safetensors", "step": 3},
            "dancer": {"source": "/work/data/dancer_ava", "appearance": "ava"},
        },
    )
    meta = read_metadata(path)
    assert json.loads(meta["training"])["init"] == "g_final.safetensors"
    assert json.loads(meta["dancer"]) == {"source": "dancer_ava", "appearance": "ava"}


def test_shipped_weights_carry_no_absolute_paths():
    for path in sorted(ROOT.glob("*/weights/*.safetensors")):
        for key, value in read_metadata(path).items():
            assert "/work/" not in value and "/home/" not in value, (path.name, key, value[:200])


def test_mediapipe_native_log_lines_do_not_reach_stderr(capfd):
    from renderer.detect.backends import _quiet_native_stderr

    with _quiet_native_stderr():
        os.write(2, b"W0000 00:00:1.0 inference_feedback_manager.cc:114] Feedback manager requires ...\n")
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "after\n"
