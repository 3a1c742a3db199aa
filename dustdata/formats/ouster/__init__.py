"""Ouster sensors: lidar profiles, metadata, packets, sweeps, XYZ geometry; sweeps encoded back into packets."""
