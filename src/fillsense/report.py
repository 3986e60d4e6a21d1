"""``python -m fillsense.report``: the entry point of the app ``fillsense.apps.report``."""

from fillsense.apps.report import main

if __name__ == "__main__":
    raise SystemExit(main())
