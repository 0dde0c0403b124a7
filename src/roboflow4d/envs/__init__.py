"""Simulator adapters. Each one is imported on its own, so the library works without any simulator."""
