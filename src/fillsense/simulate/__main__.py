"""``python -m fillsense.simulate``: the entry point of the app ``fillsense.apps.simulate``."""

from fillsense.apps.simulate import main

if __name__ == "__main__":
    main()
