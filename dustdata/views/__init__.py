"""Outputs written from the store (S3DIS, labelCloud, Rerun)."""

from __future__ import annotations
