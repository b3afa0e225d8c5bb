"""Measurements: reading measurement tables and sensor models."""
