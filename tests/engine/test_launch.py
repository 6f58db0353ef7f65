"""engine.launch.train_processes: several training processes from one call (no torchrun).

Two spawned 1-thread processes of batch 1 must end where one process of batch 2 does
(the toy model has no BatchNorm and no dropout; see test_distributed.py), and a child's
failure must come back to the caller as an error that names its cause.
"""

from __future__ import annotations

import os

import pytest
import torch
from engine_toy import ToyModel, fail_on_rank_one, toy_components, toy_config

from parta2.engine.build import Components
from parta2.engine.checkpoint import load_checkpoint
from parta2.engine.launch import train_processes
from parta2.engine.train import seed_everything, train
from parta2.errors import Parta2Error
from parta2.machine import usable_cores

STEPS = 2
OVER = ["train.weight_decay=0.0", "train.grad_clip=0"]


def test_two_processes_end_where_one_with_double_batch_does(tmp_path):
    result = train_processes(toy_config(OVER + ["train.batch_size=1"]), tmp_path,
                             tmp_path / "two", nprocs=2,
                             components=toy_components(dropout=0.0, drop=False),
                             max_steps=STEPS, progress=False)
    single = train(toy_config(OVER + ["train.batch_size=2"]), tmp_path, tmp_path / "one",
                   components=toy_components(dropout=0.0, drop=False), max_steps=STEPS,
                   progress=False, device="cpu")
    assert result.rank == 0 and result.step == STEPS == single.step
    assert result.last_checkpoint == tmp_path / "two" / "checkpoints" / "last.pt"
    a, b = load_checkpoint(result.last_checkpoint), load_checkpoint(single.last_checkpoint)
    assert a["progress"]["world_size"] == 2
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-5, atol=1e-6)
    seed_everything(0)  # the initial weights every rank started from
    assert all(not torch.equal(v, a["model"][k])
               for k, v in ToyModel(dropout=0.0).state_dict().items())


def test_one_process_trains_here(tmp_path):
    result = train_processes(toy_config(), tmp_path, tmp_path / "run", nprocs=1,
                             components=toy_components(), max_steps=1, progress=False)
    assert result.step == 1 and result.last_checkpoint.is_file()
    with pytest.raises(Parta2Error, match="must be >= 1"):
        train_processes(toy_config(), tmp_path, tmp_path / "x", nprocs=0)


def test_a_user_error_in_the_children_comes_back_as_it_was(tmp_path):
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "last.pt").write_bytes(b"a run was here")
    with pytest.raises(Parta2Error, match="already holds a run") as info:
        train_processes(toy_config(), tmp_path, tmp_path / "run", nprocs=2,
                        components=toy_components(), max_steps=1, progress=False)
    assert "training process" not in str(info.value)  # the child's own message, unwrapped


def test_a_bug_in_one_child_names_its_rank_and_traceback(tmp_path):
    base = toy_components()
    components = Components(fail_on_rank_one, base.build_dataset, base.make_loader)
    with pytest.raises(Parta2Error, match=r"training process 1 of 2 failed") as info:
        train_processes(toy_config(), tmp_path, tmp_path / "run", nprocs=2,
                        components=components, max_steps=1, progress=False)
    assert "rank one cannot build its model" in str(info.value)
    assert "fail_on_rank_one" in str(info.value)  # the traceback


def test_usable_cores_counts_this_process_affinity():
    assert 1 <= usable_cores() <= (os.cpu_count() or 1)


def test_ctrl_c_in_the_caller_stops_the_children_after_their_step(tmp_path):
    import signal
    import threading
    import time

    run = tmp_path / "run"

    def interrupt_once_training() -> None:  # as a terminal's Ctrl-C or a notebook's interrupt
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            log = run / "metrics.jsonl"
            if log.is_file() and log.read_text().strip():
                break
            time.sleep(0.1)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=interrupt_once_training, daemon=True).start()
    result = train_processes(toy_config(["train.epochs=20", "train.batch_size=1"]), tmp_path,
                             run, nprocs=2, components=toy_components(sleep=0.3),
                             progress=False)
    assert not result.finished and 1 <= result.step < 120  # 20 epochs x 6 steps
    assert load_checkpoint(result.last_checkpoint)["progress"]["step"] == result.step
