"""``python -m fillsense.predict RUN RECORDING [RECORDING ...]``: what is in the container?

RUN is a trained run directory, or a sweep directory (its best run, ``--strategy`` to pick
one). Each recording (a rosbag2 folder or an .mcap, no manifest needed) goes through the
run's own ingestion (held phase, synchronisation, preprocessing, normalisation); the answer
is per sample and per recording, by the per-lift rule of the report and the live classifier
(``fillsense.verdicts``: the majority, the summed log-probabilities, a temporal kind's own)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

import torch

from fillsense.bags.reader import BagReadError, recording_name
from fillsense.data.datamodule import to_batch
from fillsense.deploy.inputs import InputsError, resolve_inputs
from fillsense.ingest import IngestError
from fillsense.ingest.box_sources import BOX_ERRORS
from fillsense.ingest.recording import ingest_recording
from fillsense.rundir.load import RunError, TrainedRun, load_run
from fillsense.utils.atomic import write_text
from fillsense.verdicts import UNDECIDED, lift_verdicts, prediction_name


class PredictError(ValueError):
    pass


def lift_verdict(run: TrainedRun, preds, scores) -> dict[str, dict]:
    """A recording's verdicts by the per-lift rule (``fillsense.verdicts``), from its samples
    in time order: the majority (with the share of samples that voted for it, and how many
    were undecided), the summed log-probability's (where the scores are probabilities, with
    that class's mean probability) and a sequential kind's own (its last sample's)."""
    names = run.class_names
    with_probs = run.strategy.scores_are_probabilities
    sequential = bool(getattr(run.strategy, "sequential", False))
    v = lift_verdicts(preds, scores if with_probs else None, sequential, len(names))
    samples = max(v.samples, 1)

    def name(c: int | None) -> str:
        return prediction_name(UNDECIDED if c is None else c, names)

    out = {
        "majority": {
            "class": name(v.majority),
            "fraction": 0.0 if v.majority is None else float(v.votes[v.majority]) / samples,
            "undecided_samples": v.undecided,
        }
    }
    if with_probs:
        out["log_prob"] = {
            "class": name(v.log_prob),
            "confidence": 0.0 if v.log_prob is None else float(scores[:, v.log_prob].mean()),
        }
    if sequential:
        out["own"] = {
            "class": name(v.own),
            "confidence": 0.0 if v.own is None else float(scores[-1, v.own]),
        }
    return out


def predict(
    run: TrainedRun,
    recordings: list[Path],
    annotations: Path | dict | None = None,
    fixed_box: tuple[float, float, float, float] | None = None,
) -> list[dict[str, Any]]:
    """``annotations``: one COCO file for every camera the model reads, or {image sense:
    file}; ``fixed_box``: one box [x, y, w, h] for every frame instead; a model that reads
    no camera, or whose box source reads the bags (tf, detections), needs neither
    (``deploy.inputs``)."""
    if missing := [str(p) for p in recordings if not Path(p).exists()]:
        raise PredictError(
            f"no such recording: {', '.join(missing)} (give rosbag2 folders or .mcap files)"
        )
    try:
        # the run's camera leads even where the model reads none: its stamps, not its frames
        inputs = resolve_inputs(run, annotations, fixed_box=fixed_box)
    except InputsError as e:
        raise PredictError(str(e)) from None
    settings, boxes = inputs.settings, inputs.boxes
    names = run.class_names
    out = []
    for path in recordings:
        name = recording_name(path)
        try:
            arrays, stats = ingest_recording(path, name, None, boxes, settings)
        except BagReadError as e:
            raise PredictError(
                f"{e} (the model {run.info['strategy']} needs {run.modalities})"
            ) from None
        except (IngestError, *BOX_ERRORS) as e:
            raise PredictError(str(e)) from None
        batch = to_batch({m: arrays[m] for m in run.modalities}, run.norm, settings.images)
        with torch.no_grad():
            rec = run.module.evaluate(batch)
        probs = rec.scores.numpy()
        preds = rec.pred.numpy()
        out.append(
            {
                "recording": name,
                "path": str(path),
                "samples": int(len(preds)),
                "dropped": stats["dropped"],
                "verdict": lift_verdict(run, preds, probs),
                "per_sample": [
                    {
                        "stamp_ns": int(t),
                        "pred": prediction_name(int(p), names),
                        "probs": {c: round(float(v), 5) for c, v in zip(names, pr, strict=True)},
                    }
                    for t, p, pr in zip(arrays["lead_ns"], preds, probs, strict=True)
                ],
            }
        )
    return out


def format_table(results: list[dict], run: TrainedRun) -> str:
    lines = [
        f"model: {run.info['strategy']} {run.modalities}",
        run.which or f"run: {run.path}",
        f"{'recording':<22}{'samples':>8}  {'summed log-probability':<28}{'majority':<26}"
        + ("its own (whole lift)" if any("own" in r["verdict"] for r in results) else ""),
    ]
    for r in results:
        lp, mj = r["verdict"].get("log_prob"), r["verdict"]["majority"]
        mean_txt = f"{lp['class']} ({lp['confidence']:.2f})" if lp else "- (no probabilities)"
        major_txt = f"{mj['class']} ({mj['fraction']:.0%} of samples)"
        own = r["verdict"].get("own")
        own_txt = f"{own['class']} ({own['confidence']:.2f})" if own else ""
        lines.append(
            f"{r['recording']:<22}{r['samples']:>8}  {mean_txt:<28}{major_txt:<26}{own_txt}"
        )
    return "\n".join(lines)


def _annotation_files(given: list[str] | None) -> Path | dict[str, Path] | None:
    if not given:
        return None
    if len(given) == 1 and "=" not in given[0]:
        return Path(given[0])
    out = {}
    for g in given:
        sense, eq, file = g.partition("=")
        if not eq:
            raise PredictError(f"--annotations {g}: with several, give each as SENSE=FILE")
        out[sense] = Path(file)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fillsense.predict", description=__doc__)
    ap.add_argument("run", type=Path, help="a trained run directory or a sweep directory")
    ap.add_argument("recordings", type=Path, nargs="+")
    ap.add_argument("--strategy", help="with a sweep directory: the best run of this strategy")
    ap.add_argument(
        "--annotations",
        action="append",
        metavar="[SENSE=]FILE",
        help="COCO boxes of the container: one file for every camera, or SENSE=FILE for each",
    )
    ap.add_argument("--fixed-box", type=float, nargs=4, metavar=("X", "Y", "W", "H"),
                    help="one box for every frame (full-frame pixels), not the run's")  # fmt: skip
    ap.add_argument("--output", type=Path, help="write the predictions as JSON here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    try:
        run = load_run(args.run, args.strategy)
        results = predict(run, args.recordings, _annotation_files(args.annotations), args.fixed_box)
    except (RunError, PredictError) as e:
        print(f"fillsense.predict: error: {e}", file=sys.stderr)
        return 2
    print(format_table(results, run))
    if args.output:
        write_text(
            args.output,
            json.dumps(
                {
                    "run": str(run.path),
                    "strategy": run.info["strategy"],
                    "modalities": run.modalities,
                    "recordings": results,
                },
                indent=1,
            ),
        )
        print(f"written: {args.output}")
    return 0
