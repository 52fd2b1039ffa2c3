"""The state layouts named once (service.layout): consistent with each other, with the model layer's
chart map, and with the offsets the C++ kernel writes as literals (read from its sources)."""

from __future__ import annotations

import functools
import operator
import re
from pathlib import Path

import numpy as np
import pytest

from core.params import load_robot
from service import layout
from service.chart import z_from_qv
from service.model import RobotModel

SERVICE = Path(__file__).resolve().parents[1] / "service"


def _span(s: slice) -> list[int]:
    return list(range(s.start, s.stop))


def test_the_full_state_parts_tile_z_and_the_qp_state_is_z_without_the_wheel_angles() -> None:
    parts = [layout.P, layout.XI, layout.THETA, slice(layout.ELL, layout.ELL + 1), layout.VEL]
    assert functools.reduce(operator.iadd, (_span(p) for p in parts), []) == list(range(layout.NZ))
    assert _span(layout.VEL) == _span(layout.LIN_VEL) + _span(layout.OMEGA) + _span(layout.THETA_DOT) + [19]
    assert layout.ELL_DOT == 19 and _span(layout.CONFIG_RATES) == [*_span(layout.THETA_DOT), layout.ELL_DOT]
    assert _span(layout.JOINTS) == [*_span(layout.THETA), layout.ELL]
    assert layout.NX == 17 and layout.THETA.start not in layout.QP_STATE
    z = np.arange(layout.NZ, dtype=float) * 10.0
    x = z[layout.QP_STATE]
    for full, qp in (
        (layout.P, layout.QP_P),
        (layout.XI, layout.QP_XI),
        (layout.VEL, layout.QP_VEL),
        (layout.LIN_VEL, layout.QP_LIN_VEL),
        (layout.OMEGA, layout.QP_OMEGA),
        (layout.THETA_DOT, layout.QP_THETA_DOT),
        (layout.RATES, layout.QP_RATES),
    ):
        np.testing.assert_array_equal(x[qp], z[full])
    assert x[layout.QP_ELL] == z[layout.ELL] and x[layout.QP_ELL_DOT] == z[layout.ELL_DOT]
    np.testing.assert_array_equal(layout.QP_STATE[layout.QP_CONFIG], _span(layout.P) + _span(layout.XI) + [9])
    np.testing.assert_array_equal(np.arange(10)[layout.VEL_RATES] + layout.VEL.start, _span(layout.RATES))
    assert layout.qp_index(layout.ELL_DOT) == layout.QP_ELL_DOT
    with pytest.raises(ValueError, match=r"z\[7\] is not part of the QP state"):
        layout.qp_index(7)


