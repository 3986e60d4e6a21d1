"""``python -m fillsense.stream``: the entry point of ``fillsense.apps.stream``; and the live
classifier itself, ``fillsense.stream.LiftClassifier`` (``fillsense.deploy.stream``)."""

from fillsense.deploy.stream import LiftClassifier, Verdict

__all__ = ["LiftClassifier", "Verdict"]

if __name__ == "__main__":
    from fillsense.apps.stream import main

    raise SystemExit(main())
