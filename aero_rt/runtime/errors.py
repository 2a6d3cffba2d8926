"""The service's own error family (loop, telemetry, CLI usage)."""

from __future__ import annotations

__all__ = ["AeroRtError", "RecordError"]


class AeroRtError(Exception):
    """A service-level error whose message is fit for a one-line CLI error."""


class RecordError(AeroRtError):
    """A record file (or its event log) that cannot be written or read back."""
