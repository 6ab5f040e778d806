"""Every command, given bad input or an output it cannot write: one line on stderr naming
the file and what is wrong, exit 1 (bad data, an output that cannot be written) or 2 (bad
usage or config), no traceback, and no partial output left behind."""

from __future__ import annotations

import errno
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.recording import frame_files, read_frame
from edge.cli import main
from edge.files import PARTIAL

ROOT = Path(__file__).resolve().parents[1]
#: `edge record` on the default sim sensors without the station's processes: what these
#: tests pin (refusals, appends, partial files) is the command's, not the simulator's
IN_PROCESS = "[sim]\nprocess = false\n"


@pytest.fixture(scope="module")
def in_process(tmp_path_factory) -> str:
    """A site config path: the default config with the simulator in the caller's process."""
    site = tmp_path_factory.mktemp("site") / "in_process.toml"
    site.write_text(IN_PROCESS)
    return str(site)


def _one_line(capsys, *names: object) -> str:
    """The one line on stderr (a progress bar aside), naming each of `names`."""
    err = capsys.readouterr().err
    lines = [line for line in err.strip().split("\n") if "\r" not in line and "/s]" not in line]
    assert len(lines) == 1 and "Traceback" not in err, err
    for name in names:
        assert str(name) in lines[0], err
    return lines[0]


def _copy_recording(scene: Path, to: Path) -> Path:
    to.mkdir()
    for path in (scene / "scene_0000").iterdir():
        (to / path.name).write_bytes(path.read_bytes())
    return to


def _no_partials(directory: Path) -> None:
    assert not [path for path in directory.rglob("*") if PARTIAL in path.name]


@pytest.mark.parametrize("command", [
    ["detect", "x.ply", "--out", "OUT"],
    ["record", "--frames", "1", "--out", "OUT"],
    ["simulate", "--scenes", "1", "--out", "OUT"],
])
def test_a_config_that_is_not_utf8_is_one_line_exit_2(tmp_path, capsys, command):
    site = tmp_path / "site.toml"
    site.write_bytes(b"[sim]\nseed = 1 # caf\xe9\n")
    argv = [str(tmp_path / "out") if arg == "OUT" else arg for arg in command]
    assert main([*argv, "--config", str(site)]) == 2
    assert "not UTF-8" in _one_line(capsys, site)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("damage", ["empty", "truncated"])
