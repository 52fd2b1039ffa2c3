r"""The MPC's compiled kernels (``service/native_rollout.cpp``, ``service/native_expm.cpp``),
loaded with ctypes.

:meth:`service.mpc.Mpc.rollout` runs one Lie–Euler step per node in a Python loop, ≈ 10 µs of
interpreter work per step around its Pinocchio call, and the chart model about a rollout
(``linearize.assemble_nodes``, ``Mpc.charts``, ``linearize.impact_velocity_rows``) is ≈ 60
small numpy operations per SQP pass. The rollout kernel does both in C++ against the same
Pinocchio library (the model handed over as Pinocchio's own serialization,
``pinocchio.Model.saveToString``, so both sides hold the identical model): one call per
rollout, its arrays in one buffer (:class:`Layout`). A second call discretizes that chart
model over the QP state (the exponential of ``service.discretize`` per node, on the matrices'
nonzero rows). The MPC picks the implementation by name (``rollout = "native" | "python"`` in
``configs/mpc.toml``); the tests hold the two equal knot by knot and node by node, and update
by update in closed loop.

Measured (500-update closed-loop runs as ``archer bench mpc``, the two implementations
alternating on one core in the same minutes): update p50 2.18 ms native vs 2.98 ms Python, p99
3.18 vs 3.69 ms; the stages "linearize" 0.28 vs 0.81 ms, "discretize" 0.41 vs 0.58 ms,
"rollout" 0.22 vs 0.42 ms. Alone, hot: a 20-node rollout with derivatives 0.10 vs 0.22 ms,
without 0.04 vs 0.12 ms; the discretization 0.10 vs 0.20 ms.

The same library holds the condensed QP's products (service/native_condense.cpp, plain loops:
the prediction, the Hessian and the gradient of :class:`service.qp.QpBuilder`'s ``"condensed"``
formulation; :mod:`service.native_qp`), used by the builder with ``rollout = "native"``, and one
SQP pass's whole QP from a rollout's buffer (service/native_pass.cpp, :mod:`service.native_pass`).

The library is built by ``make native`` (``make up``, ``make test`` and ``make bench``
depend on it) into ``build/native/libarcher_native.so``; ``ARCHER_NATIVE_LIB`` names
another file.
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from service.errors import ServiceError
from service.linearize import ChartModel, ImpactRows, NodeDerivatives
from service.model import FLIGHT, GROUND, LIFTOFF, TOUCHDOWN, RobotModel

#: The C interface version this module speaks (``archer_native_abi`` in native_rollout.cpp).
ABI: Final = 9
#: Where ``make native`` puts the library (repository root / build / native).
DEFAULT_LIBRARY: Final = Path(__file__).resolve().parents[1] / "build" / "native" / "libarcher_native.so"
#: Environment variable naming another library file.
LIBRARY_ENV: Final = "ARCHER_NATIVE_LIB"
#: Mode and impact codes of the C interface.
MODE_CODES: Final = {FLIGHT: 0, GROUND: 1}
IMPACT_CODES: Final = {None: 0, TOUCHDOWN: 1, LIFTOFF: 2}

_ERROR_SIZE: Final = 512
_D = ctypes.POINTER(ctypes.c_double)
_I32 = ctypes.POINTER(ctypes.c_int32)


class NativeError(ServiceError, RuntimeError):
    """The native kernel is missing, of another version, or failed; the message says what to do."""


def library_path() -> Path:
    """The library file: ``$ARCHER_NATIVE_LIB`` if set, else :data:`DEFAULT_LIBRARY`."""
    env = os.environ.get(LIBRARY_ENV)
    return Path(env) if env else DEFAULT_LIBRARY


def load_library(path: Path | None = None) -> ctypes.CDLL:
    """Load and check the kernel library (``pinocchio`` is imported first by ``service.model``,
    so its shared libraries are already in the process)."""
    path = library_path() if path is None else path
    if not path.is_file():
        raise NativeError(
            f"the native rollout kernel {path} is not built: run `make native` "
            f'(or set rollout = "python" in configs/mpc.toml)'
        )
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        raise NativeError(f"cannot load the native rollout kernel {path}: {exc}; rebuild it: `make native`") from exc
    lib.archer_native_abi.restype = ctypes.c_int
    abi = int(lib.archer_native_abi())
    if abi != ABI:
        raise NativeError(f"the native rollout kernel {path} speaks ABI {abi}, expected {ABI}: run `make native`")
    lib.archer_rollout_new.restype = ctypes.c_void_p
    lib.archer_rollout_new.argtypes = [
        ctypes.c_char_p,
        ctypes.c_int,
        _D,
        _I32,
        ctypes.c_double,
        ctypes.c_double,
        ctypes.c_char_p,
        ctypes.c_int,
    ]
    lib.archer_discretize.restype = ctypes.c_int
    lib.archer_discretize.argtypes = [ctypes.c_int] * 3 + [ctypes.c_void_p] * 10
    lib.archer_condense.restype = ctypes.c_int
    lib.archer_condense.argtypes = [ctypes.c_int] * 4 + [ctypes.c_void_p] + [ctypes.c_int] * 2 + [ctypes.c_void_p] * 11
    lib.archer_rollout_free.restype = None
    lib.archer_rollout_free.argtypes = [ctypes.c_void_p]
    lib.archer_rollout_run.restype = ctypes.c_int
    lib.archer_rollout_run.argtypes = [
        ctypes.c_void_p,
        ctypes.c_int,
        ctypes.c_int,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_char_p,
        ctypes.c_int,
    ]
    return lib


class Layout:
    """Where each array sits in one rollout's buffer (doubles; the order of native_rollout.cpp).
    Inputs: ``qs`` (n+1, nq) with q₀ in row 0, ``vs`` (n+1, nv) with v₀ in row 0, ``inputs``
    (n, 3) wheel torques (N·m), ``forces`` (n,) cable forces (N), ``dts`` (n,) s, ``bases``
    (n+1, 4) chart bases (w, x, y, z). Outputs: ``taus`` (n, nv), ``acc`` (n, nv),
    ``da_dq``/``da_dv``/``da_dtau`` (n, nv, nv), ``pre_q`` (n, nq), ``pre_v`` (n, nv), the
    knots' chart states ``z`` (n+1, 20) and rotations ``rot`` (n+1, 3, 3), the nodes' chart
    models ``A`` (n, 20, 20), ``B`` (n, 20, 3), ``f`` (n, 20), at impact steps the impact maps'
    velocity rows ``impact_rows`` (n, 10, 20), post-impact velocities ``impact_v_plus`` (n, 10)
    and configurations' chart coordinates ``impact_z`` (n, 10), ``linearize_s`` (1,)."""

    def __init__(self, n: int, nq: int, nv: int):
        nz = 2 * nv
        shapes = {
            "qs": (n + 1, nq),
            "vs": (n + 1, nv),
            "inputs": (n, 3),
            "forces": (n,),
            "dts": (n,),
            "bases": (n + 1, 4),
            "taus": (n, nv),
            "acc": (n, nv),
            "da_dq": (n, nv, nv),
            "da_dv": (n, nv, nv),
            "da_dtau": (n, nv, nv),
            "pre_q": (n, nq),
            "pre_v": (n, nv),
            "z": (n + 1, nz),
            "rot": (n + 1, 3, 3),
            "A": (n, nz, nz),
            "B": (n, nz, 3),
            "f": (n, nz),
            "impact_rows": (n, nv, nz),
            "impact_v_plus": (n, nv),
            "impact_z": (n, nv),
            "linearize_s": (1,),
        }
        self.shapes = shapes
        self.slices: dict[str, slice] = {}
        offset = 0
        for name, shape in shapes.items():
            size = int(np.prod(shape))
            self.slices[name] = slice(offset, offset + size)
            offset += size
        self.size = offset
        sl = self.slices
        #: where q₀ and v₀ go (row 0 of ``qs`` and ``vs``), and the rows of the other inputs
        self.q0 = slice(sl["qs"].start, sl["qs"].start + nq)
        self.v0 = slice(sl["vs"].start, sl["vs"].start + nv)
        self.inputs, self.forces, self.dts, self.bases = sl["inputs"], sl["forces"], sl["dts"], sl["bases"]
        #: ``qs`` and ``vs`` together (they are adjacent): one finiteness check of a rollout's knots
        self.knots = slice(sl["qs"].start, sl["vs"].stop)
        if sl["vs"].start != sl["qs"].stop:
            raise NativeError("native rollout layout: qs and vs must be adjacent")

    def fill(
        self,
        buffer: np.ndarray,
        q0: np.ndarray,
        v0: np.ndarray,
        inputs: np.ndarray,
        forces: np.ndarray,
        dts: np.ndarray,
        bases: np.ndarray | None,
    ) -> None:
        """Write a rollout's inputs into ``buffer`` (q₀ and v₀ as row 0 of the knots; ``bases`` if given)."""
        buffer[self.q0] = q0
        buffer[self.v0] = v0
        buffer[self.inputs] = np.ravel(inputs)
        buffer[self.forces] = forces
        buffer[self.dts] = dts
        if bases is not None:
            buffer[self.bases] = np.ravel(bases)

    def view(self, buffer: np.ndarray, name: str) -> np.ndarray:
        """Array ``name`` of ``buffer`` (a view, shaped)."""
        return buffer[self.slices[name]].reshape(self.shapes[name])

    def views(self, buffer: np.ndarray, names: tuple[str, ...]) -> list[np.ndarray]:
        """The arrays ``names`` of ``buffer`` (views, shaped)."""
        slices, shapes = self.slices, self.shapes
        return [buffer[slices[name]].reshape(shapes[name]) for name in names]


