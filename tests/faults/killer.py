"""Run ``laptnet`` in this process with a hook that kills it (SIGKILL, like kill -9 or the OOM
killer) or holds it at a chosen point: ``python killer.py HOOK K [laptnet args...]``.

Hooks (K counts from 1 in this process):

- ``after-shard``: right after the K-th shard is committed (file renamed, record written);
- ``in-shard``: while the K-th shard is being committed (its temporary written, not renamed);
- ``step``: at the K-th forward pass of training (training steps and validation batches);
- ``in-checkpoint``: half-way through writing the K-th checkpoint file (a torn temporary);
- ``hold``: once the K-th output lock is taken, write the file ``$LAPTNET_HOLD_MARKER`` and sleep
  (for tests of two runs on one folder);
- ``none``: no hook.

Torch runs on one thread, as in the test process, so that weights are bitwise comparable.
"""

from __future__ import annotations

import os
import signal
import sys
import time


def _die() -> None:
    sys.stdout.flush()
    sys.stderr.flush()
    os.kill(os.getpid(), signal.SIGKILL)


def install(hook: str, k: int) -> None:
    count = [0]

    def hit() -> bool:
        count[0] += 1
        return count[0] == k

    if hook in ("after-shard", "in-shard"):
        from laptnet_cli import shards

        commit = shards.ShardWriter._commit

        def patched(self, *args, **kwargs):
            if hook == "in-shard" and hit():
                _die()
            record = commit(self, *args, **kwargs)
            if hook == "after-shard" and hit():
                _die()
            return record

        shards.ShardWriter._commit = patched
    elif hook == "step":
        from laptnet_cli.train import loop

        forward = loop.forward

        def patched_forward(*args, **kwargs):
            if hit():
                _die()
            return forward(*args, **kwargs)

        loop.forward = patched_forward
    elif hook == "in-checkpoint":
        from laptnet_cli import shards

        write = shards.atomic_write_bytes

        def patched_write(path, data):
            if str(path).endswith(".pt") and hit():
                tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-dead")
                tmp.write_bytes(data[: len(data) // 2])
                _die()
            return write(path, data)

        shards.atomic_write_bytes = patched_write
    elif hook == "hold":
        from laptnet_cli import shards

        acquire = shards.OutputLock.acquire

        def patched_acquire(self):
            result = acquire(self)
            if hit():
                with open(os.environ["LAPTNET_HOLD_MARKER"], "w") as f:
                    f.write(str(os.getpid()))
                time.sleep(120)
            return result

        shards.OutputLock.acquire = patched_acquire
    elif hook != "none":
        raise SystemExit(f"unknown hook {hook}")


if __name__ == "__main__":
    if sys.argv[3] in ("train", "eval", "coverage", "viz"):
        import torch

        torch.set_num_threads(1)
    install(sys.argv[1], int(sys.argv[2]))
    from laptnet_cli.cli import main

    main(sys.argv[3:])
