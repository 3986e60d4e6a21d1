"""``python -m fillsense.export_frames``: the entry point of ``fillsense.apps.export_frames``."""

from fillsense.apps.export_frames import main

if __name__ == "__main__":
    raise SystemExit(main())
