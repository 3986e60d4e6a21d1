"""``python -m fillsense.stream RUN BAG [--realtime] [--output CSV]``: replay a recording
through the live classifier, message by message, as a robot would feed it.

RUN is a trained run directory, a sweep directory (its best run, ``--strategy`` to pick
one) or an export folder (``fillsense.export``). The bag's messages go to
``LiftClassifier`` in the bag's order under the causal rules (``data.causal``), at recorded
speed with ``--realtime``. The running verdict is printed on one updating line, then the
final one; ``--output`` writes the timeline (one row per sample) as CSV. Exit code 0, or 2
with a message on stderr."""

from __future__ import annotations

import argparse
import csv
import io
import sys
import time
from pathlib import Path

from fillsense.bags.reader import Bag, BagReadError
from fillsense.deploy.export import SIDECAR, ExportError
from fillsense.deploy.inputs import InputsError
from fillsense.deploy.stream import LiftClassifier, Verdict
from fillsense.ingest.box_sources import BOX_ERRORS
from fillsense.rundir.load import RunError, load_run
from fillsense.utils.atomic import write_text


def _line(v: Verdict) -> str:
    label = v.label or "undecided"
    return (
        f"{v.samples:4d} samples  {label:<14} {v.probability:5.2f} ({v.rule})  "
        f"log-prob: {v.log_prob or '-':<14} held: {'yes' if v.held else 'no '}"
    )


def replay(classifier: LiftClassifier, bag_path: Path, realtime: bool, out=sys.stdout):
    """The bag through ``classifier``; its verdicts, one per sample."""
    bag = Bag(bag_path)
    classifier.reset(bag_path.name)
    topics = classifier.topics
    bag.check_topics(topics)
    verdicts: list[Verdict] = []
    first, start = None, time.monotonic()
    lazy = list(classifier.engine.cameras)
    for topic, t, _, msg in bag.messages(
        topics, time_base=classifier.settings.time_base, lazy=lazy
    ):
        if realtime:
            first = t if first is None else first
            wait = (t - first) / 1e9 - (time.monotonic() - start)
            if wait > 0:
                time.sleep(wait)
        for v in classifier.feed(topic, t, msg):
            verdicts.append(v)
            print("\r" + _line(v), end="", file=out, flush=True)
    for v in classifier.finish():
        verdicts.append(v)
    if verdicts:
        print("\r" + _line(verdicts[-1]), file=out)
    return verdicts


def timeline_csv(verdicts: list[Verdict], class_names: list[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["stamp_ns", "samples", "verdict", "probability", "rule", "log_prob", "pred",
                *(f"prob_{c}" for c in class_names)])  # fmt: skip
    for v in verdicts:
        head = [v.stamp_ns, v.samples, v.label or "undecided", f"{v.probability:.6f}", v.rule]
        tail = [v.log_prob or "", v.sample_label or "undecided", *(f"{p:.6f}" for p in v.scores)]
        w.writerow(head + tail)
    return buf.getvalue()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fillsense.stream", description=__doc__)
    ap.add_argument("run", type=Path, help="a run, a sweep or an export folder")
    ap.add_argument("bag", type=Path, help="a rosbag2 folder or an .mcap")
    ap.add_argument("--strategy", help="with a sweep directory: the best run of this strategy")
    ap.add_argument("--annotations", type=Path, help="COCO boxes of the container's frames")
    ap.add_argument("--fixed-box", type=float, nargs=4, metavar=("X", "Y", "W", "H"),
                    help="one box for every frame (full-frame pixels), not the run's")  # fmt: skip
    ap.add_argument("--realtime", action="store_true", help="at the recorded speed")
    ap.add_argument("--output", type=Path, help="write the timeline as CSV here")
    args = ap.parse_args(argv)
    try:
        if (args.run / SIDECAR).exists() and not (args.run / "metrics.json").exists():
            clf = LiftClassifier.from_export(args.run, args.annotations, fixed_box=args.fixed_box)
        else:
            run = load_run(args.run, args.strategy)
            if run.which:  # a sweep: which of its runs answers
                print(run.which)
            clf = LiftClassifier.from_run(run, args.annotations, fixed_box=args.fixed_box)
        verdicts = replay(clf, args.bag, args.realtime)
    except (RunError, ExportError, InputsError, BagReadError, *BOX_ERRORS) as e:
        print(f"fillsense.stream: error: {e}", file=sys.stderr)
        return 2
    if not verdicts:
        print(
            f"fillsense.stream: {args.bag}: no sample (dropped: {dict(clf.dropped)}); "
            "'no box': pass --annotations listing this bag's frames (its name), or "
            "--fixed-box X Y W H; 'hand out of view', 'no tf at the frame': check the run's "
            "data.streams.<camera>.box.tf; 'not held': check data.held",
            file=sys.stderr,
        )
        return 2
    last = verdicts[-1]
    log_prob = (last.log_prob or "undecided") if clf.model.probabilities else "- (vote shares)"
    print(f"final: {last.label or 'undecided'} ({last.rule}, {last.samples} samples); "
          f"summed log-probabilities: {log_prob}")  # fmt: skip
    if args.output:
        write_text(args.output, timeline_csv(verdicts, clf.class_names))
        print(f"written: {args.output}")
    return 0
