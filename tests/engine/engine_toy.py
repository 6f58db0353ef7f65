"""A toy model / dataset / collate honouring the engine's interfaces (tests only).

* :class:`ToyDataset`: ``Frame`` s of random points (fixed per index) with a
  per-sample "augmentation" (flip + scaling) drawn from a generator seeded
  by ``(seed, epoch, index)``, like the real dataset (``set_epoch``).
* :func:`toy_collate`: stacks the points as "voxels" and, in training,
  drops a random 10 % of them with the batch generator (batch-level randomness).
* :class:`ToyModel`: a per-point MLP with dropout; train mode returns
  ``Losses`` (each term a *mean over frames* of per-frame means, so that
  2 processes x batch 1 average to the same gradient as 1 x batch 2); eval
  mode returns one ``Detections`` per frame. No BatchNorm (its batch statistics would make
  the distributed comparison differ), optional dropout.

Imported as the top-level module ``engine_toy`` (tests/engine/conftest.py puts
this folder on sys.path) so that spawned processes can unpickle it.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from parta2.engine.build import Components
from parta2.structures import Batch, Detections, Frame, Losses


class ToyDataset:
    def __init__(self, num_frames: int = 12, seed: int = 0, points: int = 64) -> None:
        self.num_frames, self.seed, self.points = num_frames, seed, points
        self.training = True
        self._epoch = torch.zeros(1, dtype=torch.int64).share_memory_()  # seen by workers

    @property
    def epoch(self) -> int:
        return int(self._epoch[0])

    def set_epoch(self, epoch: int) -> None:
        self._epoch[0] = epoch

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, index: int) -> Frame:
        base = np.random.default_rng([self.seed, index])
        pts = base.uniform(-10, 10, size=(self.points, 4)).astype(np.float32)
        aug = np.random.default_rng([self.seed, self.epoch, index, 7])
        if aug.random() < 0.5:
            pts[:, 1] = -pts[:, 1]
        pts[:, :3] *= np.float32(aug.uniform(0.95, 1.05))
        box = np.array([[pts[0, 0], pts[0, 1], 0.0, 4.0, 1.6, 1.5, 0.3]], np.float32)
        return Frame(frame_id=f"{index:06d}", points=pts, gt_boxes=box,
                     gt_names=np.array(["Car"]), gt_labels=np.array([1]))


def toy_collate(frames, data_cfg, training, generator=None, drop: bool = True) -> Batch:
    feats, coords = [], []
    for b, f in enumerate(frames):
        pts = torch.from_numpy(f.points)
        if training and generator is not None and drop:
            keep = torch.rand(len(pts), generator=generator) > 0.1
            pts = pts[keep]
        feats.append(pts)
        c = torch.zeros((len(pts), 4), dtype=torch.int64)
        c[:, 0] = b
        coords.append(c)
    gt = torch.stack([torch.from_numpy(f.gt_boxes) for f in frames])
    labels = torch.ones(gt.shape[:2], dtype=torch.int64)
    v = torch.cat(feats)
    return Batch(
        batch_size=len(frames), voxel_features=v, voxel_coords=torch.cat(coords),
        voxel_num_points=torch.ones(len(v), dtype=torch.int64), voxel_centers=v[:, :3].clone(),
        gt_boxes=gt, gt_labels=labels, spatial_shape=(1, 1, 1), voxel_size=(1.0, 1.0, 1.0),
        point_cloud_range=(-10.0, -10.0, -10.0, 10.0, 10.0, 10.0),
        frame_ids=[f.frame_id for f in frames], calibs=[f.calib for f in frames],
        image_sizes=[f.image_size for f in frames], frames=[] if training else list(frames),
    )


class ToyModel(nn.Module):
    def __init__(self, dropout: float = 0.2, nan_after: int | None = None,
                 sleep: float = 0.0) -> None:
        super().__init__()
        self.sleep = sleep  # seconds per training forward (to interrupt a run in flight)
        self.mlp = nn.Sequential(nn.Linear(4, 32), nn.ReLU(), nn.Dropout(dropout), nn.Linear(32, 8))
        self.seg = nn.Linear(8, 1)
        self.box = nn.Linear(8, 7)
        self.nan_after = nan_after  # from this forward call on, the loss is NaN (tests)
        self.calls = 0

    def forward(self, batch: Batch):
        feats = self.mlp(batch.voxel_features / 10.0)  # (V, 8)
        b = batch.voxel_coords[:, 0]
        counts = torch.bincount(b, minlength=batch.batch_size).clamp(min=1).to(feats.dtype)
        seg = self.seg(feats).squeeze(1)  # (V,)
        target = torch.sin(batch.voxel_features[:, 0]) * 0.5 + 0.5
        per_point = (seg - target) ** 2
        per_frame_seg = torch.zeros(batch.batch_size, dtype=feats.dtype).index_add_(0, b, per_point)
        pooled = torch.zeros(batch.batch_size, 8, dtype=feats.dtype).index_add_(0, b, feats)
        pooled = pooled / counts[:, None]  # (B, 8)
        pred_box = self.box(pooled)  # (B, 7)
        if self.training:
            self.calls += 1
            if self.sleep:
                import time

                time.sleep(self.sleep)
            seg_loss = (per_frame_seg / counts).mean()
            box_loss = nn.functional.smooth_l1_loss(pred_box, batch.gt_boxes[:, 0] / 5.0)
            if self.nan_after is not None and self.calls > self.nan_after:
                seg_loss = seg_loss * float("nan")
            return Losses(seg=seg_loss, roi_box=box_loss)
        out = []
        centres = torch.zeros(batch.batch_size, 3).index_add_(0, b, batch.voxel_centers)
        centres = centres / counts[:, None]
        for i in range(batch.batch_size):  # one car at the frame's mean point, learned heading
            box = torch.cat([centres[i], torch.tensor([4.0, 1.6, 1.5]), pred_box[i, 6:]])
            out.append(Detections(boxes=box[None].detach(), scores=torch.sigmoid(pred_box[i, :1]),
                                  labels=torch.ones(1, dtype=torch.int64), names=["Car"],
                                  frame_id=batch.frame_ids[i]))
        return out


class ToyCollator:
    """Like ``FrameCollator``: the batch generator is seeded from (epoch, frame ids)."""

    def __init__(self, dataset: ToyDataset, training: bool, drop: bool) -> None:
        self.dataset, self.training, self.drop = dataset, training, drop

    def __call__(self, frames):
        ids = [int(f.frame_id) for f in frames]
        g = torch.Generator().manual_seed(
            int(np.random.SeedSequence([self.dataset.epoch, *ids]).generate_state(1)[0]))
        return toy_collate(frames, None, self.training, g, drop=self.drop)


def _toy_model(cfg, dropout: float = 0.2, nan_after: int | None = None,
               sleep: float = 0.0) -> ToyModel:
    return ToyModel(dropout=dropout, nan_after=nan_after, sleep=sleep)


def _toy_dataset(cfg, root: Path, split: str, training: bool, num_frames: int = 12):
    ds = ToyDataset(num_frames=num_frames, seed=cfg.data.seed)
    ds.training = training
    return ds


def _toy_loader(dataset, cfg, batch_size, num_workers, sampler=None, drop: bool = True,
                loader_generator: bool = True):
    gen = torch.Generator().manual_seed(cfg.train.seed) if loader_generator else None
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
                      collate_fn=ToyCollator(dataset, dataset.training, drop), generator=gen,
                      persistent_workers=num_workers > 0)


def fail_on_rank_one(cfg) -> ToyModel:
    """A ``build_model`` that fails in the process of ``LOCAL_RANK`` 1 only (launch tests)."""
    import os

    if os.environ.get("LOCAL_RANK") == "1":
        raise RuntimeError("rank one cannot build its model")
    return ToyModel()


def toy_model_on_real_data(nan_after: int | None = None) -> Components:
    """The toy model with parta2's KittiDataset and DataLoader (real frames, real collate).
    Picklable (module-level functions), so spawned training processes can take it."""
    from parta2.engine.build import default_components

    real = default_components()
    return Components(partial(_toy_model, nan_after=nan_after), real.build_dataset,
                      real.make_loader)


def toy_components(num_frames: int = 12, dropout: float = 0.2, nan_after: int | None = None,
                   drop: bool = True, sleep: float = 0.0, loader_generator: bool = True
                   ) -> Components:
    """The toy model, dataset and loader; picklable (module-level functions).

    ``loader_generator=False``: DataLoaders without their own generator, which draw their
    worker base seed from the global torch RNG at every ``iter()`` (the engine must shield
    the model's RNG stream from that)."""
    return Components(partial(_toy_model, dropout=dropout, nan_after=nan_after, sleep=sleep),
                      partial(_toy_dataset, num_frames=num_frames),
                      partial(_toy_loader, drop=drop, loader_generator=loader_generator))


def toy_config(overrides: list[str] | None = None):
    from parta2.engine.config import load_config

    base = ["train.epochs=3", "train.batch_size=2", "train.num_workers=0", "train.eval_split=",
            "train.log_every=1", "train.plot=false", "train.lr=0.01"]
    return load_config(None, base + list(overrides or []))


def toy_checkpoint_in(tmp: Path) -> Path:
    """``last.pt`` of a 2-step toy run in ``tmp/run`` (for the detect / CLI tests)."""
    from parta2.engine.train import train

    res = train(toy_config(["train.epochs=1"]), tmp, tmp / "run", components=toy_components(),
                max_steps=2, progress=False)
    return res.last_checkpoint


def ddp_worker(rank: int, world: int, init_file: str, data: str, run: str, overrides: list[str],
               max_steps: int) -> None:
    """One process of the distributed test: gloo group from a file, then train()."""
    import torch.distributed as dist

    from parta2.engine.train import train

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank,
                            world_size=world)
    try:
        train(toy_config(overrides), data, run, components=toy_components(dropout=0.0, drop=False),
              max_steps=max_steps, progress=False, device="cpu")
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def run_in_subprocess_main() -> None:
    """``python engine_toy.py DATA RUN OVERRIDES...``: a slow toy run (interrupt tests)."""
    import sys

    from parta2.engine.train import train

    data, run, *over = sys.argv[1:]
    torch.set_num_threads(1)
    train(toy_config(over), data, run, components=toy_components(sleep=0.15), progress=False)


def params_of(model_or_path) -> dict[str, torch.Tensor]:
    """State dict of a module, or the model state inside a checkpoint file."""
    if isinstance(model_or_path, nn.Module):
        return {k: v.detach().clone() for k, v in model_or_path.state_dict().items()}
    ckpt = torch.load(model_or_path, map_location="cpu", weights_only=True)
    return ckpt["model"]


if __name__ == "__main__":
    run_in_subprocess_main()
