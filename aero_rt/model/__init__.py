"""The bottom layer: the AERO's nonlinear model (``plant``) and the validated config
(``config``).

It imports numpy and scipy only, and nothing of the service around it, so the controllers
and the drivers stand on it without importing the service (docs/architecture.md).
"""
