"""Issue 24: the per-CPU speed defaults of laptnet_cli.device (threads, loader workers, layout,
Adam's kernel) and ``cuda:N`` device names (issue 23 item 11). No timing is asserted here:
bench/bench_train.py measures, docs/train.md has the figures."""

import pytest
import torch

from laptnet_cli import device
from laptnet_cli.errors import LaptnetError

CPU = torch.device("cpu")


@pytest.mark.parametrize(("name", "expected"), [
    ("auto", ("auto", None)), ("cpu", ("cpu", None)), ("cuda", ("cuda", None)), ("cuda:0", ("cuda", 0)),
    ("cuda:3", ("cuda", 3)), ("CUDA:1", ("cuda", 1)),
])
def test_device_names(name, expected):
    assert device.parse_device_name(name) == expected


@pytest.mark.parametrize("name", ["gpu", "cuda:", "cuda:-1", "cuda:x", "cpu:0", "mps", ""])
def test_bad_device_names_are_refused(name):
    with pytest.raises(LaptnetError, match="--device"):
        device.parse_device_name(name)


def test_cuda_without_a_gpu_is_refused(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for name in ("cuda", "cuda:1"):
        with pytest.raises(LaptnetError, match="no CUDA device"):
            device.resolve_device(name, device.Dist())
    assert device.resolve_device("auto", device.Dist()) == CPU
    assert device.resolve_device("cpu", device.Dist()) == CPU


@pytest.fixture
def two_gpus(monkeypatch):
    chosen = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "set_device", chosen.append)
    return chosen


def test_cuda_n_picks_that_gpu(two_gpus):
    assert device.resolve_device("cuda:1", device.Dist()) == torch.device("cuda", 1)
    assert device.resolve_device("cuda", device.Dist()) == torch.device("cuda", 0)
    assert device.resolve_device("auto", device.Dist()) == torch.device("cuda", 0)
    assert two_gpus == [1, 0, 0]
    with pytest.raises(LaptnetError, match="2 CUDA device"):
        device.resolve_device("cuda:2", device.Dist())


def test_under_torchrun_each_rank_takes_its_local_gpu(two_gpus):
    rank1 = device.Dist(rank=1, world=2, local_rank=1)
    assert device.resolve_device("cuda", rank1) == torch.device("cuda", 1)
    assert device.resolve_device("auto", rank1) == torch.device("cuda", 1)
    with pytest.raises(LaptnetError, match="LOCAL_RANK"):
        device.resolve_device("cuda:0", rank1)


def test_set_threads_sets_and_defaults_to_the_cores():
    before = torch.get_num_threads()
    try:
        assert device.set_threads(1) == 1 and torch.get_num_threads() == 1
        assert device.set_threads() == device.available_cores() == torch.get_num_threads()
        with pytest.raises(LaptnetError, match="--threads"):
            device.set_threads(0)
    finally:
        torch.set_num_threads(before)


def test_available_cores_counts_each_core_once():
    import os

    assert 1 <= device.available_cores() <= len(os.sched_getaffinity(0))


@pytest.mark.parametrize(("fast", "precision", "expected"), [
    (False, "fp32", False),  # AVX2-only CPU: NCHW fp32 kernels
    (False, "bf16", True),  # bf16 asked for: the layout of the bf16 path, as before
    (True, "bf16", True),  # AMX / AVX512-BF16: as before
    (True, "fp32", True),
])
def test_channels_last_where_bf16_is_native(monkeypatch, fast, precision, expected):
    monkeypatch.setattr(device, "cpu_has_fast_bf16", lambda: fast)
    assert device.channels_last_pays(CPU, precision) is expected


def test_channels_last_on_cuda():
    assert device.channels_last_pays(torch.device("cuda", 0), "bf16") is True
    assert device.channels_last_pays(torch.device("cuda", 0), "fp32") is True


@pytest.mark.parametrize(("cores", "expected"), [(1, 0), (2, 0), (4, 0), (6, 1), (8, 1), (16, 2), (64, 2)])
def test_cpu_loader_workers_leave_the_step_its_cores(monkeypatch, cores, expected):
    monkeypatch.setattr(device, "available_cores", lambda: cores)
    monkeypatch.setattr(device, "cpu_has_fast_bf16", lambda: False)
    assert device.default_loader_workers(CPU) == expected


def test_where_bf16_is_native_workers_and_threads_stay_as_measured_there(monkeypatch):
    from laptnet_cli.runtime import default_workers

    monkeypatch.setattr(device, "cpu_has_fast_bf16", lambda: True)
    assert device.default_loader_workers(CPU) == min(2, default_workers())
    before = torch.get_num_threads()
    assert device.threads_for_step(CPU, 2) == before == torch.get_num_threads()


