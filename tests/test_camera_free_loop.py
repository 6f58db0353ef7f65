"""The camera-free loop end to end, through the ``parta2`` command (issue 21):
synth --format custom -> prepare -> train (tiny) -> evaluate -> eval, plus viz and detect.

The synthetic sensor writes nuScenes-style files (5 float32 a point, intensities 0-255),
so every step also reads them with ``point_dims`` 5 and ``intensity_max`` 255: the
config's for train / evaluate / viz / detect, the flags for prepare and eval. The real
Part-A2 (the camera-free demo config at the demo's fast-test sizes) trains 2 steps: its
AP means nothing; the table and the files are what is checked.
"""

from __future__ import annotations

import json
from pathlib import Path

from parta2.cli import main

REPO = Path(__file__).resolve().parents[1]
CONFIG = str(REPO / "configs" / "parta2_car_custom_synth.yaml")
TINY = ["data.point_dims=5", "data.intensity_max=255",
        "data.point_cloud_range=[0,-10.24,-3,20.48,10.24,1]", "data.max_voxels_train=2000",
        "data.max_voxels_test=6000", "model.proposal.train.post_max=64",
        "model.roi_head.roi_per_image=16", "model.proposal.test.post_max=16",
        "train.precise_bn_batches=2", "train.plot=false"]


def test_camera_free_loop(tmp_path, capsys):
    data, run, ev = tmp_path / "data", tmp_path / "run", tmp_path / "eval"
    assert main(["synth", "--out", str(data), "--frames", "4", "--format", "custom",
                 "--point-dims", "5", "--intensity-max", "255", "--quiet"]) == 0
    assert sorted(p.name for p in data.iterdir()) == ["ImageSets", "labels", "points"]
    assert (data / "points" / "000000.bin").stat().st_size % 20 == 0

    # without the sensor's value count the files are refused, naming the flag
    assert main(["prepare", "--data", str(data), "--config", CONFIG, "--quiet"]) == 1
    assert "--point-dims" in capsys.readouterr().err
    assert main(["prepare", "--data", str(data), "--config", CONFIG, "--point-dims", "5",
                 "--intensity-max", "255", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "custom layout" in out and "divided by 255" in out

    sets = [a for kv in TINY for a in ("--set", kv)]
    assert main(["train", "--config", CONFIG, "--data", str(data), "--out", str(run),
                 "--epochs", "1", *sets]) == 0
    ckpt = run / "checkpoints" / "last.pt"
    assert ckpt.is_file()
    assert "data: custom layout; data.point_dims 5; intensity: sensor scale 0-255, divided by 255" \
        in (run / "log.txt").read_text()

    # the checkpoint's config reads the files; a flag that contradicts the files is refused
    assert main(["evaluate", "--checkpoint", str(ckpt), "--data", str(data), "--out",
                 str(tmp_path / "bad"), "--device", "cpu", "--intensity-max", "1"]) == 1
    assert "outside data.intensity_max 1" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(ckpt), "--data", str(data), "--out", str(ev),
                 "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert "difficulty: range (0-30m, 30-50m, 50m+)" in out and "by points" in out
    metrics = json.loads((ev / "metrics.json").read_text())
    assert metrics["kitti"] is None and set(metrics["lidar"]) == {"range", "points"}
    assert {"Car/AP_R40/3d/moderate", "Car/AP_R11/bev/0-30m"} <= set(metrics["flat"])
    val = (data / "ImageSets" / "val.txt").read_text().split()
    results = sorted(p.stem for p in (ev / "data").glob("*.txt"))
    assert results == sorted(val) and (ev / "lidar_table.txt").is_file()
    for line in (ev / "data" / f"{val[0]}.txt").read_text().splitlines():
        assert len(line.split()) == 9 and line.split()[7] == "Car"  # LiDAR box, class, score

    js = tmp_path / "ap.json"
    assert main(["eval", "--gt", str(data / "labels"), "--det", str(ev / "data"), "--split",
                 str(data / "ImageSets" / "val.txt"), "--classes", "Car", "--point-dims", "5",
                 "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "Car AP_R40@0.70 by range" in out and "Car AP@0.70 by points" in out
    table = json.loads(js.read_text())
    assert table["lidar"]["range"]["difficulty"]["levels"] == ["0-30m", "30-50m", "50m+"]
    assert table["lidar"]["points"]["Car"]["AP_R40"] == metrics["lidar"]["points"]["Car"]["AP_R40"]

    pictures = tmp_path / "pictures"
    assert main(["viz", "--checkpoint", str(ckpt), "--data", str(data), "--frames", val[0],
                 "--out", str(pictures)]) == 0
    assert (pictures / f"{val[0]}_bev.png").is_file()
    assert main(["viz", "--det", str(ev / "data"), "--data", str(data), "--frames", val[0],
                 "--out", str(tmp_path / "pictures_det"), "--point-dims", "5"]) == 0
    assert (tmp_path / "pictures_det" / f"{val[0]}_bev.png").is_file()
    # the camera-free options are refused on KITTI label folders, not ignored
    kitti = tmp_path / "kitti_labels"
    kitti.mkdir()
    (kitti / "000000.txt").write_text("Car 0 0 0 0 0 10 10 1.5 1.6 3.9 1 1.7 10 0\n")
    assert main(["eval", "--gt", str(kitti), "--det", str(ev / "data"), "--difficulty",
                 "points"]) == 2
    assert "--difficulty: for camera-free labels" in capsys.readouterr().err
    det = tmp_path / "det"
    assert main(["detect", "--checkpoint", str(ckpt), str(data / "points" / f"{val[0]}.bin"),
                 "--out", str(det)]) == 0  # no calib: LiDAR-frame JSON; dims from the config
    assert json.loads((det / f"{val[0]}.json").read_text())
