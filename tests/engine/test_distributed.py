"""DDP (gloo, CPU): 2 processes x batch 1 == 1 process x batch 2 after the same steps.

The toy model has no BatchNorm (batch statistics over 1 vs 2 frames would
differ by design) and no dropout (different RNG streams per process), and the
toy collate's batch-level randomness is off; what remains must agree to float
tolerance: the averaged gradient (Adam's first moment is 0.1 x gradient after
one step, so a sum instead of a mean would show), the parameters, the data
order (the seeded sampler shards perm[r::2]).
"""

from __future__ import annotations

import torch
import torch.multiprocessing as mp
from engine_toy import ToyModel, ddp_worker, toy_components, toy_config

from parta2.engine.checkpoint import load_checkpoint
from parta2.engine.train import seed_everything, train

STEPS = 2


def test_two_processes_match_one_with_double_batch(tmp_path):
    over = ["train.weight_decay=0.0", "train.grad_clip=0"]
    mp.spawn(ddp_worker, nprocs=2, join=True,
             args=(2, str(tmp_path / "init"), str(tmp_path), str(tmp_path / "ddp"),
                   over + ["train.batch_size=1"], STEPS))
    single = train(toy_config(over + ["train.batch_size=2"]), tmp_path, tmp_path / "one",
                   components=toy_components(dropout=0.0, drop=False), max_steps=STEPS,
                   progress=False, device="cpu")
    a = load_checkpoint(tmp_path / "ddp" / "checkpoints" / "last.pt")
    b = load_checkpoint(single.last_checkpoint)
    assert a["progress"]["step"] == b["progress"]["step"] == STEPS
    assert a["progress"]["world_size"] == 2 and len(a["rng"]) == 2
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-5, atol=1e-6)
    for i, state in a["optimizer"]["state"].items():
        for k in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(state[k], b["optimizer"]["state"][i][k],
                                       rtol=1e-4, atol=1e-9)
    # and the comparison is not vacuous: the parameters moved away from the initial ones
    seed_everything(0)
    init = ToyModel(dropout=0.0).state_dict()
    assert all(not torch.equal(v, b["model"][k]) for k, v in init.items())
