"""Zenoh telemetry: publishers for the processes, the live monitor, and MCAP recording."""
