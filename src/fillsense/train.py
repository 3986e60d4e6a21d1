"""``python -m fillsense.train``: the entry point of the app ``fillsense.apps.train``."""

from fillsense.apps.train import main

if __name__ == "__main__":
    main()
