"""Recordings whose Bayes-optimal accuracy is known: class-conditional Gaussian features in
bags of another robot than the simulated one (one ``geometry_msgs/msg/WrenchStamped`` per
finger, a 30-joint ``sensor_msgs/msg/JointState`` of which a few joints carry the class), and
a data config of its own. Given the class, the two senses are independent and every sample
is an independent draw, so the Bayes rule is the sum of each sense's Gaussian
log-likelihood and the log prior.

    python tests/knownanswer.py OUT_DIR     # writes OUT_DIR/dataset and OUT_DIR/conf/data/
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import yaml

from fillsense.bags import BagWriter

if TYPE_CHECKING:
    import torch

CLASSES = ["empty", "quarter", "half", "full"]
RECORDINGS_PER_CLASS = [14, 12, 10, 12]  # unequal priors: the product vote's prior term matters
SAMPLES_PER_RECORDING = 120
RATE_HZ = 20
FINGERS = ["thumb", "index", "middle"]
JOINTS = [f"arm_j{i:02d}" for i in range(30)]  # in the message, in this order
SELECTED = JOINTS[29::-3]  # the data config reads 10 of them, by name, in another order
TACTILE_TOPICS = [f"/gripper/{f}/wrench" for f in FINGERS]
PROPRIO_TOPIC = "/arm/joint_states"
SEED = 12
# Each class's recordings are lifts of one of these containers in turn: every container holds
# every class, and nothing of the signal depends on it (the Bayes rule does not change), so a
# split that holds whole containers out keeps the known answer.
CONTAINERS = ["jar_a", "jar_b", "jar_c"]
# The containers' dataset is smaller (it tests the split, not the nets): two lifts of each
# class in each container, shorter lifts.
CONTAINER_LIFTS, CONTAINER_SAMPLES = 2, 40


def parameters() -> dict[str, dict[str, np.ndarray]]:
    """Per sense: raw-unit class means (C x D) and standard deviations (C x D)."""
    rng = np.random.default_rng(SEED)
    k = len(CLASSES)
    # tactile: 3 fingers x force xyz in newtons; the class shifts the mean (linear Bayes rule)
    t_scale = np.tile([4.0, 4.0, 9.0], 3)
    t_offset = np.tile([1.0, -2.0, 25.0], 3)
    t_mean = t_offset + t_scale * 0.65 * rng.standard_normal((k, 9))
    t_std = np.broadcast_to(t_scale, (k, 9)).copy()
    # proprio: the 10 selected joints x (position rad, effort N m), in the config's order
    # (positions, then efforts); most are noise with their own scales and offsets, three
    # efforts and one position shift with the class
    n = len(SELECTED)
    d = 2 * n
    scale = np.concatenate([rng.uniform(0.02, 0.3, n), rng.uniform(0.5, 30.0, n)])
    offset = np.concatenate([rng.uniform(-1.5, 1.5, n), rng.uniform(-40.0, 40.0, n)])
    p_mean = np.broadcast_to(offset, (k, d)).copy()
    p_std = np.broadcast_to(scale, (k, d)).copy()
    for j, step in ((n + 1, 0.9), (n + 4, -0.7), (n + 8, 0.55), (6, 0.3)):
        p_mean[:, j] += scale[j] * step * np.arange(k)
    return {"tactile": {"mean": t_mean, "std": t_std}, "proprio": {"mean": p_mean, "std": p_std}}


def log_likelihood(sense: str, x: np.ndarray, params=None) -> np.ndarray:
    """log p(x | class) for raw features ``x`` (N x D): N x C."""
    p = (params or parameters())[sense]
    mean, std = p["mean"][None], p["std"][None]
    z = (x[:, None, :] - mean) / std
    return (-0.5 * z**2 - np.log(std) - 0.5 * np.log(2 * np.pi)).sum(-1)


def priors() -> np.ndarray:
    n = np.asarray(RECORDINGS_PER_CLASS, float)
    return n / n.sum()


def bayes_predict(features: dict[str, np.ndarray], log_prior: np.ndarray) -> np.ndarray:
    """The Bayes rule over the given senses (raw features, each N x D)."""
    score = sum(log_likelihood(s, x) for s, x in features.items()) + log_prior
    return score.argmax(1)


def lift_bayes_accuracy(dm, senses: list[str]) -> float:
    """On ``dm``'s validation split: the accuracy of the Bayes rule on whole lifts (each
    lift's samples are independent draws given its class: their log-likelihoods add up)."""
    rows = dm.val_rows
    score = sum(log_likelihood(s, np.asarray(dm.arrays[s][rows], np.float64)) for s in senses)
    right = []
    for rec in np.unique(dm.recordings[rows]):
        mine = dm.recordings[rows] == rec
        right.append(
            int((score[mine].sum(0) + np.log(priors())).argmax()) == dm.labels[rows][mine][0]
        )
    return float(np.mean(right))


