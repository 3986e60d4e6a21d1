"""Export a trained run's inference path (``modules``) as one ONNX or TorchScript file with a
JSON sidecar that says everything a consumer needs (``SIDECAR``), and run an export back
(``ExportedModel``: onnxruntime or torch.jit, numpy in and out)."""

from __future__ import annotations

import io
import json
import logging
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf

from fillsense import __version__
from fillsense.deploy.inputs import resolve_inputs, with_fixed_box
from fillsense.deploy.message_types import for_sidecar
from fillsense.deploy.modules import (
    STATE_MEANING,
    STATE_NAMES,
    FramePath,
    StepPath,
    present_name,
)
from fillsense.formats import run_files
from fillsense.ingest import parse_data_config
from fillsense.ingest.causal import read_topics
from fillsense.rundir.load import TrainedRun
from fillsense.utils.atomic import write_bytes, write_text

FORMATS = {"onnx": "model.onnx", "torchscript": "model.pt"}
SIDECAR = "model.json"
EXAMPLE_ROWS = 3  # the rows traced; any number runs (the batch axis is dynamic)


class ExportError(ValueError):
    """An export that cannot be made or read; says what to do."""


def _sense_table(run: TrainedRun, images: set) -> list[dict[str, Any]]:
    out = []
    for m in run.modalities:
        image = m in images
        out.append(
            {
                "name": m,
                "type": "image" if image else "vector",
                "shape": ["N", *run.info["dims"][m]],
                "dtype": "uint8" if image else "float32",
                "is": (
                    "the crop of the container's box, resized, as ingestion makes it (RGB, "
                    "channels last, 0-255; see data.preprocess)"
                    if image
                    else "the synchronised fields of the sense's sources in the data "
                    "config's order (data.streams), in the recordings' units"
                ),
            }
        )
    return out


def exportable(run: TrainedRun) -> tuple[torch.nn.Module, list[str], list[str], bool]:
    """The run's path as a traceable module, its input and output names, and whether it is
    a sequential kind's step."""
    data = parse_data_config(OmegaConf.to_container(run.cfg.data, resolve=True))
    images = set(data.images)
    senses = list(run.modalities)
    sequential = bool(getattr(run.strategy, "sequential", False))
    inputs = [*senses, *(present_name(m) for m in senses)]
    outputs = ["scores", "pred"]
    if not sequential:
        return FramePath(run.module.model, senses, run.norm, images).eval(), inputs, outputs, False
    path = StepPath(run.module.model, senses, run.norm, images).eval()
    state = STATE_NAMES[: len(path.initial_state(1))]
    return path, [*inputs, *state], [*outputs, *(f"next_{s}" for s in state)], True


def _example(run: TrainedRun, path: torch.nn.Module, sequential: bool) -> tuple:
    g = torch.Generator().manual_seed(0)
    values = []
    for m in run.modalities:
        dims = run.info["dims"][m]
        if len(dims) == 3:
            values.append(torch.randint(0, 256, (EXAMPLE_ROWS, *dims), generator=g).to(torch.uint8))
        else:
            values.append(torch.randn(EXAMPLE_ROWS, *dims, generator=g))
    values += [torch.ones(EXAMPLE_ROWS, dtype=torch.bool) for _ in run.modalities]
    if sequential:
        values += list(path.initial_state(EXAMPLE_ROWS))
    return tuple(values)


def _dynamic_shapes(example: tuple, sequential: bool, senses: int) -> dict:
    rows = torch.export.Dim("rows", min=1)
    shapes = [{0: rows} for _ in range(2 * senses)]
    if sequential:  # (B, C), (B, 1), (layers, B, hidden)
        shapes += [{0: rows}, {0: rows}, {1: rows}][: len(example) - 2 * senses]
    return {"values": tuple(shapes)}


def _serialised(path: torch.nn.Module, example: tuple, fmt: str, names) -> bytes:
    """The export as one file's bytes (ONNX: weights inside, no external data file)."""
    inputs, outputs = names
    # the exporter's notes on optional torchvision ops and its own deprecations are not the
    # user's to act on
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    with torch.no_grad(), warnings.catch_warnings():
        # and the tracer's notes on nn.GRU's shape checks, which it keeps as constants
        warnings.simplefilter("ignore", (UserWarning, FutureWarning, DeprecationWarning))
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        if fmt == "onnx":
            program = torch.onnx.export(
                path,
                example,
                dynamo=True,
                dynamic_shapes=_dynamic_shapes(
                    example, isinstance(path, StepPath), len(path.senses)
                ),
                input_names=inputs,
                output_names=outputs,
                verbose=False,
            )
            return program.model_proto.SerializeToString()
        buffer = io.BytesIO()
        torch.jit.save(torch.jit.trace(path, example, check_trace=False), buffer)
        return buffer.getvalue()


