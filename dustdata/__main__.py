"""``python -m dustdata``."""

from __future__ import annotations

from dustdata.cli import main

main()
