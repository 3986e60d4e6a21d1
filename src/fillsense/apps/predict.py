"""``python -m fillsense.predict RUN RECORDING [RECORDING ...]``: what is in the container?

RUN is a trained run directory, or a sweep directory (its best run, ``--strategy`` to pick
one). Each recording (a rosbag2 folder or an .mcap, no manifest needed) goes through the
run's own ingestion (held phase, synchronisation, preprocessing, normalisation); the answer
is per sample and per recording (mean probability over the lift, and the majority vote)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import torch

from fillsense.bags.reader import BagReadError, recording_name
from fillsense.data.datamodule import to_batch
from fillsense.deploy.inputs import InputsError, resolve_inputs
from fillsense.ingest import IngestError
from fillsense.ingest.recording import ingest_recording
from fillsense.rundir.load import RunError, TrainedRun, load_run
from fillsense.strategies.voting import UNDECIDED, prediction_name
from fillsense.utils.atomic import write_text

log = logging.getLogger("fillsense.predict")


class PredictError(ValueError):
    pass


def predict(
    run: TrainedRun, recordings: list[Path], annotations: Path | dict | None = None
) -> list[dict[str, Any]]:
    """``annotations``: one COCO file for every camera, or {image sense: file}."""
    try:
        # the run's camera leads even where the model reads none: its stamps, not its frames
        inputs = resolve_inputs(run, annotations, recording=recordings[0] if recordings else None)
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
        except IngestError as e:
            raise PredictError(str(e)) from None
        batch = to_batch({m: arrays[m] for m in run.modalities}, run.norm, settings.images)
        with torch.no_grad():
            rec = run.module.evaluate(batch)
        probs = rec.scores.numpy()
        preds = rec.pred.numpy()
        mean = probs.mean(0)
        votes = Counter(int(p) for p in preds if p != UNDECIDED)
        majority, count = votes.most_common(1)[0] if votes else (UNDECIDED, 0)
        # a sequential kind's last sample read the whole lift (the samples are in time order)
        own = (
            {"own": {"class": names[int(probs[-1].argmax())], "confidence": float(probs[-1].max())}}
            if getattr(run.strategy, "sequential", False) and len(probs)
            else {}
        )
        out.append(
            {
                "recording": name,
                "path": str(path),
                "samples": int(len(preds)),
                "dropped": stats["dropped"],
                "verdict": {
                    "mean_probability": {
                        "class": names[int(mean.argmax())],
                        "confidence": float(mean.max()),
                    },
                    "majority": {
                        "class": prediction_name(majority, names),
                        "fraction": count / max(len(preds), 1),
                    },
                    **own,
                },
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
        f"model: {run.info['strategy']} {run.modalities} from {run.path}",
        *(
            ["picked: " + run.picked.replace("\n", "\n        ")]
            if run.picked != "the run given"
            else []
        ),
        f"{'recording':<22}{'samples':>8}  {'mean probability':<28}{'majority':<26}"
        + ("its own (whole lift)" if any("own" in r["verdict"] for r in results) else ""),
    ]
    for r in results:
        mp, mj = r["verdict"]["mean_probability"], r["verdict"]["majority"]
        mean_txt = f"{mp['class']} ({mp['confidence']:.2f})"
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
    ap.add_argument("--output", type=Path, help="write the predictions as JSON here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    try:
        run = load_run(args.run, args.strategy)
        results = predict(run, args.recordings, _annotation_files(args.annotations))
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
