"""The service's own error family (loop, telemetry, CLI usage)."""

from __future__ import annotations

__all__ = ["AeroRtError"]


class AeroRtError(Exception):
    """A service-level error whose message is fit for a one-line CLI error."""
