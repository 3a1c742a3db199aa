"""``python -m dustdata``."""

from __future__ import annotations

from dustdata.cli import main

if __name__ == "__main__":  # child processes import this module under another name
    main()
