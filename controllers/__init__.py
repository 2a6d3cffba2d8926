"""Controller synthesis (offline) and the run-time controller bank.

Offline, Algorithm 1 of the paper: :mod:`aero_rt.controllers.rga` (eq. 1-2, 10),
:mod:`aero_rt.controllers.lsdp` (eq. 3-5), :mod:`~aero_rt.controllers.design`
(eq. 7-9, discretisation,
``design_bank``), :mod:`aero_rt.controllers.checks` (stability, cross-stability, nu-gap) and
:mod:`aero_rt.controllers.bankfile` (the versioned bank file). State-space plumbing shared by them
lives in :mod:`aero_rt.controllers.statespace`. On line,
:mod:`aero_rt.controllers.bank` runs a loaded
bank (the switched controller of eqs. 13 and 29).

Importing this package is cheap: nothing is imported here.
"""

__all__: list[str] = []
