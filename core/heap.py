r"""Settling a process's heap before a real-time loop: the cyclic GC and glibc malloc.

Two costs hit a loop that allocates numpy temporaries at a steady rate:

- **The cyclic garbage collector.** A full collection walks every tracked object; after
  start-up (Pinocchio, MuJoCo, Zenoh, the modules: tens of thousands of objects) one took
  15–115 ms here. ``gc.freeze()`` moves everything alive into a permanent generation, so
  later collections scan only what the loop allocated.
- **Page faults from glibc's malloc.** Blocks ≥ the mmap threshold (128 KiB at first,
  adapting upwards) are mmap-ed and returned to the kernel on ``free``, and the heap top is
  trimmed back beyond 128 KiB; each new block then faults its pages in again. The MPC update
  allocates arrays of 100–400 KiB (the batched matrix exponential's powers, the condensed
  QP's products): 240 minor faults per update, ≈ 7 µs each on this VM, 1.2 ms of a
  3.7 ms update. With the mmap threshold at its maximum (32 MiB) and trimming only beyond
  512 MiB, freed blocks stay in the heap for reuse: 0.2 faults per update, the update's CPU
  time 4.9 → 3.7 ms (same run, loaded machine). The cost is that the process keeps its peak
  heap (tens of MiB here).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc

#: glibc ``mallopt`` parameters (malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: The largest mmap threshold glibc accepts on 64-bit (``4 * 1024 * 1024 * sizeof(long)``).
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024
TRIM_THRESHOLD_BYTES = 512 * 1024 * 1024


def keep_freed_memory() -> bool:
    """Make glibc's malloc keep freed blocks in the heap (see the module docstring). Returns
    whether it applied (False without glibc, e.g. on musl or macOS: nothing changes)."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    )


def settle(collect: bool = True) -> bool:
    """Before a real-time loop: optionally ``gc.collect()``, then ``gc.freeze()`` and
    :func:`keep_freed_memory`. ``collect=False`` where a collection would itself stall a
    live loop (the lowlevel: its backend already runs). Returns whether malloc was tuned."""
    if collect:
        gc.collect()
    gc.freeze()
    return keep_freed_memory()
