r"""The screened QP solve in one native call (service/native_osqp.cpp, in the kernel library of
:mod:`service.native`): what :class:`service.qp_solver.ScreenedQpSolver` does with two
``osqp.OSQP`` objects, against the same compiled OSQP.

The osqp package's extension module (``osqp.ext_builtin``) exports OSQP's C API; the kernel
resolves it at runtime (``dlopen`` of the module's file, already loaded by Python, and
``dlsym``), so the solver, its settings and its iterates are OSQP's own and the solutions are
the Python path's. The Python path stays the reference and the fallback: :func:`open_solver`
returns ``None`` (and logs why) when the kernel, the extension or a setting is not supported.
"""

from __future__ import annotations

import ctypes
import logging
from typing import Any

import numpy as np

from service.native import NativeError, load_library
from service.qp_problem import CscArrays, QpProblem, QpSolution
from service.status import QpStatus

_log = logging.getLogger(__name__)
_P = ctypes.c_void_p
_INFO = 8  # archer_osqp_solve's info entries


def _bind(lib: ctypes.CDLL) -> None:
    lib.archer_osqp_new.restype = _P
    lib.archer_osqp_new.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_int]
    lib.archer_osqp_setting.restype = ctypes.c_int
    lib.archer_osqp_setting.argtypes = [_P, ctypes.c_char_p, ctypes.c_double]
    lib.archer_osqp_pattern.restype = ctypes.c_int
    lib.archer_osqp_pattern.argtypes = [_P] + [ctypes.c_int] * 3 + [ctypes.c_int64, _P, _P, ctypes.c_int64, _P, _P]
    lib.archer_osqp_solve.restype = ctypes.c_int
    lib.archer_osqp_solve.argtypes = [_P] * 9
    lib.archer_osqp_counters.restype = None
    lib.archer_osqp_counters.argtypes = [_P, _P]
    lib.archer_osqp_free.restype = None
    lib.archer_osqp_free.argtypes = [_P]


def extension_path() -> str:
    """The file of the osqp package's compiled module (the OSQP the Python path runs)."""
    import osqp.ext_builtin as ext

    return str(ext.__file__)


