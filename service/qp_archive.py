"""Flagged QPs on disk: every QP that does not solve is saved to replay it later (``archer log qp``).

A saved QP is one ``.npz`` file: the problem (P, q, A, l, u as :meth:`QpProblem.arrays`), the OSQP
settings and the primal warm start the service solved it with, its status, and the measured
state and robot time of the update (JSON). The service's OSQP keeps its dual iterate between
solves; that is not saved, so a replay starts from ``y = 0`` (the iterate after a fresh setup).

Where: ``archer service --qp-dir DIR``, else ``$ARCHER_QP_DIR``, else ``./sessions/qp`` (beside
the recorded sessions). The directory holds at most ``keep`` files: saving one more deletes the
oldest (names sort by time). A write that fails is logged and counted, never raised: the
service keeps planning.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.errors import ServiceError
from service.qp_problem import QpProblem, QpSolution
from service.qp_solver import QpSolver
from service.status import QpStatus

_LOG = logging.getLogger("archer.service.qp")

#: The environment variable naming the directory of saved QPs.
QP_DIR_ENV = "ARCHER_QP_DIR"
#: The directory when neither ``--qp-dir`` nor ``$ARCHER_QP_DIR`` names one.
DEFAULT_QP_DIR = Path("sessions") / "qp"
#: How many saved QPs a directory keeps (the newest).
DEFAULT_KEEP = 50
#: The file name suffix of a saved QP.
SUFFIX = ".npz"
_PREFIX = "qp-"


class QpArchiveError(ServiceError, ValueError):
    """A saved QP that cannot be read (not a file of :class:`QpArchive`); the message names it."""


def qp_dir(option: str | Path | None) -> Path:
    """The directory of saved QPs: ``option``, else ``$ARCHER_QP_DIR``, else :data:`DEFAULT_QP_DIR`."""
    if option is not None:
        return Path(option)
    env = os.environ.get(QP_DIR_ENV)
    return Path(env) if env else DEFAULT_QP_DIR


@dataclass(frozen=True)
class SavedQp:
    """A QP read back from its file: the problem, the settings and warm start it was solved
    with, its status then, the robot time ``t`` (s) and the measured ``state`` of the update."""

    path: Path
    problem: QpProblem
    settings: dict[str, Any]
    x0: np.ndarray | None
    status: QpStatus
    t: float
    state: dict[str, Any]

    def resolve(self) -> QpSolution:
        """Solve it again with OSQP: a fresh solver, the saved settings and primal warm start."""
        return QpSolver(self.settings).solve(self.problem, x0=self.x0)


class QpArchive:
    """Saves flagged QPs into ``directory`` (created 0700 on the first save), newest ``keep`` kept."""

    def __init__(self, directory: str | Path, keep: int = DEFAULT_KEEP):
        if keep < 1:
            raise ValueError(f"QpArchive: keep must be >= 1 (files kept), got {keep}")
        self.directory = Path(directory)
        self.keep = keep
        self.saved = 0
        self.failures = 0
        self._counter = 0

    def save(
        self,
        problem: QpProblem,
        settings: dict[str, Any],
        x0: np.ndarray | None,
        status: QpStatus,
        t: float,
        state: dict[str, Any],
    ) -> Path | None:
        """Write one QP (see the module docstring); its path, or None when the write failed (logged)."""
        self._counter += 1
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        slug = status.value.replace(" ", "_") or "none"
        path = self.directory / f"{_PREFIX}{stamp}-{os.getpid()}-{self._counter:06d}-{slug}{SUFFIX}"
        meta = {"settings": settings, "status": status.value, "t": float(t), "state": state}
        try:
            self.directory.mkdir(mode=0o700, parents=True, exist_ok=True)
            arrays = problem.arrays()
            if x0 is not None:
                arrays["x0"] = np.asarray(x0, dtype=float)
            with path.open("wb") as f:
                np.savez(f, allow_pickle=False, meta=np.array(json.dumps(meta)), **arrays)
            self._prune()
        except (OSError, TypeError, ValueError) as exc:
            self.failures += 1
            _LOG.error("flagged QP not saved to %s: %s", path, exc)
            return None
        self.saved += 1
        return path

    def files(self) -> list[Path]:
        """The saved QPs of the directory, oldest first."""
        return list_saved(self.directory)

    def _prune(self) -> None:
        files = self.files()
        for old in files[: max(0, len(files) - self.keep)]:
            old.unlink(missing_ok=True)


def list_saved(directory: str | Path) -> list[Path]:
    """The saved QP files of ``directory``, oldest first (QpArchiveError if it is not a directory)."""
    root = Path(directory)
    if not root.is_dir():
        raise QpArchiveError(f"{root}: not a directory of saved QPs (give the --qp-dir of the service)")
    return sorted(p for p in root.iterdir() if p.name.startswith(_PREFIX) and p.suffix == SUFFIX)


def load_saved(path: str | Path) -> SavedQp:
    """Read a file written by :meth:`QpArchive.save` (QpArchiveError naming what is missing)."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            x0 = f["x0"].copy() if "x0" in f.files else None
        problem = QpProblem.load(p)
        status = QpStatus(meta["status"])
        return SavedQp(p, problem, dict(meta["settings"]), x0, status, float(meta["t"]), dict(meta["state"]))
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise QpArchiveError(f"{p}: not a saved QP ({type(exc).__name__}: {exc})") from exc
