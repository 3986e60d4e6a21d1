"""``python -m fillsense.robustness``: the entry point of the app ``fillsense.apps.robustness``."""

from fillsense.apps.robustness import main

if __name__ == "__main__":
    raise SystemExit(main())
