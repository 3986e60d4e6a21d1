"""``python -m fillsense.ingest``: the entry point of the app ``fillsense.apps.ingest``."""

from fillsense.apps.ingest import main

if __name__ == "__main__":
    main()
