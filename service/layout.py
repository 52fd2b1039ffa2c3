r"""The MPC's state layouts, named once: Pinocchio's (q, v), the chart state z (20) and the QP state x (17).

Pinocchio (free-flyer root, :mod:`service.model`): ``q = [p (3), quat xyzw (4), joints]``,
``v = [v_lin body (3), ω body (3), joints]``.

Chart state z (20, :mod:`service.chart`), about a base orientation q̄:

    z = [p 0:3, ξ 3:6, θ 6:9, ℓ 9, v_lin 10:13, ω 13:16, θ̇ 16:19, ℓ̇ 19]

p world position (m), ξ = log(q̄⁻¹ ⊗ q) (rad), θ wheel angles (rad), ℓ foot deflection (m),
v_lin body-frame linear velocity (m/s), ω body rates (rad/s), θ̇ wheel rates (rad/s), ℓ̇ (m/s).
``z[VEL] = v[RobotModel.perm]``; the configuration part ``z[CONFIG]`` advances with the rates
``z[CONFIG_RATES]`` (θ, ℓ with θ̇, ℓ̇).

QP state x (17): z without the wheel angles (nothing depends on them, ``QP_STATE``):

    x = [p 0:3, ξ 3:6, ℓ 6, v_lin 7:10, ω 10:13, θ̇ 13:16, ℓ̇ 16]

The C++ kernel (``service/native_rollout.cpp``, ``service/native_expm.cpp``) writes the same
offsets as literals; ``tests/test_layout.py`` reads them from the sources and compares them with
this module.
"""

from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------- Pinocchio q, v (free-flyer root)
#: position p (m, world) in q
Q_POS = slice(0, 3)
#: the root orientation, quaternion xyzw, in q
Q_QUAT = slice(3, 7)
#: body-frame linear velocity (m/s) in v
V_LIN = slice(0, 3)
#: body rates ω (rad/s) in v
V_OMEGA = slice(3, 6)

# ---------------------------------------------------------------- chart state z
#: length of z
NZ = 20
P = slice(0, 3)
XI = slice(3, 6)
THETA = slice(6, 9)
#: the foot deflection ℓ (an index)
ELL = 9
#: the configuration part [p, ξ, θ, ℓ]
CONFIG = slice(0, 10)
#: the joints' configuration [θ, ℓ] (advanced by ``CONFIG_RATES``)
JOINTS = slice(6, 10)
#: the velocity part [v_lin, ω, θ̇, ℓ̇] = v[perm]
VEL = slice(10, 20)
LIN_VEL = slice(10, 13)
OMEGA = slice(13, 16)
THETA_DOT = slice(16, 19)
#: the foot rate ℓ̇ (an index)
ELL_DOT = 19
#: the joints' rates [θ̇, ℓ̇]
CONFIG_RATES = slice(16, 20)
#: the joints' rates within the velocity part (``perm[VEL_JOINTS]`` are their v indices)
VEL_JOINTS = slice(CONFIG_RATES.start - VEL.start, CONFIG_RATES.stop - VEL.start)
#: the rates [ω, θ̇, ℓ̇] (the angular momentum's support)
RATES = slice(13, 20)
#: the rates within the velocity part (columns of the momentum map K (3, 10))
VEL_RATES = slice(RATES.start - VEL.start, RATES.stop - VEL.start)

# ---------------------------------------------------------------- QP state x
#: z entries that form the QP state, in order
QP_STATE = np.r_[P, XI, ELL, VEL]
#: length of x
NX = len(QP_STATE)
QP_P = slice(0, 3)
QP_XI = slice(3, 6)
QP_ELL = 6
#: the configuration part [p, ξ, ℓ] of x (the first entries of ``QP_STATE``)
QP_CONFIG = slice(0, 7)
#: the velocity part [v_lin, ω, θ̇, ℓ̇] of x (= z[VEL])
QP_VEL = slice(7, 17)
QP_LIN_VEL = slice(7, 10)
QP_OMEGA = slice(10, 13)
QP_THETA_DOT = slice(13, 16)
QP_ELL_DOT = 16
#: [ω, θ̇, ℓ̇] in x (= z[RATES])
QP_RATES = slice(10, 17)


def qp_index(z_index: int) -> int:
    """Where entry ``z_index`` of z sits in the QP state (ValueError for a wheel angle)."""
    hits = np.flatnonzero(QP_STATE == z_index)
    if hits.size == 0:
        raise ValueError(f"qp_index: z[{z_index}] is not part of the QP state (the wheel angles z[6:9] are not)")
    return int(hits[0])
