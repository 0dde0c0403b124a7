"""Metrics and reports: flow errors, rollouts, latencies."""
