"""One BLAS thread per archer process (core/__init__.py): the CLI pins OpenBLAS before numpy
loads it, so a large product runs on the calling thread and no spinning worker thread exists."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_COUNT_THREADS = "import os, numpy as np; a = np.ones((400, 400)); a @ a; print(len(os.listdir('/proc/self/task')))"


def _threads(first_import: str, env: dict[str, str]) -> int:
    code = f"import {first_import}; {_COUNT_THREADS}"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="counts threads in /proc")
def test_the_cli_pins_blas_to_one_thread_unless_the_environment_chooses() -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    assert _threads("deploy.cli", env) == 1
    if (os.cpu_count() or 1) >= 2:  # an explicit choice wins
        assert _threads("deploy.cli", {**env, "OPENBLAS_NUM_THREADS": "2"}) == 2
