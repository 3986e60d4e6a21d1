"""A known answer where fusion can lose (issue #46): one informative sense and three weak,
high-dimensional ones, few recordings, a nuisance per recording, and container instances as
groups. Each sense is a ``sensor_msgs/msg/JointState`` topic of its own robot part, its
joints' positions the features.

Given the class, the senses are independent, and every feature is Gaussian. Each recording
draws an offset per feature (its nuisance), shared by all its samples and independent of
the class: on the weak senses' uninformative joints it is large (a net that reads them can
tell the training recordings apart, and so learn their labels, from features that carry no
class at all), on every informative joint it is small. A sample's features given its class
are then Gaussian with the within-recording variance plus the nuisance's, independent per
feature, so the per-sample Bayes rule (the nuisance integrated out) is the sum of each
feature's Gaussian log-likelihood under those variances and the log prior: exact, in
closed form, on any validation rows (``validation_bayes``); ``population_bayes_accuracy``
is its accuracy under the generating distribution by Monte Carlo (200,000 draws: a
standard error under 0.12 points).

    python tests/knownanswer_weak.py OUT_DIR   # writes OUT_DIR/dataset and OUT_DIR/conf/data/
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from fillsense.bags import BagWriter
from knownanswer import manifest_column, vector_robot_config, write_data_config, write_manifest

CLASSES = ["empty", "quarter", "half", "full"]
INSTANCES = ["cup_a", "cup_b", "cup_c"]  # the manifest's instance column: one of each kind
LIFTS = 3  # lifts of each class in each instance: 36 recordings in all
SAMPLES_PER_RECORDING = 30
RATE_HZ = 20
SEED = 46
# sense -> (joints, informative joints, class step of an informative joint's mean in units
# of its within-recording std); the weak senses' informative joints are few among many
SENSES = {
    "grip": (6, 3, 0.8),
    "wrist": (40, 2, 0.2),
    "elbow": (40, 2, 0.2),
    "base": (40, 2, 0.2),
}
NUISANCE_INFORMATIVE = 0.2  # the per-recording offset's std on an informative joint
NUISANCE_NOISE = 1.2  # and on a weak sense's uninformative joint (the strong sense's: 0.2)


def topic(sense: str) -> str:
    return f"/{sense}/joint_states"


def joints(sense: str) -> list[str]:
    return [f"{sense}_j{i:02d}" for i in range(SENSES[sense][0])]


def parameters() -> dict[str, dict[str, np.ndarray]]:
    """Per sense, in raw units: the class means (C x D), the within-recording std (D,) and
    the per-recording offset's std (D,)."""
    rng = np.random.default_rng(SEED)
    k, out = len(CLASSES), {}
    for sense, (d, informative, step) in SENSES.items():
        scale = rng.uniform(0.05, 0.5, d)  # each joint its own units and origin
        origin = rng.uniform(-1.0, 1.0, d)
        mean = np.broadcast_to(origin, (k, d)).copy()
        at = rng.choice(d, informative, replace=False)
        for j in at:  # each informative joint orders the classes its own way
            mean[:, j] += scale[j] * step * rng.permutation(k)
        weak = sense != "grip"
        nuisance = np.full(d, NUISANCE_NOISE if weak else NUISANCE_INFORMATIVE)
        nuisance[at] = NUISANCE_INFORMATIVE
        out[sense] = {"mean": mean, "std": scale, "nuisance": scale * nuisance}
    return out


def priors() -> np.ndarray:
    return np.full(len(CLASSES), 1.0 / len(CLASSES))


def log_likelihood(sense: str, x: np.ndarray, params=None) -> np.ndarray:
    """log p(x | class) of single samples ``x`` (N x D), the recording's offset integrated
    out: N x C."""
    p = (params or parameters())[sense]
    var = p["std"] ** 2 + p["nuisance"] ** 2
    z2 = (x[:, None, :] - p["mean"][None]) ** 2 / var
    return (-0.5 * z2 - 0.5 * np.log(2 * np.pi * var)).sum(-1)


def bayes_predict(features: dict[str, np.ndarray]) -> np.ndarray:
    """The per-sample Bayes rule over the given senses (raw features, each N x D)."""
    params = parameters()
    score = sum(log_likelihood(s, x, params) for s, x in features.items()) + np.log(priors())
    return score.argmax(1)