def sidecar(
    run: TrainedRun, fmt: str, inputs, outputs, first_state: tuple | None, fixed_box=None
) -> dict[str, Any]:
    """What a consumer of the export needs besides the file: the run, the classes, each
    input and output, and the data config's ingestion rules (topics, fields, held phase,
    synchronisation, crop and resize) that make its inputs from a recording.
    ``first_state``: a sequential kind's state before a lift (None: a frame kind)."""
    sequential = first_state is not None
    data = OmegaConf.to_container(run.cfg.data, resolve=True)
    if fixed_box is not None:  # --fixed-box: the export crops every frame there
        data = with_fixed_box(data, fixed_box)
    # the consumer brings the boxes: the settings say which cameras need them
    settings = resolve_inputs(run, with_boxes=False, fixed_box=fixed_box).settings
    metrics = run_files.read_metrics(run.path) if (run.path / run_files.METRICS).exists() else {}
    info = {
        "format": fmt,
        "file": FORMATS[fmt],
        "fillsense_version": __version__,
        "run": {
            "path": str(run.path),
            "key": metrics.get("config_hash"),
            "cache": run.info.get("cache"),
            "strategy": run.info["strategy"],
            "kind": run.info.get("kind"),
            "seed": metrics.get("seed"),
            "split": metrics.get("split"),
            "validation_accuracy": metrics.get("accuracy"),
        },
        "class_names": run.class_names,
        "senses": _sense_table(run, set(settings.images)),
        "inputs": inputs,
        "outputs": outputs,
        "scores": (
            "class probabilities"
            if getattr(getattr(run.module.model, "rule", None), "probabilistic", True)
            else "vote shares of the senses present (pred -1: a tie, undecided)"
        ),
        "undecided": -1,
        "presence": (
            f"{present_name('<sense>')}: bool (N,), True where the sense works; a False "
            "sample's sense is treated as missing, as in training and robustness"
        ),
        "sequential": sequential,
        # the whole data config: its streams (topics, fields), time base, held-phase rule,
        # sync, preprocess (crop margin, size, inversion, fixed box) and causal switch, what
        # fillsense.stream parses to apply the same ingestion live
        "data": {k: v for k, v in data.items() if k != "_target_"},
        # what a new recording's ingestion applies of it (deploy/inputs.py), so that a
        # consumer needs no fillsense to know: the held-phase rule (a manifest's is the force
        # rule: a robot has no manifest row), the cameras whose crops the model reads (each
        # needs the container's box), and the cameras read for their stamps alone (they lead
        # the synchronisation; their frames are never decoded)
        "ingestion": {
            "held": settings.held.method,
            "boxes": list(settings.cropped),
            # each of them's box source and its settings (data.streams.<camera>.box)
            "box_sources": {m: c.box.fingerprint() for m, c in settings.cropped.items()},
            "stamps_only": list(settings.stamps_only),
        },
        # each topic's pkg/msg/Type, from the schemas of a recording of the run's dataset:
        # what a ROS node subscribes with
        "message_types": for_sidecar(data, read_topics(settings)),
    }
    if sequential:
        state = [s for s in STATE_NAMES if s in inputs]
        hidden = first_state[2].shape if len(first_state) > 2 else None
        hidden = None if hidden is None else [int(hidden[0]), int(hidden[2])]
        info["state"] = {
            "inputs": state,
            "outputs": [f"next_{s}" for s in state],
            "meaning": {s: STATE_MEANING[s] for s in state},
            "initial": "zeros (float32) before a lift's first sample",
            "hidden_shape": hidden,
            "rows": "B lifts, one sample of each per call; scores: the verdict on each lift so far",
        }
    else:
        info["rows"] = "N samples, each classified from its own senses"
    return info


