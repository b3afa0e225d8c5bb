"""Tests of voltsense.actuation."""