class NativeScreenedQpSolver:
    """:class:`service.qp_solver.ScreenedQpSolver`'s interface and outcomes (the rows from
    ``first_screened`` on screened), solved by one native call per QP. ``settings`` are the
    ``osqp.OSQP.setup`` keywords; one the kernel does not carry, a missing symbol or a
    settings layout other than the one it declares raises :class:`NativeError`."""

    def __init__(self, settings: dict[str, Any], first_screened: int, *, osqp_path: str | None = None):
        self._handle: int | None = None
        self.settings = dict(settings)
        self.first_screened = first_screened
        lib = load_library()
        _bind(lib)
        self._lib = lib
        path = extension_path() if osqp_path is None else osqp_path
        err = ctypes.create_string_buffer(512)
        handle = lib.archer_osqp_new(path.encode(), err, len(err))
        if not handle:
            raise NativeError(f"native OSQP: {err.value.decode(errors='replace')}")
        self._handle = handle
        for name, value in self.settings.items():
            if lib.archer_osqp_setting(handle, name.encode(), float(value)) != 0:
                self.close()
                raise NativeError(f"native OSQP: the kernel does not carry the setting {name!r} (native_osqp.cpp)")
        self._pattern: tuple[np.ndarray, ...] | None = None
        self._info = np.zeros(_INFO)
        self._info_ptr = self._info.ctypes.data
        self._counters = np.zeros(5, dtype=np.int64)

    def close(self) -> None:
        """Free the OSQP solvers (idempotent)."""
        if self._handle is not None:
            self._lib.archer_osqp_free(self._handle)
            self._handle = None

    def __del__(self) -> None:
        self.close()

    def _counter(self, k: int) -> int:
        self._lib.archer_osqp_counters(self._handle, self._counters.ctypes.data)
        return int(self._counters[k])

    @property
    def full_solves(self) -> int:
        """Solves that needed the full QP (the relaxed solution violated a screened row or failed)."""
        return self._counter(4)

    @property
    def setups(self) -> int:
        """OSQP setups of both solvers."""
        return self._counter(0) + self._counter(1)

    def _set_pattern(self, p: CscArrays, a: CscArrays) -> None:
        arrays = tuple(np.ascontiguousarray(x, dtype=np.int64) for x in (p.indptr, p.indices, a.indptr, a.indices))
        n = p.shape[1]
        if p.shape != (n, n) or a.shape[1] != n:
            raise NativeError(f"native OSQP: P {p.shape} and A {a.shape} do not make a QP")
        status = self._lib.archer_osqp_pattern(
            self._handle,
            n,
            a.shape[0],
            min(self.first_screened, a.shape[0]),
            arrays[1].size,
            arrays[0].ctypes.data,
            arrays[1].ctypes.data,
            arrays[3].size,
            arrays[2].ctypes.data,
            arrays[3].ctypes.data,
        )
        if status != 0:
            raise NativeError(f"native OSQP: not a CSC pattern (an index out of range; P {p.shape}, A {a.shape})")
        self._pattern = (p.indices, p.indptr, a.indices, a.indptr, *arrays)
        self._shape = (n, a.shape[0])

    def _same_pattern(self, p: CscArrays, a: CscArrays) -> bool:
        pat = self._pattern
        if pat is None:
            return False
        if p.indices is pat[0] and p.indptr is pat[1] and a.indices is pat[2] and a.indptr is pat[3]:
            return True
        same = (
            np.array_equal(p.indptr, pat[4])
            and np.array_equal(p.indices, pat[5])
            and np.array_equal(a.indptr, pat[6])
            and np.array_equal(a.indices, pat[7])
        )
        if same:
            self._pattern = (p.indices, p.indptr, a.indices, a.indptr, *pat[4:])
        return same

    def accept(self, problem: QpProblem) -> tuple[int, int]:
        """Make ``problem``'s pattern the session's (a new pattern sets both solvers up afresh on
        their next solve); its ``(n, m)``."""
        p, a = problem.P_csc, problem.A_csc
        if not self._same_pattern(p, a):
            self._set_pattern(p, a)
        return self._shape

    def solve(self, problem: QpProblem, x0: np.ndarray | None = None) -> QpSolution:
        """Solve ``problem`` as :meth:`service.qp_solver.ScreenedQpSolver.solve` does."""
        n, m = self.accept(problem)
        p, a = problem.P_csc, problem.A_csc
        xy = np.empty(n + m)  # x and y in one fresh buffer (one address)
        vecs = [np.ascontiguousarray(v, dtype=float) for v in (p.data, problem.q, a.data, problem.l, problem.u)]
        p_data, q, a_data, lo, hi = vecs
        if (p_data.size, q.size, a_data.size, lo.size, hi.size) != (p.indices.size, n, a.indices.size, m, m):
            raise NativeError(f"native OSQP: the QP's vectors do not fit its pattern (n {n}, m {m})")
        x0c = None if x0 is None else np.ascontiguousarray(x0, dtype=float)
        if x0c is not None and x0c.size != n:
            raise NativeError(f"native OSQP: a warm start of {x0c.size} entries for {n} variables")
        status = self._lib.archer_osqp_solve(
            self._handle,
            *(v.ctypes.data for v in vecs),
            None if x0c is None else x0c.ctypes.data,
            xy.ctypes.data,
            self._info_ptr,
        )
        if status != 0:
            raise NativeError(f"native OSQP: osqp_setup failed (error {status})")
        return self.outcome(xy, n)

    @property
    def handle(self) -> int:
        """The session (``ArcherOsqp*``) for kernels that solve through it (service.native_pass)."""
        if self._handle is None:
            raise NativeError("native OSQP: the session is closed")
        return self._handle

    @property
    def info_address(self) -> int:
        """Where a solve through :attr:`handle` writes its outcome (read by :meth:`outcome`)."""
        return self._info_ptr

    def outcome(self, xy: np.ndarray, n: int) -> QpSolution:
        """The last solve's outcome, its ``[x (n), y]`` in ``xy``."""
        return solution_of(self._info, xy, n)


def solution_of(info: np.ndarray, xy: np.ndarray, n: int) -> QpSolution:
    """A solve's outcome from its eight ``info`` values (``archer_osqp_solve``'s) and its
    ``[x (n), y]`` in ``xy``."""
    return QpSolution(
        x=xy[:n],
        y=xy[n:],
        status=QpStatus.of_osqp(int(info[0])),
        iterations=int(info[1]),
        primal_residual=float(info[2]),
        dual_residual=float(info[3]),
        solve_ms=float(info[4]),
        ok=bool(info[7]),
        osqp_ms=float(info[5]),
        screened=bool(info[6]),
    )


def open_solver(
    settings: dict[str, Any], first_screened: int, *, osqp_path: str | None = None
) -> NativeScreenedQpSolver | None:
    """The native screened solver, or ``None`` with a log line saying why the Python one runs."""
    try:
        return NativeScreenedQpSolver(settings, first_screened, osqp_path=osqp_path)
    except (NativeError, ImportError, OSError, AttributeError) as exc:
        _log.warning("native OSQP unavailable, solving with the osqp Python API: %s", exc)
        return None
