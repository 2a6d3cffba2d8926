"""Offline analysis: scenarios, metrics, campaigns, identification, excitation, bench harness."""
