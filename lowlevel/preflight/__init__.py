"""``archer preflight``: the robot on its stand checked as a whole before arming (docs/deployment.md, Preflight).

:mod:`~lowlevel.preflight.runner` runs the checks (:mod:`~lowlevel.preflight.bus`,
:mod:`~lowlevel.preflight.mocap`, :mod:`~lowlevel.preflight.motion`; evaluations in
:mod:`~lowlevel.preflight.checks`, bounds in :mod:`~lowlevel.preflight.config`);
:mod:`~lowlevel.preflight.marker` is what a ``--require-preflight`` lowlevel checks before arming.
"""
