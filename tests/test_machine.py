"""parta2.machine: the OpenMP waiting policy the ``parta2`` command runs with, and the CPU's
native bf16 (the RPN's ``bf16_autocast: auto``)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from parta2.cli import main
from parta2.machine import (
    MALLOC_POLICY,
    OPENMP_DEFAULTS,
    apply_malloc_policy,
    apply_openmp_policy,
    cpu_flags,
    has_native_bf16,
    is_glibc,
)

KEYS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")


def test_passive_waiting_unless_the_environment_chooses():
    env = {"PATH": "/bin"}
    assert apply_openmp_policy(env) == OPENMP_DEFAULTS and env["OMP_WAIT_POLICY"] == "PASSIVE"
    for key, value in (("OMP_WAIT_POLICY", "ACTIVE"), ("GOMP_SPINCOUNT", "20000"),
                       ("KMP_BLOCKTIME", "0")):
        env = {key: value}
        assert apply_openmp_policy(env) == {} and env == {key: value}


def test_the_command_sets_it_before_torch_is_imported(monkeypatch):
    for key in KEYS:
        monkeypatch.delenv(key, raising=False)
    with pytest.raises(SystemExit):
        main(["--version"])
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    # the OpenMP runtime reads it when torch loads, so the command's import must not load torch
    code = "import sys, parta2.cli; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


ZEN2 = "processor\t: 0\nflags\t\t: fpu sse sse2 avx avx2 fma\n"
SAPPHIRE = "flags\t\t: avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n"
ZEN4 = "flags\t\t: avx2 avx512f avx512bw avx512_bf16\n"


def test_native_bf16_from_the_cpu_flags():
    assert cpu_flags(ZEN2) == frozenset({"fpu", "sse", "sse2", "avx", "avx2", "fma"})
    assert not has_native_bf16(cpu_flags(ZEN2))
    assert has_native_bf16(cpu_flags(SAPPHIRE)) and has_native_bf16(cpu_flags(ZEN4))
    assert cpu_flags("") == frozenset() and not has_native_bf16(frozenset())


@pytest.mark.parametrize("native", [False, True])
def test_rpn_auto_precision_follows_the_cpu(monkeypatch, native):
    """``bf16_autocast: auto`` resolves by the CPU at build time (``channels_last: auto``
    follows it); an explicit true/false is kept whatever the CPU."""
    import torch

    from parta2.model import backbone
    from parta2.model.config import RPNConfig

    monkeypatch.setattr(backbone, "has_native_bf16", lambda: native)
    small = dict(layer_nums=(1, 1), num_filters=(8, 16), num_upsample_filters=(8, 8))
    auto = backbone.RPNBackbone2D(6, RPNConfig(**small, bf16_autocast="auto", channels_last="auto"))
    assert auto.bf16_autocast == native and auto.channels_last == native
    assert backbone.RPNBackbone2D(6, RPNConfig(**small, bf16_autocast=True)).bf16_autocast
    torch.manual_seed(0)
    plain = backbone.RPNBackbone2D(6, RPNConfig(**small)).eval()
    auto.load_state_dict(plain.state_dict())
    x = torch.randn(1, 6, 8, 10)
    with torch.no_grad():
        a, p = auto.eval()(x), plain(x)
    if native:  # bf16 inside: equal within bf16 rounding
        torch.testing.assert_close(a, p, rtol=0.05, atol=0.05 * float(p.abs().max()))
    else:  # the float32 path itself
        assert torch.equal(a, p)


def test_auto_is_a_config_value_and_others_are_refused():
    from parta2.config import ConfigError, from_dict
    from parta2.model.config import RPNConfig

    assert from_dict(RPNConfig, {"bf16_autocast": "auto"}).bf16_autocast == "auto"
    with pytest.raises(ConfigError, match="bf16_autocast"):
        from_dict(RPNConfig, {"bf16_autocast": "fast"})


@pytest.mark.parametrize("torch_first", [False, True])
def test_importing_parta2_before_torch_sets_the_policy(torch_first):
    """``from parta2 import Detector`` in a fresh process gets passive waiting when parta2 comes
    before torch; after torch it changes nothing (too late for the OpenMP runtime)."""
    first = "import torch; " if torch_first else ""
    code = (f"import os; {first}import parta2; from parta2 import Detector; "
            "print(os.environ.get('OMP_WAIT_POLICY'))")
    env = {k: v for k, v in os.environ.items() if k not in KEYS}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == ("None" if torch_first else "PASSIVE")


FAULTS = """
import resource, sys
import parta2, torch
from parta2.machine import apply_malloc_policy
if sys.argv[1] == "policy":
    assert apply_malloc_policy()
def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    torch.empty(16 << 20).fill_(1.0)  # 64 MB, above glibc's largest mmap threshold
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
for _ in range(10):  # torch's aligned requests reuse a freed block once the heap holds a few
    faults()
print(min(faults() for _ in range(4)))
"""


def _glibc_without_huge_pages() -> bool:
    try:
        thp = open("/sys/kernel/mm/transparent_hugepage/enabled").read()
    except OSError:
        return False
    return is_glibc() and "[always]" not in thp  # 2 MB pages: too few faults to tell


@pytest.mark.skipif(not _glibc_without_huge_pages(), reason="glibc malloc, 4 KiB pages")
def test_large_blocks_are_reused_not_mapped_afresh():
    """With the policy a 64 MB tensor made again takes its pages from the heap (a few page
    faults); without it each one is a fresh mapping (one fault per 4 KiB page, ~16k)."""
    def run(mode):
        clean = {k: v for k, v in os.environ.items()
                 if not k.startswith("MALLOC_") and k not in ("GLIBC_TUNABLES", "LD_PRELOAD",
                                                             "PARTA2_MALLOC")}
        out = subprocess.run([sys.executable, "-c", FAULTS, mode], env=clean,
                             capture_output=True, text=True, check=True)
        return int(out.stdout.split()[-1])

    kept, system = run("policy"), run("system")
    assert kept < 200 and system > 4000, (kept, system)


def test_importing_parta2_leaves_malloc_alone():
    code = "import parta2, parta2.machine as m; print(m._applied_malloc is None)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split()[-1] == "True"


def test_malloc_policy_leaves_a_chosen_allocator_alone():
    calls = []

    def mallopt(code, value):
        calls.append((code, value))
        return 1

    assert apply_malloc_policy({}, mallopt=mallopt) == MALLOC_POLICY
    assert calls == [(-4, 0), (-1, 1 << 30)]
    for env in ({"PARTA2_MALLOC": "system"}, {"MALLOC_ARENA_MAX": "2"},
                {"GLIBC_TUNABLES": "glibc.malloc.mmap_max=1"},
                {"LD_PRELOAD": "/usr/lib/libjemalloc.so.2"}):
        calls.clear()
        assert apply_malloc_policy(env, mallopt=mallopt) == {} and calls == []
    assert apply_malloc_policy({}, mallopt=lambda c, v: 0) == {}  # refused: nothing set
