"""``python -m fillsense.export``: the entry point of ``fillsense.apps.export``."""

from fillsense.apps.export import main

if __name__ == "__main__":
    raise SystemExit(main())