def lifts_held_out_bayes_accuracy(data: dict, seed: int, senses: list[str]) -> float:
    """``lift_bayes_accuracy`` on the validation lifts of ``data`` (a data config) split by
    recording with ``seed``: the split a lifts-held-out run of that seed makes."""
    from fillsense.data import build_datamodule

    split = {**data["split"], "method": "recording"}
    dm = build_datamodule({**data, "seed": seed, "split": split})
    dm.setup("fit")
    return lift_bayes_accuracy(dm, senses)


def population_bayes_accuracy(senses: list[str], n: int = 200_000, seed: int = 1) -> float:
    """Monte Carlo accuracy of the Bayes rule under the generating distribution."""
    rng = np.random.default_rng(seed)
    pr = priors()
    labels = rng.choice(len(CLASSES), n, p=pr)
    params = parameters()
    feats = {
        s: params[s]["mean"][labels]
        + params[s]["std"][labels] * rng.standard_normal((n, params[s]["mean"].shape[1]))
        for s in senses
    }
    return float((bayes_predict(feats, np.log(pr)) == labels).mean())


def validation_reference(dm, senses: list[str]) -> dict[str, float]:
    """On ``dm``'s validation split (a set-up FillDataModule of this data): the accuracy of
    the Bayes rule over ``senses`` (true parameters, raw cached features), and of a
    multinomial logistic regression fitted on the training split's normalised cached
    features (the plain learner a net must not fall below)."""
    import torch

    labels = dm.labels[dm.val_rows]
    raw = {s: np.asarray(dm.arrays[s][dm.val_rows], np.float64) for s in senses}
    bayes = float((bayes_predict(raw, np.log(priors())) == labels).mean())

    def features(rows):
        batch = next(iter(dm.loader(rows, shuffle=False, batch_size=len(rows), modalities=senses)))
        return torch.cat([batch[s] for s in senses], 1).double()

    x, y = features(dm.train_rows), torch.from_numpy(dm.labels[dm.train_rows])
    lr = logistic_regression(x, y, len(CLASSES), l2=1e-4)
    with torch.no_grad():
        logistic = float((lr(features(dm.val_rows)).argmax(1).numpy() == labels).mean())
    return {"bayes": bayes, "logistic": logistic}