def test_the_named_parts_are_where_the_chart_map_writes_them() -> None:
    rm = RobotModel(load_robot("sim"))
    quat = np.array([0.9, 0.1, -0.2, 0.3])
    q = rm.q_from(np.array([1.0, 2.0, 3.0]), quat / np.linalg.norm(quat), np.array([0.1, 0.2, 0.3]), 0.04)
    v = rm.v_from(np.array([4.0, 5.0, 6.0]), np.array([7.0, 8.0, 9.0]), np.array([10.0, 11.0, 12.0]), 13.0)
    z = z_from_qv(rm, q, v, quat / np.linalg.norm(quat))
    np.testing.assert_allclose(z[layout.P], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(z[layout.XI], 0.0, atol=1e-12)  # about its own orientation
    np.testing.assert_allclose(z[layout.THETA], [0.1, 0.2, 0.3])
    assert z[layout.ELL] == pytest.approx(0.04)
    np.testing.assert_allclose(z[layout.LIN_VEL], [4.0, 5.0, 6.0])
    np.testing.assert_allclose(z[layout.OMEGA], [7.0, 8.0, 9.0])
    np.testing.assert_allclose(z[layout.THETA_DOT], [10.0, 11.0, 12.0])
    assert z[layout.ELL_DOT] == 13.0


#: (source, regex whose groups are offsets, the layout's values for them): the C++ literals
_NVEL = layout.VEL.stop - layout.VEL.start
_NJOINTS = layout.JOINTS.stop - layout.JOINTS.start
CPP_OFFSETS = [
    ("native_rollout.cpp", r"constexpr int kNz = (\d+);", [layout.NZ]),
    ("native_rollout.cpp", r"zk\[(\d+) \+ j\] = xi\[j\]", [layout.XI.start]),
    ("native_rollout.cpp", r"z_config\[(\d+) \+ j\] = xi\[j\]", [layout.XI.start]),
    ("native_rollout.cpp", r"zk\[(\d+) \+ j\] = std::atan2", [layout.THETA.start]),
    ("native_rollout.cpp", r"z_config\[(\d+) \+ j\] = std::atan2", [layout.THETA.start]),
    ("native_rollout.cpp", r"zk\[(\d+)\] = q\[r\.foot_q\]", [layout.ELL]),
    ("native_rollout.cpp", r"z_config\[(\d+)\] = q\[r\.foot_q\]", [layout.ELL]),
    ("native_rollout.cpp", r"for \(int j = 0; j < (\d+); \+\+j\) zk\[(\d+) \+ j\]", [_NVEL, layout.VEL.start]),
    ("native_rollout.cpp", r"xi\(z \+ k \* kNz \+ (\d+)\)", [layout.XI.start]),
    ("native_rollout.cpp", r"a\.block<3, 3>\((\d+), (\d+)\) = -\(rk", [layout.P.start, layout.XI.start]),
    ("native_rollout.cpp", r"a\.block<3, 3>\((\d+), (\d+)\) = rk;", [layout.P.start, layout.LIN_VEL.start]),
    ("native_rollout.cpp", r"a\.block<3, 3>\((\d+), (\d+)\) = d;", [layout.XI.start, layout.XI.start]),
    ("native_rollout.cpp", r"a\.block<3, 3>\((\d+), (\d+)\) = jinv;", [layout.XI.start, layout.OMEGA.start]),
    (
        "native_rollout.cpp",
        r"a\.block<(\d+), \d+>\((\d+), (\d+)\)\.setIdentity",
        [_NJOINTS, layout.JOINTS.start, layout.CONFIG_RATES.start],
    ),
    ("native_rollout.cpp", r"out\.segment<3>\((\d+)\) = \w+\.row\(i\)\.segment<3>\(0\) \* rt", [layout.P.start]),
    ("native_rollout.cpp", r"out\.segment<3>\((\d+)\) = \w+\.row\(i\)\.segment<3>\(3\) \* jr", [layout.XI.start]),
    (
        "native_rollout.cpp",
        r"for \(int j = (\d+); j < (\d+); \+\+j\) out\[j\]",
        [layout.JOINTS.start, layout.JOINTS.stop],
    ),
    ("native_rollout.cpp", r"out\[(\d+)\] -= r\.stiffness", [layout.ELL]),
    ("native_rollout.cpp", r"out\[(\d+)\] -= r\.damping", [layout.ELL_DOT]),
    ("native_rollout.cpp", r"out\[(\d+) \+ j\] = \w+\(i, perm\[j\]\)", [layout.VEL.start]),
    ("native_rollout.cpp", r"f_vec\[k \* kNz \+ (\d+) \+ row\]", [layout.VEL.start]),
    ("native_rollout.cpp", r"f_vec \+ k \* kNz \+ (\d+)\) = jinv \* omega", [layout.XI.start]),
    (
        "native_rollout.cpp",
        r"for \(int j = (\d+); j < (\d+); \+\+j\) f_vec\[k \* kNz \+ j\]",
        [layout.JOINTS.start, layout.JOINTS.stop],
    ),
    ("native_rollout.cpp", r"impact_row \+ k \* (\d+) \* kNz", [_NVEL]),
    ("native_expm.cpp", r"constexpr int kNx = (\d+);", [layout.NX]),
    ("native_expm.cpp", r"constexpr int kPositions = (\d+);", [layout.QP_P.stop]),
]


@pytest.mark.parametrize(("source", "pattern", "expected"), CPP_OFFSETS, ids=[p for _, p, _ in CPP_OFFSETS])
def test_the_cpp_kernel_writes_the_python_layout(source: str, pattern: str, expected: list[int]) -> None:
    """Every occurrence of the kernel's offset literal equals the layout's value (a change of the
    layout without the kernel, or of the kernel without the layout, fails here)."""
    text = (SERVICE / source).read_text()
    found = [[int(g) for g in m.groups()] for m in re.finditer(pattern, text)]
    assert found, f"{source}: no match for {pattern!r}: the kernel changed; update the table and the layout"
    assert all(f == expected for f in found), f"{source}: {pattern!r} writes {found}, the layout says {expected}"
