"""core.heap: after settling, the MPC update stops page-faulting its numpy temporaries in.

Minor page faults are counted by the kernel per process (``getrusage``), a behaviour, not a
timing: without the malloc tuning every update faults its 100–400 KiB arrays back in
(≈ 240 faults per update here); with it, the freed blocks are reused.
"""

from __future__ import annotations

import gc
import subprocess
import sys
import textwrap

import pytest

from core import heap

_SCRIPT = textwrap.dedent(
    """
    import resource, sys
    import numpy as np
    from core import heap
    if sys.argv[1] == "settled":
        assert heap.settle()
    faults = 0
    for _ in range(50):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        p = np.empty((4, 20, 24, 24))   # 368 KiB, like expm_batch's powers
        p[:] = 1.0
        q = p @ p
        del p, q
        faults += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    print(faults)
    """
)


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc tuning")
def test_settled_heap_reuses_freed_blocks_instead_of_faulting_them_in() -> None:
    plain, settled = _faults("plain"), _faults("settled")
    assert plain > 50 * 50  # every 368 KiB block is mmap-ed and faulted in again
    assert settled < plain / 20


def test_settle_freezes_what_is_alive() -> None:
    before = gc.get_freeze_count()
    try:
        heap.settle(collect=False)
        assert gc.get_freeze_count() > before
    finally:
        gc.unfreeze()