def logistic_regression(
    x: torch.Tensor, y: torch.Tensor, classes: int, l2: float, max_iter: int = 500
) -> torch.nn.Linear:
    """Multinomial logistic regression with an L2 penalty on the weights, fitted by L-BFGS:
    the simple baseline a net is held against on the same features."""
    import torch

    torch.manual_seed(0)
    model = torch.nn.Linear(x.shape[1], classes).to(x.dtype)
    opt = torch.optim.LBFGS(model.parameters(), max_iter=max_iter, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(model(x), y) + l2 * model.weight.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return model


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def write_dataset(out: Path, containers: bool = False) -> Path:
    """OUT/recordings/<id>/ bags and OUT/manifest.csv (with a ``container`` column where
    ``containers``); returns ``out``."""
    params = parameters()
    rng = np.random.default_rng(SEED + 1)
    rows = []
    (out / "recordings").mkdir(parents=True)
    period = 1_000_000_000 // RATE_HZ
    per_class = [CONTAINER_LIFTS * len(CONTAINERS)] * len(CLASSES) if containers else None
    for c, count in enumerate(per_class or RECORDINGS_PER_CLASS):
        for r in range(count):
            rec = f"ka_{CLASSES[c]}_{r:02d}"
            t0 = 1_700_000_000_000_000_000 + (len(rows) * 3600) * 1_000_000_000
            n = CONTAINER_SAMPLES if containers else SAMPLES_PER_RECORDING
            tac = params["tactile"]["mean"][c] + params["tactile"]["std"][c] * rng.standard_normal(
                (n, 9)
            )
            pro = params["proprio"]["mean"][c] + params["proprio"]["std"][c] * rng.standard_normal(
                (n, 2 * len(SELECTED))
            )
            # every joint of the message: the selected ones carry the features, the rest noise
            position = rng.uniform(-1.0, 1.0, (n, len(JOINTS)))
            effort = rng.normal(0.0, 5.0, (n, len(JOINTS)))
            at = [JOINTS.index(j) for j in SELECTED]
            position[:, at], effort[:, at] = pro[:, : len(SELECTED)], pro[:, len(SELECTED) :]
            with BagWriter(out / "recordings" / rec) as w:
                for topic in TACTILE_TOPICS:
                    w.add_topic(topic, "geometry_msgs/msg/WrenchStamped")
                w.add_topic(PROPRIO_TOPIC, "sensor_msgs/msg/JointState")
                for i in range(n):
                    stamp = t0 + i * period
                    header = {"stamp": _stamp(stamp), "frame_id": "base"}
                    for f, topic in enumerate(TACTILE_TOPICS):
                        fx, fy, fz = (float(v) for v in tac[i, 3 * f : 3 * f + 3])
                        msg = {
                            "header": {"stamp": _stamp(stamp), "frame_id": f"{FINGERS[f]}_tip"},
                            "wrench": {
                                "force": {"x": fx, "y": fy, "z": fz},
                                "torque": {"x": 0.0, "y": 0.0, "z": 0.0},
                            },
                        }
                        w.write(topic, msg, stamp + 2_000_000 + f * 100_000)
                    w.write(
                        PROPRIO_TOPIC,
                        {
                            "header": header,
                            "name": JOINTS,
                            "position": position[i].tolist(),
                            "velocity": [0.0] * len(JOINTS),
                            "effort": effort[i].tolist(),
                        },
                        stamp + 3_000_000,
                    )
            rows.append({"recording": rec, "label": CLASSES[c]})
            if containers:
                rows[-1]["container"] = CONTAINERS[r % len(CONTAINERS)]
    write_manifest(out, rows)
    return out


def write_manifest(dataset: Path, rows: list[dict]) -> None:
    """DATASET/manifest.csv: one row per recording, the first row's keys as its columns."""
    with open(dataset / "manifest.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def manifest_column(dataset: Path, column: str) -> dict[str, str]:
    """Each recording's ``column``, from the dataset's manifest."""
    with open(dataset / "manifest.csv", newline="") as f:
        return {r["recording"]: r[column] for r in csv.DictReader(f)}


def containers(dataset: Path) -> dict[str, str]:
    """Each recording's container, from the dataset's manifest."""
    return manifest_column(dataset, "container")


def data_config(dataset: Path, cache: Path) -> dict:
    """This robot's data config (the format of conf/data/simulated.yaml)."""
    streams = {
        "tactile": {
            "type": "vector",
            "sources": [
                {"topic": t, "fields": ["wrench.force.x", "wrench.force.y", "wrench.force.z"]}
                for t in TACTILE_TOPICS
            ],
        },
        "proprio": {
            "type": "vector",
            "sources": [
                {"topic": PROPRIO_TOPIC, "names": SELECTED, "fields": ["position", "effort"]}
            ],
        },
    }
    return vector_robot_config(dataset, cache, streams, held_by="tactile", lead="proprio")


def vector_robot_config(dataset: Path, cache: Path, streams: dict, held_by: str, lead: str) -> dict:
    """The data config of a robot of vector senses alone (``streams``, in their order),
    always held, every sample its own (the known-answer robots here and
    tests/knownanswer_weak.py)."""
    return {
        "_target_": "fillsense.data.FillDataModule.from_config",
        "dataset_dir": str(dataset),
        "cache_dir": str(cache),
        "modalities": list(streams),
        "class_names": CLASSES,
        "streams": streams,
        "time_base": "header",
        "held": {  # always held; the thresholds apply to method force only
            "method": "none",
            "modality": held_by,
            "baseline_s": 0.25,
            "on_threshold": 150.0,
            "off_threshold": 100.0,
            "min_duration_s": 0.5,
            "smooth_s": 0.1,
        },
        "sync": {"lead": lead, "slop_ms": 5.0, "window_ms": 0.0},
        "preprocess": {  # no camera: these change nothing
            "image_size": 64,
            "margin": 0.15,
            "invert": True,
        },
        "split": {
            "method": "recording",
            "val_fraction": 0.2,
            "group": None,
            "folds": None,
            "fold": 0,
        },
        "seed": "${oc.select:seed,0}",
        "ingest_workers": 2,
        "on_bad_recording": "fail",
        "batch_size": 32,
        "num_workers": 0,
        "pin_memory": False,
        "device_cache": "off",
        "device_cache_fraction": 0.5,
        "device_cache_accelerator": "${oc.select:trainer.accelerator,cpu}",
    }


def write_config_dir(root: Path, dataset: Path, cache: Path) -> Path:
    """ROOT/data/knownanswer.yaml, for ``hydra.searchpath=[file://ROOT]`` and
    ``data=knownanswer``."""
    config = data_config(dataset, cache)
    title = "The known-answer robot (tests/knownanswer.py)"
    return write_data_config(root, "knownanswer", title, config)


def write_data_config(root: Path, name: str, title: str, config: dict) -> Path:
    """ROOT/data/NAME.yaml holding ``config``, under a comment line of ``title``."""
    (root / "data").mkdir(parents=True, exist_ok=True)
    text = f"# {title}\n" + yaml.safe_dump(config, sort_keys=False)
    (root / "data" / f"{name}.yaml").write_text(text)
    return root


def main(argv: list[str]) -> None:
    """OUT [SEED ...]: write the data (if not there) and its config; print the Bayes and the
    logistic-regression accuracy on each seed's validation split."""
    from fillsense.data import build_datamodule

    out, seeds = Path(argv[0]).resolve(), [int(a) for a in argv[1:]] or [0]
    if not (out / "dataset" / "manifest.csv").exists():
        write_dataset(out / "dataset")
    write_config_dir(out / "conf", out / "dataset", out / "cache")
    print(f"data config: {out / 'conf' / 'data' / 'knownanswer.yaml'}")
    print(
        f"{'senses':<16}{'population Bayes %':>20}"
        + "".join(f"{f'seed {s}: Bayes / logistic %':>30}" for s in seeds)
    )
    dms = []
    for s in seeds:
        dm = build_datamodule({**data_config(out / "dataset", out / "cache"), "seed": s})
        dm.prepare_data()
        dm.setup("fit")
        dms.append(dm)
    for senses in (["tactile"], ["proprio"], ["proprio", "tactile"]):
        cells = [validation_reference(dm, senses) for dm in dms]
        print(
            f"{'+'.join(senses):<16}{100 * population_bayes_accuracy(senses):>20.1f}"
            + "".join(f"{100 * c['bayes']:>21.1f} / {100 * c['logistic']:.1f}" for c in cells)
        )


if __name__ == "__main__":
    main(sys.argv[1:])
