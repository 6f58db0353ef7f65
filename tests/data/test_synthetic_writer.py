"""``generate_dataset`` / ``parta2 synth``: KITTI layout, round trips, determinism."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from parta2.cli import main as cli_main
from parta2.data.kitti import image_size, read_calib, read_label, read_split, read_velodyne
from parta2.data.synthetic import (
    generate_dataset,
    kitti_calibration,
    render_image,
    simulate_frame,
    split_ids,
)
from parta2.errors import ConfigError

SEED = 4
FRAMES = 3


def _files(root: Path) -> dict[str, bytes]:
    files = sorted(p for p in root.rglob("*") if p.is_file())
    return {str(p.relative_to(root)): p.read_bytes() for p in files}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth_a")
    summary = generate_dataset(root, frames=FRAMES, seed=SEED, val_fraction=0.5, images=True,
                               progress=False)
    assert summary["frames"] == FRAMES and summary["points"] > 100_000 * FRAMES
    return root


def test_kitti_layout(dataset):
    ids = [f"{i:06d}" for i in range(FRAMES)]
    for sub, ext in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt"), ("image_2", "png")):
        names = sorted(p.name for p in (dataset / "training" / sub).iterdir())
        assert names == [f"{i}.{ext}" for i in ids], sub
    train = read_split(dataset / "ImageSets" / "train.txt")
    val = read_split(dataset / "ImageSets" / "val.txt")
    assert sorted(train + val) == ids and not set(train) & set(val)
    assert len(val) == 2 and train == sorted(train) and val == sorted(val)


def test_files_round_trip_through_the_readers(dataset):
    split = dataset / "training"
    for i in range(FRAMES):
        fid = f"{i:06d}"
        frame = simulate_frame(SEED, i)
        np.testing.assert_array_equal(read_velodyne(split / "velodyne" / f"{fid}.bin"),
                                      frame.points)
        assert read_label(split / "label_2" / f"{fid}.txt") == frame.objects
        assert read_calib(split / "calib" / f"{fid}.txt") == kitti_calibration()
        assert image_size(split, fid) == (375, 1242)
        from matplotlib.image import imread

        png = imread(split / "image_2" / f"{fid}.png")
        assert png.shape == (375, 1242, 3)
        np.testing.assert_array_equal(np.round(png * 255).astype(np.uint8), render_image(frame))


def test_same_seed_same_bytes(dataset, tmp_path):
    generate_dataset(tmp_path / "b", frames=FRAMES, seed=SEED, val_fraction=0.5, images=True,
                     progress=False)
    assert _files(tmp_path / "b") == _files(dataset)
    # frames are independent of how many are generated
    generate_dataset(tmp_path / "c", frames=2, seed=SEED, progress=False)
    c, a = _files(tmp_path / "c"), _files(dataset)
    for name in c:
        if name.startswith("training"):
            assert c[name] == a[name], name


def test_other_seed_other_world():
    a, b = simulate_frame(1, 0), simulate_frame(2, 0)
    assert a.points.shape != b.points.shape or not np.array_equal(a.points, b.points)
    assert not np.array_equal(simulate_frame(1, 1).points[:100], a.points[:100])


def test_split_ids():
    train, val = split_ids(10, 0.3, 0)
    assert len(val) == 3 and len(train) == 7
    assert sorted(train + val) == [f"{i:06d}" for i in range(10)]
    assert split_ids(10, 0.3, 0) == (train, val) and split_ids(10, 0.3, 1) != (train, val)
    assert split_ids(2, 0.1, 0)[1] != [] and split_ids(2, 0.9, 0)[0] != []
    assert split_ids(4, 0.0, 0)[1] == [] and split_ids(4, 1.0, 0)[0] == []


def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "cli"
    assert cli_main(["synth", "--out", str(out), "--frames", "1", "--seed", "3", "--beams", "32",
                     "--val-fraction", "0", "--quiet"]) == 0
    assert "wrote 1 frames" in capsys.readouterr().out
    pts = read_velodyne(out / "training" / "velodyne" / "000000.bin")
    assert 40_000 < len(pts) < 70_000  # 32 beams: about half the 64-beam sweep
    assert read_split(out / "ImageSets" / "train.txt") == ["000000"]
    assert not (out / "training" / "image_2").exists()
    assert cli_main(["synth", "--out", str(out), "--frames", "0", "--quiet"]) == 1
    assert "frames must be >= 1" in capsys.readouterr().err


@pytest.mark.parametrize("kwargs", [{"frames": 0}, {"seed": -1}, {"beams": 0},
                                    {"val_fraction": 1.5}, {"label_range": (0, -20, 40)},
                                    {"label_range": (40, -20, 0, 20)}])
def test_bad_arguments(tmp_path, kwargs):
    args = {"frames": 1, "progress": False, **kwargs}
    with pytest.raises(ConfigError):
        generate_dataset(tmp_path, **args)


def test_label_range_turns_targets_outside_into_dontcare():
    full = simulate_frame(SEED, 1)
    rect = (0.0, -10.0, 25.0, 10.0)
    part = simulate_frame(SEED, 1, label_range=rect)
    np.testing.assert_array_equal(part.points, full.points)  # only the labels change
    c = full.boxes[:, :2]
    inside = (c[:, 0] >= 0) & (c[:, 0] < 25) & (c[:, 1] >= -10) & (c[:, 1] < 10)
    assert 0 < inside.sum() < len(inside), "the frame must have targets on both sides"
    np.testing.assert_array_equal(part.boxes, full.boxes[inside])
    np.testing.assert_array_equal(part.num_points, full.num_points[inside])
    kept = [o for o, k in zip(full.labelled, inside) if k]
    assert part.labelled == kept
    gone = [o.bbox for o, k in zip(full.labelled, inside) if not k]
    extra = part.objects[len(kept):]
    assert [o.type for o in extra] == ["DontCare"] * (len(gone) + len(full.objects)
                                                      - len(full.labelled))
    np.testing.assert_array_equal([o.bbox for o in extra[:len(gone)]], gone)


def test_cli_synth_label_range(tmp_path, capsys):
    out = tmp_path / "ranged"
    assert cli_main(["synth", "--out", str(out), "--frames", "1", "--seed", str(SEED),
                     "--val-fraction", "0", "--quiet", "--label-range", "0,-10,25,10"]) == 0
    labels = read_label(out / "training" / "label_2" / "000000.txt")
    expect = simulate_frame(SEED, 0, label_range=(0, -10, 25, 10)).objects
    assert [o.type for o in labels] == [o.type for o in expect]
    assert cli_main(["synth", "--out", str(out), "--frames", "1", "--quiet",
                     "--label-range", "0,1,2"]) == 1
    assert "--label-range needs 4" in capsys.readouterr().err