def export_run(run: TrainedRun, fmt: str, out: Path, fixed_box=None) -> Path:
    """``out``/model.onnx or model.pt and ``out``/model.json (the sidecar); its path.
    ``fixed_box`` [x, y, w, h]: the sidecar's box source of every camera is this box."""
    if fmt not in FORMATS:
        raise ExportError(f"--format must be one of {sorted(FORMATS)}, got {fmt!r}")
    if fmt == "onnx":
        try:
            import onnxscript  # noqa: F401  (torch's ONNX exporter needs it)
        except ImportError:
            raise ExportError(
                "ONNX export needs the deploy extra: pip install 'fillsense[deploy]' "
                "(onnx, onnxscript, onnxruntime); or use --format torchscript"
            ) from None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path, inputs, outputs, sequential = exportable(run)
    blob = _serialised(path, _example(run, path, sequential), fmt, (inputs, outputs))
    write_bytes(out / FORMATS[fmt], blob)
    first_state = path.initial_state(1) if sequential else None
    meta = sidecar(run, fmt, inputs, outputs, first_state, fixed_box)
    write_text(out / SIDECAR, json.dumps(meta, indent=1) + "\n")
    return out / SIDECAR


def presence(senses: list[str], n: int, present: dict | None) -> dict[str, np.ndarray]:
    """Each sense's presence mask of ``n`` samples: ``present``'s where it gives one, else
    all True (every sensor works)."""
    given = present or {}
    return {
        m: np.ones(n, bool) if given.get(m) is None else np.asarray(given[m], bool) for m in senses
    }


class ExportedModel:
    """An export read back: ``__call__`` for a frame kind, ``step`` for a sequential one;
    numpy arrays in (each sense's cache values, optional presence masks) and out."""

    def __init__(self, folder: Path) -> None:
        folder = Path(folder)
        try:
            self.info = json.loads((folder / SIDECAR).read_text())
        except FileNotFoundError:
            raise ExportError(
                f"{folder}: no {SIDECAR}; export a run with python -m fillsense.export"
            ) from None
        self.senses = [s["name"] for s in self.info["senses"]]
        self.dtypes = {s["name"]: np.dtype(s["dtype"]) for s in self.info["senses"]}
        self.dims = {s["name"]: tuple(s["shape"][1:]) for s in self.info["senses"]}
        self.sequential = bool(self.info["sequential"])
        # a hard vote's scores are vote shares: no summed log-probability verdict
        self.probabilities = self.info["scores"] == "class probabilities"
        file = folder / self.info["file"]
        if self.info["format"] == "onnx":
            try:
                import onnxruntime as ort
            except ImportError:
                raise ExportError(
                    f"{file}: running an ONNX export needs onnxruntime "
                    "(pip install 'fillsense[deploy]')"
                ) from None
            session = ort.InferenceSession(str(file), providers=["CPUExecutionProvider"])
            wanted = {i.name for i in session.get_inputs()}  # what the graph kept
            self._run = lambda feeds: session.run(
                None, {k: v for k, v in feeds.items() if k in wanted}
            )
        else:
            module = torch.jit.load(str(file))
            names = self.info["inputs"]

            def run(feeds: dict) -> list[np.ndarray]:
                with torch.no_grad():
                    got = module(*(torch.from_numpy(np.ascontiguousarray(feeds[n])) for n in names))
                return [t.numpy() for t in got]

            self._run = run

    def _feeds(self, senses: dict[str, np.ndarray], present: dict | None) -> dict:
        if missing := [m for m in self.senses if m not in senses]:
            raise ExportError(
                f"the export reads {self.senses}; missing {missing} (pass it, with "
                f"present[{missing[0]!r}] False where the sensor failed)"
            )
        feeds = {m: np.asarray(senses[m], self.dtypes[m]) for m in self.senses}
        masks = presence(self.senses, len(senses[self.senses[0]]), present)
        return feeds | {present_name(m): masks[m] for m in self.senses}

    def __call__(self, senses: dict[str, np.ndarray], present: dict | None = None):
        """(scores (N, C), pred (N,)) of N samples."""
        if self.sequential:
            raise ExportError("a sequential kind's export runs one step at a time: use step()")
        scores, pred = self._run(self._feeds(senses, present))
        return scores, pred

    def initial_state(self, lifts: int = 1) -> list[np.ndarray]:
        shapes = {
            "state_evidence": (lifts, len(self.info["class_names"])),
            "state_samples": (lifts, 1),
        }
        state = self.info["state"]["inputs"]
        if "state_hidden" in state:
            layers, hidden = self.info["state"]["hidden_shape"]
            shapes["state_hidden"] = (layers, lifts, hidden)
        return [np.zeros(shapes[s], np.float32) for s in state]

    def step(self, senses: dict, state: list[np.ndarray], present: dict | None = None):
        """(scores (B, C), pred (B,), next state) after one more sample of each of B lifts."""
        feeds = self._feeds(senses, present) | dict(
            zip(self.info["state"]["inputs"], state, strict=True)
        )
        scores, pred, *state = self._run(feeds)
        return scores, pred, state