def test_fused_adam_takes_the_same_steps():
    """adam_options' kernel: the same update as torch's default Adam up to float rounding."""
    torch.manual_seed(0)
    shapes = [(16, 3, 7, 7), (16,), (32, 16, 3, 3), (5,)]
    start = [torch.randn(s) for s in shapes]
    result = {}
    for name, options in (("default", {}), ("chosen", device.adam_options(CPU))):
        params = [p.clone().requires_grad_() for p in start]
        opt = torch.optim.Adam(params, lr=1e-2, weight_decay=1e-7, **options)
        g = torch.Generator().manual_seed(1)
        for _ in range(20):
            for p in params:
                p.grad = torch.randn(p.shape, generator=g)
            opt.step()
        result[name] = params
    for a, b in zip(result["default"], result["chosen"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("cores", "workers", "expected"), [(2, 0, 2), (2, 2, 1), (8, 1, 7), (1, 1, 1)])
def test_step_threads_leave_the_workers_their_cores(monkeypatch, cores, workers, expected):
    monkeypatch.setattr(device, "available_cores", lambda: cores)
    assert device.step_threads(CPU, workers) == expected
    assert device.step_threads(torch.device("cuda", 0), workers) == cores


def test_threads_for_step_never_raises_a_lower_setting(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.setattr(device, "available_cores", lambda: 2)
    monkeypatch.setattr(device, "cpu_has_fast_bf16", lambda: False)
    try:
        torch.set_num_threads(1)
        assert device.threads_for_step(CPU, 0) == 1 == torch.get_num_threads()  # the caller's 1 is kept
        torch.set_num_threads(2)
        assert device.threads_for_step(CPU, 1) == 1 == torch.get_num_threads()  # a worker takes a core
        assert device.threads_for_step(CPU, 1, threads=2) == 2 == torch.get_num_threads()  # asked for
    finally:
        torch.set_num_threads(before)


def test_an_nchw_decoder_reads_the_pooled_view_as_nchw(monkeypatch):
    """The BEV map pooling gives is a channels_last view; an NCHW decoder copies it (same values),
    a channels_last decoder reads it as it is."""
    from laptnet_cli.model.decoder import BevDecoder

    torch.manual_seed(0)
    decoder = BevDecoder(8, 2, 4).eval()
    view = torch.randn(1, 16, 16, 8).permute(0, 3, 1, 2)  # (B, C, H, W) channels_last strides
    seen = []
    monkeypatch.setattr(decoder.conv1, "forward", lambda x, f=decoder.conv1.forward: seen.append(x) or f(x))
    with torch.no_grad():
        nchw = decoder(view)
        assert seen[-1].is_contiguous()
        decoder.to(memory_format=torch.channels_last)
        cl = decoder(view)
        assert not seen[-1].is_contiguous()
    torch.testing.assert_close(nchw, cl, rtol=1e-4, atol=1e-5)


FAULTS_CHILD = """
import gc, resource, sys, torch
from laptnet_cli.device import keep_step_memory
kept = keep_step_memory(torch.device("cpu")) if sys.argv[1] == "keep" else None
gc.disable()  # no collection moving objects onto the heap between rounds
counts = []
for _ in range(6):  # a step's pattern: tensors from the heap, all freed at its end
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    blocks = [torch.empty(25_000).fill_(1.0) for _ in range(400)]  # 400 x 100 KB
    del blocks
    counts.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
print(kept, *counts)
"""


def _page_faults(mode: str) -> tuple:
    import os
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", FAULTS_CHILD, mode], capture_output=True, text=True, check=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1"}).stdout.split()
    return out[0], [int(n) for n in out[1:]]


def test_keep_step_memory_stops_a_cpu_step_faulting_its_memory_in_again():
    """keep_step_memory (laptnet train on a CPU): the memory a round of 40 MB of tensors frees is reused
    by the next round (page faults only while the heap first grows); under glibc's default the same rounds
    fault their 40 MB (~9,600 pages) in again after it is handed back. CUDA runs are left alone."""
    assert device.keep_step_memory(torch.device("cuda")) is False
    kept, counts = _page_faults("keep")
    if kept == "False":
        pytest.skip("the C library has no mallopt (not glibc)")
    assert max(counts[2:]) < 500, counts  # 40 MB faulted in would be ~9,600
    _, default = _page_faults("default")
    assert min(default[2:]) > 5_000, default  # what it stops: the same rounds under glibc's default
