"""``python -m fillsense.inspect``: the entry point of the app ``fillsense.apps.inspect``."""

from fillsense.apps.inspect import main

if __name__ == "__main__":
    raise SystemExit(main())
