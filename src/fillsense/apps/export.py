"""``python -m fillsense.export RUN --format onnx|torchscript --out DIR``: a trained strategy
as one file a robot runs without the training stack.

RUN is a trained run directory, or a sweep directory (its best run, ``--strategy`` to pick
one, as predict picks). DIR gets ``model.onnx`` (or ``model.pt``, TorchScript) and
``model.json``: the class names, each input (the senses' cache values: an image sense's
crop as uint8 N x S x S x 3, a vector sense's fields as float32 N x D; a presence mask per
sense) and output, the run's key, and the data config's topics, fields, held-phase rule,
synchronisation and crop settings that make the inputs from a recording. The file holds the
normalisation, the nets with their temperatures, and the fusion or vote; a sequential kind
(``strategy=temporal``) is one step over one more sample of each lift and its state.
ONNX needs the deploy extra (``pip install 'fillsense[deploy]'``). Exit code 0, or 2 with a
message on stderr."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from fillsense.deploy import FORMATS, ExportError, export_run
from fillsense.deploy.inputs import InputsError
from fillsense.rundir.load import RunError, load_run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fillsense.export", description=__doc__)
    ap.add_argument("run", type=Path, help="a trained run directory or a sweep directory")
    ap.add_argument("--format", choices=sorted(FORMATS), default="onnx")
    ap.add_argument("--out", type=Path, required=True, help="the folder to write")
    ap.add_argument("--strategy", help="with a sweep directory: the best run of this strategy")
    ap.add_argument("--fixed-box", type=float, nargs=4, metavar=("X", "Y", "W", "H"),
                    help="the export's box for every frame (full-frame pixels)")  # fmt: skip
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    try:
        run = load_run(args.run, args.strategy)
        meta = export_run(run, args.format, args.out, fixed_box=args.fixed_box)
    except (RunError, ExportError, InputsError) as e:
        print(f"fillsense.export: error: {e}", file=sys.stderr)
        return 2
    if run.which:
        print(run.which)
    print(f"exported {run.info['strategy']} ({'+'.join(run.modalities)}): {args.out}")
    print(f"written: {args.out / FORMATS[args.format]}, {meta}")
    return 0
