"""ThreadGovernor: intra-op threads by what the other processes leave free."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import parta2.engine.threads as threads_mod
from parta2.engine.threads import ThreadGovernor, read_cpu_busy, read_self_cpu

HAS_PROC = Path("/proc/self/stat").is_file() and Path("/proc/stat").is_file()


class FakeMachine:
    """A clock and CPU counters advanced by hand (seconds)."""

    def __init__(self) -> None:
        self.t, self.busy, self.own = 0.0, 0.0, 0.0
        self.applied: list[int] = []

    def run(self, seconds: float, own_cores: float, other_cores: float) -> None:
        self.t += seconds
        self.own += own_cores * seconds
        self.busy += (own_cores + other_cores) * seconds

    def governor(self, max_threads: int = 2, cpus: int | None = None, **kw) -> ThreadGovernor:
        return ThreadGovernor(max_threads, cpus=cpus or max_threads, enabled=True,
                              busy=lambda: self.busy,
                              own=lambda: self.own, clock=lambda: self.t,
                              set_threads=self.applied.append, **kw)


def test_two_cores_give_a_thread_to_a_busy_neighbour_and_take_it_back():
    m = FakeMachine()
    g = m.governor()
    m.run(1.0, own_cores=1.8, other_cores=0.0)
    assert g.decide() == 2 and g.others == pytest.approx(0.0)
    m.run(1.0, own_cores=1.0, other_cores=1.0)  # a neighbour takes a core
    assert g.decide() == 1 and g.others == pytest.approx(1.0)
    m.run(1.0, own_cores=1.0, other_cores=0.45)  # between the thresholds: stays
    assert g.decide() == 1
    m.run(1.0, own_cores=1.0, other_cores=0.1)  # the neighbour is gone
    assert g.decide() == 2
    m.run(1.0, own_cores=1.6, other_cores=0.45)  # between the thresholds: stays
    assert g.decide() == 2
    m.run(1.0, own_cores=1.0, other_cores=0.7)
    assert g.decide() == 1


def test_short_windows_keep_the_choice_and_grow():
    m = FakeMachine()
    g = m.governor(interval=0.5)
    m.run(0.2, own_cores=1.0, other_cores=1.0)
    assert g.decide() == 2 and g.others is None  # 0.2 s: too short to judge
    m.run(0.4, own_cores=1.0, other_cores=1.0)
    assert g.decide() == 1 and g.others == pytest.approx(1.0)  # the 0.6 s window


@pytest.mark.parametrize("others, expected", [(0.0, 4), (0.5, 4), (1.0, 3), (2.0, 2),
                                              (3.5, 1), (8.0, 1)])
def test_more_cores_leave_what_the_others_do_not_use(others, expected):
    m = FakeMachine()
    g = m.governor(max_threads=4)
    m.run(1.0, own_cores=2.0, other_cores=others)
    assert g.decide() == expected


def test_from_an_intermediate_count_it_steps_both_ways():
    m = FakeMachine()
    g = m.governor(max_threads=4)
    m.run(1.0, own_cores=2.0, other_cores=2.0)
    assert g.decide() == 2
    m.run(1.0, own_cores=2.0, other_cores=1.0)  # 1 free CPU beside the 2 threads
    assert g.decide() == 3
    m.run(1.0, own_cores=3.0, other_cores=1.5)  # within the band around 3 threads: stays
    assert g.decide() == 3
    m.run(1.0, own_cores=3.0, other_cores=0.1)
    assert g.decide() == 4


def test_idle_cpus_beyond_its_threads_are_left_to_the_others():
    """2 threads on 4 CPUs: a neighbour using 2 of them takes nothing from the governor."""
    m = FakeMachine()
    g = m.governor(max_threads=2, cpus=4)
    m.run(1.0, own_cores=2.0, other_cores=2.0)
    assert g.decide() == 2
    m.run(1.0, own_cores=2.0, other_cores=2.5)  # within DOWN of a core: stays
    assert g.decide() == 2
    m.run(1.0, own_cores=2.0, other_cores=3.0)
    assert g.decide() == 1
    m.run(1.0, own_cores=1.0, other_cores=2.5)  # 0.5 of a CPU free beside the thread: stays
    assert g.decide() == 1
    m.run(1.0, own_cores=1.0, other_cores=2.0)  # a whole CPU free again
    assert g.decide() == 2

def test_applied_sets_and_restores_torch_threads(two_threads):
    m = FakeMachine()
    g = ThreadGovernor(2, enabled=True, busy=lambda: m.busy, own=lambda: m.own,
                       clock=lambda: m.t)
    m.run(1.0, own_cores=1.0, other_cores=1.0)
    with g.applied() as n:
        inside = torch.get_num_threads()
    assert n == 1 and inside == 1 and torch.get_num_threads() == 2
    m.run(1.0, own_cores=1.0, other_cores=0.0)
    with g.applied() as n:
        assert n == 2 and torch.get_num_threads() == 2


def test_applied_restores_the_threads_after_an_exception(two_threads):
    m = FakeMachine()
    g = ThreadGovernor(2, enabled=True, busy=lambda: m.busy, own=lambda: m.own,
                       clock=lambda: m.t)
    m.run(1.0, own_cores=1.0, other_cores=1.0)
    with pytest.raises(KeyboardInterrupt):
        with g.applied() as n:
            assert n == 1 and torch.get_num_threads() == 1
            raise KeyboardInterrupt
    assert torch.get_num_threads() == 2


def test_applied_never_raises_the_callers_threads():
    m = FakeMachine()
    g = m.governor(max_threads=4)
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # lowered by the caller after the governor was made
    try:
        m.run(1.0, own_cores=1.0, other_cores=0.0)
        with g.applied() as n:
            assert n == 1 and torch.get_num_threads() == 1
        assert m.applied == []
    finally:
        torch.set_num_threads(before)


def test_disabled_or_single_thread_never_changes_anything(monkeypatch, two_threads):
    m = FakeMachine()
    for g in (m.governor(max_threads=1),
              ThreadGovernor(2, enabled=False, busy=lambda: m.busy, own=lambda: m.own,
                             clock=lambda: m.t, set_threads=m.applied.append)):
        m.run(1.0, own_cores=1.0, other_cores=1.0)
        with g.applied() as n:
            assert n == torch.get_num_threads() == 2  # what the block runs on
    assert m.applied == []
    monkeypatch.setenv("PARTA2_ADAPTIVE_THREADS", "0")
    assert not ThreadGovernor(2).enabled
    monkeypatch.setenv("PARTA2_ADAPTIVE_THREADS", "1")
    assert ThreadGovernor(2).enabled


def test_without_counters_it_keeps_its_threads_until_they_come(two_threads):
    m = FakeMachine()
    readable = [False]
    g = ThreadGovernor(2, enabled=True, busy=lambda: m.busy if readable[0] else None,
                       own=lambda: m.own, clock=lambda: m.t, set_threads=m.applied.append)
    m.run(1.0, own_cores=1.0, other_cores=1.0)
    with g.applied() as n:
        assert n == 2
    readable[0] = True
    assert g.decide() == 2  # the first readable sample starts a window
    m.run(1.0, own_cores=1.0, other_cores=1.0)
    assert g.decide() == 1 and m.applied == []


def test_proc_readers_parse_the_files(tmp_path):
    tick = threads_mod._TICK
    stat = tmp_path / "stat"
    #            user nice system idle iowait irq softirq steal guest guest_nice
    stat.write_text("cpu  30 0 10 500 5 0 0 0 0 0\n"
                    "cpu0 10 0 5 250 2 1 1 2 7 0\n"
                    "cpu1 20 0 5 250 3 0 0 0 0 0\n"
                    "intr 12345\n")
    assert read_cpu_busy({0}, str(stat)) == pytest.approx(19 / tick)  # guest is inside user
    assert read_cpu_busy({0, 1}, str(stat)) == pytest.approx(44 / tick)
    assert read_cpu_busy({5}, str(stat)) == 0.0
    assert read_cpu_busy(None, str(tmp_path / "missing")) is None
    (tmp_path / "bad").write_text("cpu0 10 x\n")
    assert read_cpu_busy(None, str(tmp_path / "bad")) is None
    me = tmp_path / "self"
    fields = ["S"] + ["0"] * 10 + ["123", "45"] + ["0"] * 30
    me.write_text("4242 (a (b) c) " + " ".join(fields) + "\n")
    assert read_self_cpu(str(me)) == pytest.approx(168 / tick)
    me.write_text("4242 (cut short) S 1 2\n")
    assert read_self_cpu(str(me)) is None


@pytest.mark.skipif(not HAS_PROC, reason="needs Linux /proc")
def test_a_real_busy_neighbour_takes_a_thread():
    spinner = subprocess.Popen([sys.executable, "-c",
                                "import time\nt = time.time()\nwhile time.time() - t < 5: pass"])
    try:
        time.sleep(0.3)
        g = ThreadGovernor(2, cpus=2, enabled=True, interval=0.5, set_threads=lambda n: None)
        time.sleep(1.0)
        assert g.decide() == 1, f"others used {g.others} cores"
        assert g.others >= 0.6
    finally:
        spinner.kill()
        spinner.wait()


@pytest.mark.skipif(not HAS_PROC, reason="needs Linux /proc")
def test_own_cpu_time_is_what_this_process_ran():
    before, t = read_self_cpu(), time.process_time()
    while time.process_time() - t < 0.3:  # 0.3 s of this process's own CPU time
        pass
    assert read_self_cpu() - before == pytest.approx(0.3, abs=0.05)


def test_detector_runs_each_frame_on_the_governed_threads(two_threads):
    from engine_toy import ToyModel

    from parta2.engine.config import Config
    from parta2.engine.inference import Detector

    model = ToyModel()
    seen: list[int] = []
    model.register_forward_pre_hook(lambda mod, args: seen.append(torch.get_num_threads()))
    det = Detector(model, Config(), device=torch.device("cpu"))
    m = FakeMachine()
    det._governor = ThreadGovernor(2, enabled=True, busy=lambda: m.busy, own=lambda: m.own,
                                   clock=lambda: m.t)
    pts = torch.rand(200, 4) * torch.tensor([40.0, 40.0, 3.0, 1.0]) - torch.tensor(
        [0.0, 20.0, 2.0, 0.0])
    det.detect(pts)
    m.run(1.0, own_cores=1.0, other_cores=1.0)  # a neighbour took a core meanwhile
    det.detect(pts)
    assert seen == [2, 1] and torch.get_num_threads() == 2


@pytest.mark.parametrize("adaptive", [True, False])
def test_training_runs_each_step_under_the_governor(tmp_path, monkeypatch, two_threads,
                                                   adaptive):
    from engine_toy import toy_components, toy_config

    import parta2.engine.train as train_mod

    made: list[ThreadGovernor] = []
    steps: list[int] = []

    class Recording(ThreadGovernor):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append(self)

        @contextlib.contextmanager
        def applied(self):
            with super().applied() as n:
                steps.append(n)
                yield n

    monkeypatch.setattr(train_mod, "ThreadGovernor", Recording)
    monkeypatch.delenv("PARTA2_ADAPTIVE_THREADS", raising=False)
    cfg = toy_config(["train.epochs=1", "train.batch_size=4", "train.eval_split=",
                      f"train.adaptive_threads={str(adaptive).lower()}"])
    res = train_mod.train(cfg, tmp_path / "data", tmp_path / "run",
                          components=toy_components(num_frames=12), progress=False)
    assert res.step == 3 and len(steps) == 3 and set(steps) <= {1, 2}
    assert len(made) == 1 and made[0].max_threads == 2 and made[0].enabled == adaptive
    assert torch.get_num_threads() == 2  # the run leaves the process's count as it was
