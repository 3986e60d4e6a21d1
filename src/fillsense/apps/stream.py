"""``python -m fillsense.stream RUN BAG [--realtime] [--output CSV]``: replay a recording
through the live classifier, message by message, as a robot would feed it.

RUN is a trained run directory, a sweep directory (its best run, ``--strategy`` to pick
one) or an export folder (``fillsense.export``). The bag's messages go to
``LiftClassifier`` in the bag's order under the causal rules (``data.causal``), at recorded
speed with ``--realtime``. The running verdict is printed on one updating line, then the
final one; ``--output`` writes the timeline (one row per sample) as CSV, ``--output-mcap``
the camera, the crops the net saw and the running verdict as an MCAP file to watch in
Foxglove (``fillsense.deploy.watch``; examples/foxglove_layout.json lays it out), and
``--foxglove`` serves them live, at the recorded speed, to Foxglove's WebSocket connection
(``fillsense.deploy.live``, the ``foxglove`` extra). Exit code 0, or 2 with a message on
stderr."""

from __future__ import annotations

import argparse
import csv
import io
import sys
import time
from contextlib import ExitStack
from pathlib import Path

from fillsense.bags.reader import Bag, BagReadError
from fillsense.bags.writer import BagWriteError
from fillsense.deploy.export import SIDECAR, ExportError
from fillsense.deploy.inputs import InputsError
from fillsense.deploy.live import Live, LiveError
from fillsense.deploy.stream import LiftClassifier, Verdict
from fillsense.deploy.watch import Watch, recording
from fillsense.rundir.load import RunError, load_run
from fillsense.utils.atomic import write_text


def _line(v: Verdict) -> str:
    label = v.label or "undecided"
    return (
        f"{v.samples:4d} samples  {label:<14} {v.probability:5.2f} ({v.rule})  "
        f"log-prob: {v.log_prob or '-':<14} held: {'yes' if v.held else 'no '}"
    )


def replay(classifier: LiftClassifier, bag_path: Path, realtime: bool, out=None, watch=None):
    """The bag through ``classifier``; its verdicts, one per sample, printed to ``out``
    (sys.stdout as it is at the call). ``watch``: a ``deploy.watch.Watch`` that is given
    each message read and each verdict."""
    out = sys.stdout if out is None else out
    bag = Bag(bag_path)
    classifier.reset(bag_path.name)
    topics = classifier.topics
    bag.check_topics(topics)
    verdicts: list[Verdict] = []
    first, start = None, time.monotonic()
    lazy = list(classifier.engine.cameras)
    for topic, t, log_time, msg in bag.messages(
        topics, time_base=classifier.settings.time_base, lazy=lazy
    ):
        if realtime:
            first = t if first is None else first
            wait = (t - first) / 1e9 - (time.monotonic() - start)
            if wait > 0:
                time.sleep(wait)
        if watch is not None:
            watch.message(topic, t, log_time, msg)
        for v in classifier.feed(topic, t, msg):
            verdicts.append(v)
            print("\r" + _line(v), end="", file=out, flush=True)
            if watch is not None:
                watch.verdict(v)
    for v in classifier.finish():
        verdicts.append(v)
        if watch is not None:
            watch.verdict(v)
    if verdicts:
        print("\r" + _line(verdicts[-1]), file=out)
    return verdicts


_CONNECT = (
    "Foxglove: Open connection, Foxglove WebSocket, {}; the replay starts at the recorded "
    "speed once it subscribes"
)


class _NoSample(Exception):
    """A replay that gave no sample: the MCAP being written is dropped."""


def _replay(clf: LiftClassifier, args) -> tuple[list[Verdict], Watch | None]:
    """The replay, and its ``Watch`` where ``--output-mcap`` or ``--foxglove`` asks for one
    (no file is left by a replay that gives no sample, or fails)."""
    if not (args.output_mcap or args.foxglove):
        return replay(clf, args.bag, args.realtime), None
    with ExitStack() as stack:
        live = stack.enter_context(Live(port=args.foxglove_port)) if args.foxglove else None
        try:
            with recording(args.output_mcap, clf, args.bag, live) as watch:
                if live is not None:
                    print(_CONNECT.format(live.url), flush=True)
                    live.wait_for_viewer()
                paced = args.realtime or live is not None
                verdicts = replay(clf, args.bag, paced, watch=watch)
                if not verdicts:
                    raise _NoSample
        except _NoSample:
            return [], None
        if live is not None:
            time.sleep(1.0)  # the last messages on their way before the server stops
    return verdicts, watch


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
    ap.add_argument("--frame-size", type=int, nargs=2, metavar=("W", "H"),
                    help="with the data config's fixed_box: the camera's frame size")  # fmt: skip
    ap.add_argument("--realtime", action="store_true", help="at the recorded speed")
    ap.add_argument("--output", type=Path, help="write the timeline as CSV here")
    ap.add_argument("--output-mcap", type=Path, metavar="OUT.mcap",
                    help="write the camera, crops and verdicts here, for Foxglove")  # fmt: skip
    ap.add_argument("--foxglove", action="store_true",
                    help="serve them live to Foxglove (the foxglove extra)")  # fmt: skip
    ap.add_argument("--foxglove-port", type=int, default=8765, help="its WebSocket port")
    args = ap.parse_args(argv)
    try:
        if (args.run / SIDECAR).exists() and not (args.run / "metrics.json").exists():
            clf = LiftClassifier.from_export(args.run, args.annotations, args.frame_size)
        else:
            run = load_run(args.run, args.strategy)
            if run.which:  # a sweep: which of its runs answers
                print(run.which)
            clf = LiftClassifier.from_run(run, args.annotations, args.frame_size)
        verdicts, watch = _replay(clf, args)
    except (RunError, ExportError, InputsError, BagReadError, BagWriteError, LiveError) as e:
        print(f"fillsense.stream: error: {e}", file=sys.stderr)
        return 2
    if not verdicts:
        print(
            f"fillsense.stream: {args.bag}: no sample (dropped: {dict(clf.dropped)}); "
            "'no box': pass --annotations listing this bag's frames (its name), or set "
            "data.preprocess.fixed_box with --frame-size; 'not held': check data.held",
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
    if watch is not None:
        counts = ", ".join(f"{t} {n}" for t, n in watch.counts.items())
        print(f"{'written: ' + str(args.output_mcap) if args.output_mcap else 'served'}: "
              f"{counts} messages")  # fmt: skip
    return 0
