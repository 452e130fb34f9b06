"""``--precision auto`` on a CPU: bf16 only where the CPU computes it natively (emulated bf16 ran a
conv step 20x slower than fp32 on an AVX2-only AMD EPYC; on AMX it was 2-5x faster)."""

import pytest
import torch

from laptnet_cli import device
from laptnet_cli.errors import LaptnetError


@pytest.mark.parametrize(("flags", "expected"), [
    ("fpu sse2 avx2 fma", False),
    ("fpu avx2 avx512f avx512bw", False),  # AVX-512 without its bf16 instructions: emulated
    ("fpu avx512f avx512_bf16", True),
    ("fpu avx512f amx_bf16 amx_tile", True),
])
def test_fast_bf16_is_read_from_the_cpu_flags(tmp_path, flags, expected):
    info = tmp_path / "cpuinfo"
    info.write_text(f"processor\t: 0\nmodel name\t: some cpu\nflags\t\t: {flags}\n\nprocessor\t: 1\n")
    assert device.cpu_has_fast_bf16(str(info)) is expected


def test_no_cpuinfo_means_no_fast_bf16(tmp_path):
    assert device.cpu_has_fast_bf16(str(tmp_path / "missing")) is False


@pytest.mark.parametrize(("fast", "expected"), [(True, "bf16"), (False, "fp32")])
def test_auto_precision_on_cpu_follows_the_cpu(monkeypatch, fast, expected):
    monkeypatch.setattr(device, "cpu_has_fast_bf16", lambda: fast)
    cpu = torch.device("cpu")
    assert device.resolve_precision("auto", cpu) == expected
    assert device.resolve_precision("bf16", cpu) == "bf16"  # asked for: given, fast or not
    assert device.resolve_precision("fp32", cpu) == "fp32"
    with pytest.raises(LaptnetError, match="fp16 needs CUDA"):
        device.resolve_precision("fp16", cpu)
