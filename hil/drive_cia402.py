"""The drive's CiA 402 power stage, as a mixin of :class:`hil.drive.Drive`.

The state machine itself is the pure :func:`lowlevel.drivers.cia402.next_state` (controlword →
state) and :func:`~lowlevel.drivers.cia402.statusword` (state → 0x6041); this module applies it
to the drive: every change is recorded as a :class:`Transition`, a fault sets 0x603F / 0x1001 and
goes through FAULT REACTION ACTIVE (a persistent fault survives fault resets), a fault reset
clears the error with an EMCY 0x0000, and a communication loss takes the 0x6007 reaction
(1 fault, 2 disable voltage, 3 quick stop). The torque model: target torque 0x6071 (‰ of rated
torque 0x6076, mN·m) saturated at max torque 0x6072 (‰, statusword bit 11 while limiting) in
mode 10 (cyclic synchronous torque), through a first-order current-loop lag of time constant
``torque_time_constant`` (s): τ += (τ_target − τ)(1 − e^(−dt/T)); torque actual 0x6077 and current
actual 0x6078 in ‰ of rated. The thermal model (drive temperature 0x22A2, 0.1 °C): with
i = τ / k_t the current and the rated current i_r, dT/dt = ``heating_c_per_s``·(i / i_r)² − (T − T_a) /
``thermal_time_constant``, integrated exactly over each tick for the current held constant.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

from hil.drive_config import EMCY_NO_ERROR, EMCY_UNDER_VOLTAGE, DriveConfig, error_register_for
from hil.od import ObjectStore
from lowlevel.drivers.cia402 import MODE_CST, State402, next_state, statusword

_ENABLED_STATES = (State402.READY_TO_SWITCH_ON, State402.SWITCHED_ON, State402.OPERATION_ENABLED)


class Transition(NamedTuple):
    """A CiA 402 state change at drive time ``t`` (s)."""

    t: float
    old: State402
    new: State402
    reason: str


class PowerStage:
    """CiA 402 state changes, faults, the connection-loss reaction and the torque model of a drive."""

    config: DriveConfig
    store: ObjectStore
    _temperature_c: float
    state: State402
    transitions: list[Transition]
    _t: float
    _cw_prev: int
    _torque: float
    _limited: bool
    _fault_persistent: bool

    if TYPE_CHECKING:

        def _emcy(self, code: int) -> None: ...

        def torque_command(self) -> float: ...

    def _abort_connection(self, reason: str, code: int) -> None:
        """EMCY ``code``; if the power stage is (being) enabled, the 0x6007 reaction."""
        option = self.store.get(0x6007)
        active = self.state in (*_ENABLED_STATES, State402.QUICK_STOP_ACTIVE)
        if option == 1 and active:
            self._enter_fault(code, reason)
            return
        self._emcy(code)
        if option == 2 and self.state in (*_ENABLED_STATES, State402.QUICK_STOP_ACTIVE):
            self._transition(State402.SWITCH_ON_DISABLED, reason)
        elif option == 3:
            if self.state is State402.OPERATION_ENABLED:
                self._transition(State402.QUICK_STOP_ACTIVE, reason)
            elif self.state in _ENABLED_STATES:
                self._transition(State402.SWITCH_ON_DISABLED, reason)

    # --- CiA 402 -----------------------------------------------------------------------------

    def _transition(self, new: State402, reason: str) -> None:
        old = self.state
        self.state = new
        if new is not State402.OPERATION_ENABLED:
            self._torque = 0.0
        self.transitions.append(Transition(self._t, old, new, reason))

    def _enter_fault(self, code: int, reason: str) -> None:
        self.store.set(0x603F, 0, code)
        self.store.set(0x1001, 0, error_register_for(code))
        if self.state not in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
            self._transition(State402.FAULT_REACTION_ACTIVE, reason)
        self._emcy(code)

    def _apply_controlword(self, controlword: int) -> None:
        previous, self._cw_prev = self._cw_prev, controlword
        if self.state is State402.FAULT and self._fault_persistent:
            return
        new = next_state(self.state, controlword, previous, quick_stop_option=self.store.get(0x605A))
        if new is self.state:
            return
        self._transition(new, f"controlword 0x{controlword:04X}")
        if new is State402.SWITCH_ON_DISABLED and self.store.get(0x603F) != EMCY_NO_ERROR:
            self.store.set(0x603F, 0, EMCY_NO_ERROR)
            self.store.set(0x1001, 0, 0)
            self._emcy(EMCY_NO_ERROR)

    def _statusword(self) -> int:
        undervoltage = self.store.get(0x603F) == EMCY_UNDER_VOLTAGE
        return statusword(self.state, voltage_enabled=not undervoltage, internal_limit=self._limited)

    def _torque_target(self) -> float:
        """Saturated target torque (N·m) of the current-loop input."""
        self._limited = False
        if self.state is not State402.OPERATION_ENABLED or self.store.get(0x6061) != MODE_CST:
            return 0.0
        target = self.store.get(0x6071)
        limit = self.store.get(0x6072)
        self._limited = abs(target) > limit
        return _clamp(target, -limit, limit) * self.store.get(0x6076) / 1e6

    def _update_torque(self, dt: float) -> None:
        target = self._torque_target()
        if self.state is not State402.OPERATION_ENABLED:
            self._torque = 0.0
            return
        tau = self.config.torque_time_constant
        alpha = 1.0 if tau <= 0 else 1.0 - math.exp(-max(dt, 0.0) / tau)
        self._torque += (target - self._torque) * alpha

    def _update_temperature(self, dt: float) -> None:
        """T → T_eq + (T − T_eq)·e^(−dt/T_th), T_eq = T_a + heating·T_th·(i / i_r)² (the i²t model)."""
        cfg = self.config
        ratio = self.torque_command() * 1e3 / cfg.rated_torque_mnm  # i / i_r = τ / τ_r
        equilibrium = cfg.ambient_c + cfg.heating_c_per_s * cfg.thermal_time_constant * ratio * ratio
        decay = math.exp(-max(dt, 0.0) / cfg.thermal_time_constant)
        self._temperature_c = equilibrium + (self._temperature_c - equilibrium) * decay

    def _temperature_decidegrees(self) -> int:
        return _clamp(round(self._temperature_c * 10.0), -32768, 32767)

    def _torque_permille(self) -> int:
        rated = self.store.get(0x6076)
        return _clamp(round(self.torque_command() * 1e6 / rated), -32768, 32767) if rated else 0


def _clamp(value: int, low: int, high: int) -> int:
    return max(low, min(high, value))
