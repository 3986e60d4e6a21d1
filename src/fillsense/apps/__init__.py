"""The command-line apps, one module each (``python -m fillsense.<app>`` or ``fillsense-<app>``):
simulate, ingest, inspect, export_frames, train, report, predict, robustness. They use the
library below them (bags, ingest, data, nets, strategies, rundir) and never each other."""
