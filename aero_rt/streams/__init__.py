"""The streams beside the loop: telemetry (ZeroMQ PUB), the control socket, the Rerun bridge."""