#: The arrays of every rollout, of one with derivatives, of one with the chart model (:class:`Layout`'s names).
_KNOT_ARRAYS = ("qs", "vs", "taus", "pre_q", "pre_v")
_DERIVATIVE_ARRAYS = ("acc", "da_dq", "da_dv", "da_dtau")
_CHART_ARRAYS = ("A", "B", "f", "z", "rot", "impact_rows", "impact_v_plus", "impact_z")


@dataclass
class NativeRolloutArrays:
    """The outputs of one :meth:`NativeRollout.run` (views into its buffer; see
    :class:`Layout`): knots ``qs``/``vs``, generalized forces ``taus``, the pre-impact states
    ``pre_q``/``pre_v`` (only the impact steps' rows are written), Pinocchio's derivatives and
    the chart model if asked for, the wall time of that work (s), and the buffer itself (its
    address and :class:`Layout`, for kernels that read it in place: :mod:`service.native_pass`)."""

    qs: np.ndarray
    vs: np.ndarray
    taus: np.ndarray
    pre_q: np.ndarray
    pre_v: np.ndarray
    derivatives: NodeDerivatives | None
    chart_model: ChartModel | None
    linearize_s: float
    buffer: np.ndarray
    address: int
    layout: Layout

    def finite(self) -> bool:
        """Every knot ``qs``, ``vs`` is finite."""
        return bool(np.isfinite(self.buffer[self.layout.knots]).all())


