"""Tests of voltsense.estimation and the measurement table reader."""
