"""``python -m fillsense.predict``: the entry point of the app ``fillsense.apps.predict``."""

from fillsense.apps.predict import main

if __name__ == "__main__":
    raise SystemExit(main())