class ScheduleCodes:
    """A schedule's mode and impact codes (int32, :data:`MODE_CODES`, :data:`IMPACT_CODES`)
    for the kernel, with their addresses (computed once per schedule)."""

    def __init__(self, modes: Sequence[str], impacts: Sequence[str | None]):
        if len(modes) != len(impacts):
            raise NativeError(f"native rollout: {len(modes)} modes but {len(impacts)} impacts")
        try:
            self.modes = np.array([MODE_CODES[m] for m in modes], dtype=np.int32)
            self.impacts = np.array([IMPACT_CODES[i] for i in impacts], dtype=np.int32)
        except KeyError as exc:
            raise NativeError(f"native rollout: unknown mode or impact {exc.args[0]!r}") from exc
        self.modes.flags.writeable = self.impacts.flags.writeable = False  # shared by every rollout of the pattern
        self.n = len(modes)
        self.impact_steps: list[int] = np.flatnonzero(self.impacts).tolist()
        self.modes_address = int(self.modes.ctypes.data)
        self.impacts_address = int(self.impacts.ctypes.data)


class NativeRollout:
    """The kernel for one :class:`service.model.RobotModel` (its own Pinocchio model and data)."""

    def __init__(self, rm: RobotModel, path: Path | None = None):
        self._lib = load_library(path)
        placement = rm.model.frames[rm.foot_frame_id].placement
        contact = np.ascontiguousarray(np.concatenate([placement.rotation.ravel(), placement.translation]))
        indices = np.array([rm.foot_q, rm.foot_v, *rm.wheel_q, *rm.wheel_v], dtype=np.int32)
        error = ctypes.create_string_buffer(_ERROR_SIZE)
        handle = self._lib.archer_rollout_new(
            rm.model.saveToString().encode(),
            rm.foot_joint_id,
            contact.ctypes.data_as(_D),
            indices.ctypes.data_as(_I32),
            rm.spring_stiffness,
            rm.spring_damping,
            error,
            _ERROR_SIZE,
        )
        if not handle:
            raise NativeError(error.value.decode(errors="replace"))
        self._handle = ctypes.c_void_p(handle)
        self._run = self._lib.archer_rollout_run
        self._error = error
        self.nq, self.nv = rm.nq, rm.nv
        self._layouts: dict[int, Layout] = {}

    @property
    def library(self) -> ctypes.CDLL:
        """The loaded kernel library (for kernels that call this rollout: :mod:`service.native_sqp`)."""
        return self._lib

    @property
    def handle(self) -> int:
        """The address of this kernel's ``archer_rollout_new`` object."""
        value = self._handle.value
        assert value is not None
        return value

    def __del__(self) -> None:
        handle = getattr(self, "_handle", None)
        if handle is not None:
            self._lib.archer_rollout_free(handle)

    def layout(self, n: int) -> Layout:
        """The buffer layout of an n-node rollout (cached)."""
        layout = self._layouts.get(n)
        if layout is None:
            layout = self._layouts[n] = Layout(n, self.nq, self.nv)
        return layout

    def run(
        self,
        q0: np.ndarray,
        v0: np.ndarray,
        inputs: np.ndarray,
        forces: np.ndarray,
        dts: np.ndarray,
        codes: ScheduleCodes,
        derivatives: bool = False,
        bases: np.ndarray | None = None,
    ) -> NativeRolloutArrays:
        """Roll out n = ``codes.n`` nodes from ``(q0 (nq,), v0 (nv,))`` with wheel torques
        ``inputs`` (n, 3) N·m, cable forces ``forces`` (n,) N and steps ``dts`` (n,) s; with
        ``derivatives`` also Pinocchio's derivatives at the knots and, given chart ``bases``
        (n+1, 4; w, x, y, z), the chart model about the rollout. The arguments are copied into
        a fresh buffer, so the outputs are independent of them. Raises :class:`NativeError` if
        Pinocchio throws."""
        if bases is not None and not derivatives:
            raise NativeError("native rollout: the chart model needs the derivatives (derivatives=True)")
        n = codes.n
        layout = self.layout(n)
        buffer = np.empty(layout.size)
        layout.fill(buffer, q0, v0, inputs, forces, dts, bases)
        address = buffer.ctypes.data
        status = self._run(
            self._handle,
            n,
            (2 if bases is not None else 1) if derivatives else 0,
            address,
            codes.modes_address,
            codes.impacts_address,
            self._error,
            _ERROR_SIZE,
        )
        if status != 0:
            raise NativeError(self._error.value.decode(errors="replace"))
        qs, vs, taus, pre_q, pre_v = layout.views(buffer, _KNOT_ARRAYS)
        derivs = chart_model = None
        if derivatives:
            derivs = NodeDerivatives(*layout.views(buffer, _DERIVATIVE_ARRAYS))
        if bases is not None:
            a, b, f, z, rot, rows, v_plus, impact_z = layout.views(buffer, _CHART_ARRAYS)
            chart_model = ChartModel(A=a, B=b, f=f, z=z, rot=rot, impacts=ImpactRows(rows, v_plus, impact_z))
        return NativeRolloutArrays(
            qs=qs,
            vs=vs,
            taus=taus,
            pre_q=pre_q,
            pre_v=pre_v,
            derivatives=derivs,
            chart_model=chart_model,
            linearize_s=float(buffer[-1]) if derivatives else 0.0,
            buffer=buffer,
            address=address,
            layout=layout,
        )

    def discretize(
        self, model: ChartModel, inputs: np.ndarray, dts: np.ndarray, keep: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The exact discretization (``service.discretize.discretize_expm``, native_expm.cpp) of
        the chart model of n nodes restricted to the QP state ``x = z[keep]`` (``keep`` int32
        (17,)): about the knots' states ``model.z[:n]`` and the inputs (n, 3) N·m held over the
        steps ``dts`` (n,) s. Returns ``(Ad (n, 17, 17), Bd (n, 17, 3), cd (n, 17))``, views into
        one fresh buffer. Raises :class:`NativeError` for a QP state of another size or a step
        that is not > 0 s."""
        n, nz = model.f.shape
        nx = len(keep)
        if keep.dtype != np.int32 or not keep.flags.c_contiguous:
            raise NativeError(f"native discretize: keep must be C-contiguous int32, got {keep.dtype}")
        checked = (
            ("A", model.A, (n, nz, nz)),
            ("B", model.B, (n, nz, 3)),
            ("f", model.f, (n, nz)),
            ("z", model.z, (n + 1, nz)),
        )
        for name, arr, shape in checked:
            if arr.shape != shape or arr.dtype != np.float64 or not arr.flags.c_contiguous:
                raise NativeError(
                    f"native discretize: model.{name} must be C-contiguous float64 {shape}, got {arr.shape}"
                )
        inputs = np.ascontiguousarray(inputs, dtype=float)
        dts = np.ascontiguousarray(dts, dtype=float)
        if inputs.shape != (n, 3) or dts.shape != (n,):
            raise NativeError(
                f"native discretize: expected inputs ({n}, 3) and dts ({n},), got {inputs.shape}, {dts.shape}"
            )
        out = np.empty(n * nx * (nx + 3 + 1))
        status = self._lib.archer_discretize(
            n,
            nz,
            nx,
            keep.ctypes.data,
            model.A.ctypes.data,
            model.B.ctypes.data,
            model.f.ctypes.data,
            model.z.ctypes.data,
            inputs.ctypes.data,
            dts.ctypes.data,
            out.ctypes.data,
            out[n * nx * nx :].ctypes.data,
            out[n * nx * (nx + 3) :].ctypes.data,
        )
        if status != 0:
            raise NativeError(
                f"native discretize: refused (the QP state must have 17 entries of z, got {nx}; "
                f"every step > 0 s, got {dts})"
            )
        ad = out[: n * nx * nx].reshape(n, nx, nx)
        bd = out[n * nx * nx : n * nx * (nx + 3)].reshape(n, nx, 3)
        cd = out[n * nx * (nx + 3) :].reshape(n, nx)
        return ad, bd, cd