def validation_bayes(dm, senses: list[str]) -> float:
    """The Bayes rule's accuracy over ``senses`` on ``dm``'s validation rows (a set-up
    FillDataModule of this data; the raw cached features)."""
    rows = dm.val_rows
    raw = {s: np.asarray(dm.arrays[s][rows], np.float64) for s in senses}
    return float((bayes_predict(raw) == dm.labels[rows]).mean())


def population_bayes_accuracy(senses: list[str], n: int = 200_000, seed: int = 1) -> float:
    """Monte Carlo accuracy of the per-sample Bayes rule under the generating distribution
    (a recording's offset and its sample drawn together: one sample per recording)."""
    rng = np.random.default_rng(seed)
    labels = rng.choice(len(CLASSES), n, p=priors())
    params = parameters()
    feats = {}
    for s in senses:
        p = params[s]
        d = p["mean"].shape[1]
        offset = p["nuisance"] * rng.standard_normal((n, d))
        feats[s] = p["mean"][labels] + offset + p["std"] * rng.standard_normal((n, d))
    return float((bayes_predict(feats) == labels).mean())


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def write_dataset(out: Path) -> Path:
    """OUT/recordings/<id>/ bags and OUT/manifest.csv (recording, label, container,
    instance); returns ``out``."""
    params = parameters()
    rng = np.random.default_rng(SEED + 1)
    rows = []
    (out / "recordings").mkdir(parents=True)
    period, n = 1_000_000_000 // RATE_HZ, SAMPLES_PER_RECORDING
    for c, name in enumerate(CLASSES):
        for r in range(LIFTS * len(INSTANCES)):
            rec = f"kw_{name}_{r:02d}"
            t0 = 1_700_000_000_000_000_000 + (len(rows) * 3600) * 1_000_000_000
            feats = {}
            for s, p in params.items():
                d = p["mean"].shape[1]
                offset = p["nuisance"] * rng.standard_normal(d)  # the recording's nuisance
                feats[s] = p["mean"][c] + offset + p["std"] * rng.standard_normal((n, d))
            with BagWriter(out / "recordings" / rec) as w:
                for s in SENSES:
                    w.add_topic(topic(s), "sensor_msgs/msg/JointState")
                for i in range(n):
                    stamp = t0 + i * period
                    for j, s in enumerate(SENSES):
                        w.write(
                            topic(s),
                            {
                                "header": {"stamp": _stamp(stamp), "frame_id": f"{s}_base"},
                                "name": joints(s),
                                "position": feats[s][i].tolist(),
                                "velocity": [],
                                "effort": [],
                            },
                            stamp + 1_000_000 + j * 100_000,
                        )
            instance = INSTANCES[r % len(INSTANCES)]
            rows.append({"recording": rec, "label": name, "container": "cup", "instance": instance})
    write_manifest(out, rows)
    return out


def instances(dataset: Path) -> dict[str, str]:
    """Each recording's instance, from the dataset's manifest."""
    return manifest_column(dataset, "instance")


def data_config(dataset: Path, cache: Path) -> dict:
    """This robot's data config (the format of conf/data/simulated.yaml)."""
    streams = {
        s: {
            "type": "vector",
            "sources": [{"topic": topic(s), "names": joints(s), "fields": ["position"]}],
        }
        for s in SENSES
    }
    return vector_robot_config(dataset, cache, streams, held_by="grip", lead="grip")


def write_config_dir(root: Path, dataset: Path, cache: Path) -> Path:
    """ROOT/data/knownanswer_weak.yaml, for ``hydra.searchpath=[file://ROOT]`` and
    ``data=knownanswer_weak``."""
    config = data_config(dataset, cache)
    title = "The weak-senses known-answer robot (tests/knownanswer_weak.py)"
    return write_data_config(root, "knownanswer_weak", title, config)


def main(argv: list[str]) -> None:
    """OUT: write the data (if not there) and its config; print each sense's and all senses'
    population Bayes accuracy."""
    out = Path(argv[0]).resolve()
    if not (out / "dataset" / "manifest.csv").exists():
        write_dataset(out / "dataset")
    write_config_dir(out / "conf", out / "dataset", out / "cache")
    print(f"data config: {out / 'conf' / 'data' / 'knownanswer_weak.yaml'}")
    for senses in [[s] for s in SENSES] + [list(SENSES)]:
        print(f"{'+'.join(senses):<24}{100 * population_bayes_accuracy(senses):>8.1f} %")


if __name__ == "__main__":
    main(sys.argv[1:])
