"""Dust-filter baselines and the metrics they are scored with, read from a built dataset."""