def test_a_torn_recording_frame_is_one_line_exit_1_and_the_rest_is_detected(
        simulated_scene, tmp_path, capsys, damage):
    recording = _copy_recording(simulated_scene, tmp_path / "rec")
    torn = next(path for path in recording.iterdir() if path.suffix == ".npz")
    data = torn.read_bytes()
    torn.write_bytes(b"" if damage == "empty" else data[:len(data) // 2])
    out = tmp_path / "out"
    assert main(["detect", str(torn), str(simulated_scene / "scene_0000.ply"), "--out",
                 str(out)]) == 1
    _one_line(capsys, torn, "not a recording frame")
    assert (out / "scene_0000.json").is_file()  # the good input still went through
    assert main(["detect", str(recording), "--out", str(out)]) == 1
    _one_line(capsys, torn)


def test_a_torn_frame_of_a_replayed_recording_is_one_line_at_start(simulated_scene, tmp_path,
                                                                   capsys):
    recording = _copy_recording(simulated_scene, tmp_path / "rec")
    torn = next(path for path in recording.iterdir() if path.suffix == ".npz")
    torn.write_bytes(torn.read_bytes()[:100])
    site = tmp_path / "site.toml"
    site.write_text(f'[sensors.left]\ndriver = "replay"\npath = "{recording}"\n'
                    f'[sensors.right]\ndriver = "replay"\npath = "{recording}"\n')
    assert main(["record", "--frames", "1", "--config", str(site),
                 "--out", str(tmp_path / "out")]) == 2
    _one_line(capsys, torn)


def test_truth_ids_of_another_shape_is_a_bad_frame(simulated_scene, tmp_path, capsys):
    recording = _copy_recording(simulated_scene, tmp_path / "rec")
    path = next(path for path in recording.iterdir() if path.suffix == ".npz")
    with np.load(path) as data:
        arrays = dict(data)
    arrays["truth_ids"] = arrays["truth_ids"][::2]
    np.savez_compressed(path, **arrays)
    assert main(["detect", str(path), "--out", str(tmp_path / "out")]) == 1
    _one_line(capsys, path, "truth_ids has shape")


def test_a_frame_set_short_of_a_sensor_is_an_error(simulated_scene, tmp_path, capsys):
    recording = _copy_recording(simulated_scene, tmp_path / "rec")
    (recording / "000000_right.npz").unlink()
    assert main(["detect", str(recording), "--out", str(tmp_path / "out")]) == 1
    _one_line(capsys, recording, "no file for sensor right", "000000_right.npz")


def test_a_calibration_file_with_a_word_for_a_number_is_one_line_exit_2(
        simulated_scene, tmp_path, capsys):
    calibration = tmp_path / "calibration.toml"
    calibration.write_text('[sensors.left]\ntransform = [[1.0, 0.0, 0.0, 0.0], '
                           '[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 3.0], '
                           '[0.0, 0.0, 0.0, 1.0]]\nfitness = "high"\n')
    site = tmp_path / "site.toml"
    site.write_text(f'[calibration]\nfile = "{calibration}"\n')
    frame = simulated_scene / "scene_0000" / "000000_left.npz"
    assert main(["detect", str(frame), "--config", str(site),
                 "--out", str(tmp_path / "out")]) == 2
    _one_line(capsys, calibration, "fitness", "'high'")


@pytest.mark.parametrize("command", [
    ["detect", "PLY", "--out", "OUT"],
    ["simulate", "--scenes", "1", "--out", "OUT"],
    ["record", "--frames", "1", "--out", "OUT", "--config", "SITE"],
])
def test_an_out_that_is_a_file_is_exit_2_and_one_under_a_file_exit_1(
        simulated_scene, in_process, tmp_path, capsys, command):
    taken = tmp_path / "taken"
    taken.write_text("not a directory\n")
    for out, status in ((taken, 2), (taken / "sub", 1)):
        argv = [str(out) if arg == "OUT"
                else str(simulated_scene / "scene_0000.ply") if arg == "PLY"
                else in_process if arg == "SITE"
                else arg for arg in command]
        assert main(argv) == status
        _one_line(capsys, out)
    assert taken.read_text() == "not a directory\n"


def _full_after(monkeypatch, name: str, calls: int) -> None:
    """numpy's `name` writes half its file and fails with ENOSPC from call `calls` on."""
    original = getattr(np, name)
    count = [0]

    def writer(file, *args, **kwargs):
        count[0] += 1
        if count[0] <= calls:
            return original(file, *args, **kwargs)
        Path(file).write_bytes(b"PK\x03\x04 half a file")
        raise OSError(errno.ENOSPC, "No space left on device", str(file))

    monkeypatch.setattr(np, name, writer)


def test_detect_on_a_full_disk_is_one_line_and_leaves_no_output(simulated_scene, tmp_path, capsys,
                                                                 monkeypatch):
    _full_after(monkeypatch, "save", 0)
    out = tmp_path / "out"
    assert main(["detect", str(simulated_scene / "scene_0000.ply"), "--out", str(out)]) == 1
    _one_line(capsys, out / "scene_0000.labels.npy", "No space left on device")
    assert list(out.iterdir()) == []


def test_record_on_a_full_disk_is_one_line_and_leaves_only_whole_frames(
        in_process, tmp_path, capsys, monkeypatch):
    _full_after(monkeypatch, "savez_compressed", 3)
    out = tmp_path / "rec"
    assert main(["record", "--frames", "3", "--out", str(out), "--config", in_process]) == 1
    _one_line(capsys, out, "No space left on device")
    _no_partials(out)
    kept = list(frame_files(out))
    assert len(kept) == 3
    for _, _, path in kept:
        read_frame(path)  # whole


def test_record_refuses_a_directory_in_use_unless_appending_or_overwriting(
        in_process, tmp_path, capsys):
    out = tmp_path / "rec"

    def record(frames: int, *flags: str) -> int:
        return main(["record", "--frames", str(frames), "--out", str(out), *flags,
                     "--config", in_process])

    assert record(2) == 0
    capsys.readouterr()
    assert record(1) == 2
    _one_line(capsys, out, "--append", "--overwrite")
    assert record(2, "--append") == 0
    seqs = sorted({seq for seq, _, _ in frame_files(out)})
    assert len(seqs) == 4 and seqs == sorted(set(seqs))  # the second session's follow on
    assert seqs[2] > seqs[1]
    assert record(1, "--overwrite") == 0
    assert len({seq for seq, _, _ in frame_files(out)}) == 1


def test_record_appends_only_to_a_recording_of_the_same_sensors(in_process, tmp_path, capsys):
    out = tmp_path / "rec"
    assert main(["record", "--frames", "1", "--out", str(out), "--config", in_process]) == 0
    site = tmp_path / "site.toml"
    site.write_text(IN_PROCESS + '[sensors.left]\nserial = "OTHER"\n')
    capsys.readouterr()
    assert main(["record", "--frames", "1", "--out", str(out), "--append",
                 "--config", str(site)]) == 2
    _one_line(capsys, out / "meta.json", "OTHER")


def test_simulate_with_a_nan_grate_height_is_one_line_exit_2(tmp_path, capsys):
    site = tmp_path / "site.toml"
    site.write_text("[site.grate]\ntop_z = nan\n")
    assert main(["simulate", "--scenes", "1", "--out", str(tmp_path / "out"),
                 "--config", str(site)]) == 2
    _one_line(capsys, "top_z")


def test_a_bad_input_through_the_real_command_is_one_line_without_traceback(tmp_path):
    """As an operator runs it (`python -m edge`): stderr holds the one line only."""
    empty = tmp_path / "000000_left.npz"
    empty.write_bytes(b"")
    result = subprocess.run([sys.executable, "-m", "edge", "detect", str(empty), "--out",
                             str(tmp_path / "out")], cwd=ROOT, capture_output=True,
                            text=True, timeout=300, check=False)
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr and str(empty) in lines[0]


@pytest.mark.parametrize(("argv", "names"), [
    (["simulate", "--scenes", "0", "--out", "OUT"], ["edge simulate", "--scenes", "at least 1"]),
    (["train", "bev", "--out", "m.onnx", "--epochs", "two"], ["edge train", "--epochs", "'two'"]),
    (["train", "bev", "--out", "m.onnx", "--resolution", "inf"],
     ["edge train", "--resolution", "finite"]),
    (["train", "bev", "--out", "m.onnx", "--centre-sigma", "0"],
     ["edge train", "--centre-sigma", "above 0"]),
    (["train", "bev", "--out", "m.onnx", "--widths", "8,16,x"],
     ["edge train", "--widths", "'8,16,x'"]),
])
def test_a_bad_count_or_number_argument_is_one_line_exit_2(tmp_path, capsys, argv, names):
    argv = [str(tmp_path / "out") if arg == "OUT" else arg for arg in argv]
    with pytest.raises(SystemExit) as exited:
        main(argv)
    assert exited.value.code == 2
    _one_line(capsys, *names)
    assert not (tmp_path / "out").exists()


def test_record_numbers_frame_sets_so_a_dropped_buffer_leaves_every_set_whole(
        in_process, tmp_path, capsys):
    """A camera that drops buffers counts on past them; the recording numbers each turn
    of reads as one frame set, so `edge detect` finds every sensor in every set."""
    site = tmp_path / "site.toml"
    site.write_text(IN_PROCESS + '[[sensors.right.faults]]\nkind = "drop"\nat_s = 0.0\n'
                    'level = 0.6\n')
    out = tmp_path / "rec"
    assert main(["record", "--frames", "3", "--out", str(out), "--config", str(site)]) == 0
    kept = list(frame_files(out))
    assert sorted((seq, sensor) for seq, sensor, _ in kept) == [
        (seq, sensor) for seq in range(3) for sensor in ("left", "right")]
    assert all(read_frame(path).seq == seq for seq, _, path in kept)
    capsys.readouterr()
    sets = sorted(str(path) for _, sensor, path in kept if sensor == "left")
    assert main(["detect", *sets, "--out", str(tmp_path / "plans"), "--config", in_process]) == 0
