"""What the strategy kinds (``kinds``) share: the unimodal nets of a seed, trained here or
taken from the store, the stacking features of mid fusion and the checks of a config's
batching and model selection. Everything that varies is in the composed config."""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf
from torch import nn

from fillsense.data import FillDataModule
from fillsense.ingest import DataConfigError, parse_data_config
from fillsense.nets import use_channels_last
from fillsense.strategies.calibration import TemperatureScaled, calibration, fit_temperature
from fillsense.strategies.metrics import LearningCurve
from fillsense.strategies.modules import Classifier, UnimodalModule
from fillsense.strategies.store import ModelStore, store_key, versioned

log = logging.getLogger(__name__)


class StrategyError(ValueError):
    """A strategy that cannot run with this config; says what to do."""


# What the inner set's early stopping and checkpoint watch (metrics.LearningCurve); accuracy
# is maximised, the losses minimised.
MONITORS = ("loss", "calibrated_loss", "accuracy")


def check_batching(where: str, c: DictConfig) -> None:
    for key in ("batch_size", "batches_per_read"):
        v = c.get(key)
        if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
            raise StrategyError(f"{where}.{key} must be a positive integer, got {v!r}")


def check_selection(where: str, c: DictConfig) -> None:
    """The model-selection keys of a unimodal recipe (conf/unimodal/selected.yaml)."""
    sel = c.get("selection")
    if sel is None:
        if c.get("calibrate"):
            raise StrategyError(
                f"{where}.calibrate needs {where}.selection: the temperature is fitted on the "
                "inner validation set that selection carves from the training split"
            )
        return
    folds = sel.get("folds", 1)
    if not isinstance(folds, int) or isinstance(folds, bool) or folds < 1:
        raise StrategyError(f"{where}.selection.folds must be a positive integer, got {folds!r}")
    fraction = sel.get("inner_fraction")
    if (folds == 1 or fraction is not None) and (
        not isinstance(fraction, float) or not 0 < fraction < 1
    ):
        raise StrategyError(f"{where}.selection.inner_fraction must be in (0, 1), got {fraction!r}")
    if folds > 1 and sel.get("refit") is not True:
        raise StrategyError(
            f"{where}.selection.folds={folds} keeps the net that the refit trains on the whole "
            f"training split: set {where}.selection.refit=true (or folds=1)"
        )
    patience = sel.get("patience")
    if not isinstance(patience, int) or isinstance(patience, bool) or patience < 1:
        raise StrategyError(
            f"{where}.selection.patience must be a positive integer, got {patience!r}"
        )
    if sel.get("monitor") not in MONITORS:
        raise StrategyError(
            f"{where}.selection.monitor must be one of {MONITORS}, got {sel.get('monitor')!r}"
        )
    if not isinstance(sel.get("refit", False), bool):
        raise StrategyError(
            f"{where}.selection.refit must be true or false, got {sel.get('refit')!r}"
        )


def sense_kinds(cfg: DictConfig) -> dict[str, str]:
    """Every sense of a composed (or a run's) config and its type, ``image`` or ``vector``:
    what its data config says (``DataConfig.kind``)."""
    data = parse_data_config(OmegaConf.to_container(cfg.data, resolve=True))
    return {m: data.kind(m) for m in data.streams}


def recipe_key(unimodal: DictConfig, sense: str, kind: str) -> str:
    """The entry of conf/unimodal/ that trains ``sense``: its own (``unimodal.<sense>``) where
    the recipe has one, else its type's (``unimodal.image``, ``unimodal.vector``)."""
    return sense if sense in unimodal else kind


def unimodal_recipe(unimodal: DictConfig, sense: str, kind: str) -> DictConfig:
    return unimodal[recipe_key(unimodal, sense, kind)]


def net_inputs(kind: str, dims) -> dict[str, int]:
    """The input keyword of a unimodal net builder for a sense of type ``kind`` and cache
    dims ``dims``: image side for the CNN, width for MLPs."""
    return {"image_size": dims[0]} if kind == "image" else {"in_dim": dims[0]}


def sample_shape(kind: str, dims) -> tuple[int, ...]:
    """The shape of one sample of a sense in a batch: the cache keeps an image as
    side x side x 3, a batch holds it channels first."""
    d = tuple(dims)
    return (3, d[0], d[1]) if kind == "image" else d


def _seed_for(key: str) -> int:
    return int(key[:8], 16) % (2**31)


def trainer_for(cfg: DictConfig, **overrides) -> L.Trainer:
    return instantiate(cfg.trainer, **overrides)


def predict_logits(
    net: nn.Module, modality: str, dm: FillDataModule, rows: np.ndarray
) -> torch.Tensor:
    net.eval()
    out = []
    home = next(net.parameters()).device
    try:
        with torch.no_grad():
            for batch in dm.loader(rows, shuffle=False, batch_size=256, modalities=[modality]):
                x = batch[modality]  # on the training device under data.device_cache
                out.append(net.to(x.device)(x).cpu())
    finally:
        net.to(home)  # the store keeps the weights where they were (host ones load anywhere)
    return torch.cat(out) if out else torch.zeros(0, dm.num_classes)


def predict_probs(
    net: nn.Module, modality: str, dm: FillDataModule, rows: np.ndarray
) -> torch.Tensor:
    return predict_logits(net, modality, dm, rows).softmax(-1)


def _net_material(
    cfg: DictConfig,
    dm: FillDataModule,
    modality: str,
    rows: np.ndarray,
    fold: tuple[int, int] | None,
) -> dict:
    """What the weights of a unimodal net depend on (its store key's material, before the
    code's version is added)."""
    ucfg = unimodal_recipe(cfg.unimodal, modality, dm.config.kind(modality))
    material = {
        "cache": dm.meta["key"],
        "split": {k: dm.split_info()[k] for k in ("method", "seed", "val_fraction")},
        "seed": int(cfg.seed),
        "modality": modality,
        "normalisation": dm.normalisation_digest(modality),
        "fold": fold,
        "rows": store_key({"rows": rows.tolist()}),
        # how many batches a read holds changes no weight (the same steps): not in the key
        "net": {
            k: v
            for k, v in OmegaConf.to_container(ucfg, resolve=True).items()
            if k != "batches_per_read"
        },
    }
    precision = str(cfg.trainer.get("precision", "32-true"))
    if precision not in ("32", "32-true"):  # a bf16-trained net is another net; fp32 adds no key
        material["precision"] = precision
    return material


def unimodal_net(
    cfg: DictConfig,
    dm: FillDataModule,
    store: ModelStore,
    modality: str,
    rows: np.ndarray,
    fold: tuple[int, int] | None = None,
) -> nn.Module:
    """The unimodal net of ``modality`` trained on ``rows`` (the training split, or a fold
    of it), from the store when this seed has trained it already. Under a recipe that selects
    (``selection``), a fold net of the training split is not selected again on an inner set
    of its own fold: it trains for the epochs, and keeps the temperature, that the net of the
    whole training split selected (a nested selection on half the lifts would hold out one
    lift per class or none; the stacking's fold nets are the same learner on fewer rows)."""
    ucfg = unimodal_recipe(cfg.unimodal, modality, dm.config.kind(modality))
    material = _net_material(cfg, dm, modality, rows, fold)
    fixed = None
    if fold is not None and ucfg.get("selection") is not None:
        whole = store_key(versioned(_net_material(cfg, dm, modality, dm.train_rows, None)))
        if not store.path(whole).exists():
            unimodal_net(cfg, dm, store, modality, dm.train_rows)  # selects, and stores it
        chosen = store.selected(whole)
        if not chosen or "epochs" not in chosen:
            raise StrategyError(
                f"the stored {modality} net {whole} of seed {cfg.seed} says nothing of what its "
                f"training selected ({store.path(whole).with_suffix('.json')}); remove it from "
                f"{store.root} to train it again"
            )
        fixed = {"epochs": chosen["epochs"], "temperature": chosen.get("temperature")}
        material["as_selected_for"] = {"net": whole, **fixed}
    # the net's seed comes from what its weights depend on; the key adds the code's version
    seed = _seed_for(store_key(material))
    material = versioned(material)
    key = store_key(material)
    if cfg.get("reuse_only") and not store.path(key).exists():
        raise StrategyError(
            f"strategy {cfg.strategy.name}: no trained {modality} net for seed {cfg.seed} on "
            f"this data and split in {store.root} (reuse_only=true); train it first with "
            f"strategy=unimodal modalities=[{modality}] seed={cfg.seed}, or drop reuse_only"
        )
    L.seed_everything(seed, workers=True, verbose=False)
    net = unimodal_skeleton(ucfg, dm.config.kind(modality), dm.dims[modality], dm.num_classes)
    name = modality + (f"_fold{fold[0]}of{fold[1]}" if fold else "") + f"_{key[:8]}"

    def train(net: nn.Module) -> dict | None:
        base = net.net if isinstance(net, TemperatureScaled) else net
        if cfg.get("channels_last"):
            use_channels_last(base)
        if fixed is None:
            return _train_unimodal(cfg, ucfg, dm, store, modality, rows, net, seed, name)
        # a net trained as another was selected: its epochs, its temperature
        _fit_epochs(cfg, ucfg, dm, store, modality, rows, base, fixed["epochs"], name)
        if isinstance(net, TemperatureScaled) and fixed["temperature"] is not None:
            net.temperature.fill_(float(fixed["temperature"]))
        return None

    return store.get_or_train(key, material, net, train)


def unimodal_skeleton(ucfg: DictConfig, kind: str, dims, num_classes: int) -> nn.Module:
    """The recipe's untrained net of a sense of type ``kind`` and cache dims ``dims``; wrapped
    in a temperature when the recipe calibrates (``calibrate: true``), so that the
    temperature is stored with the weights."""
    net = instantiate(ucfg.net, **net_inputs(kind, dims), num_classes=num_classes)
    return TemperatureScaled(net) if ucfg.get("calibrate") else net


def _train_unimodal(
    cfg: DictConfig,
    ucfg: DictConfig,
    dm: FillDataModule,
    store: ModelStore,
    modality: str,
    rows: np.ndarray,
    net: nn.Module,
    seed: int,
    name: str,
) -> dict | None:
    """Train ``net`` on ``rows`` by the recipe ``ucfg``; return what was selected (None
    without ``selection``). With ``selection``, inner validation rows are carved from
    ``rows`` by the outer split's rule: one inner set (``folds: 1``,
    ``FillDataModule.inner_split``) or k folds of them (``folds: k``, each fold held out once,
    as cross-fit stacking deals them). On each, the net is fitted on the rest while
    Lightning's EarlyStopping and ModelCheckpoint watch the inner metric, and its best epoch
    is kept; with ``calibrate`` the temperature is fitted on the kept nets' logits of all
    inner rows. Learning curves go to TensorBoard under the run that trains the net
    (``<run>/nets/<name>[_cv<i>of<k>]/``)."""
    sel = ucfg.get("selection")
    calibrated = isinstance(net, TemperatureScaled)
    base = net.net if calibrated else net
    if sel is None:
        _fit_epochs(cfg, ucfg, dm, store, modality, rows, base, int(ucfg.epochs), name)
        return None
    k = int(sel.get("folds", 1))
    # the key a user sets: the sense's own recipe, or its type's
    where = f"unimodal.{recipe_key(cfg.unimodal, modality, dm.config.kind(modality))}.selection"
    try:
        splits = (
            [dm.inner_split(rows, float(sel.inner_fraction), seed)]
            if k == 1
            else _selection_folds(dm, rows, k, seed, f"{where}.folds")
        )
    except (DataConfigError, StrategyError) as e:
        raise StrategyError(f"{where}: {e}") from None
    refit = bool(sel.get("refit", False))  # k folds: always (check_selection)
    initial = {key: v.clone() for key, v in base.state_dict().items()} if refit else None
    best_epochs, epochs_run, curves, labels = [], [], [], []
    logger = _net_logger(store, name)  # one inner set: its curve; k folds: their summary
    for i, (fit_rows, inner) in enumerate(splits):
        if i:  # every fold starts from the same initial weights
            base.load_state_dict(initial)
            base.train()
        fold_logger = logger if k == 1 else _net_logger(store, f"{name}_cv{i}of{k}")
        best, run, inner_curve = _select_epoch(
            cfg, ucfg, sel, dm, store, modality, base, fit_rows, inner, fold_logger
        )
        best_epochs.append(best)
        epochs_run.append(run)
        curves.append(inner_curve.logits)
        labels.append(inner_curve.labels)
    labels = torch.cat(labels)
    # k folds: the mean of their best epoch counts (each fold net saw (k-1)/k of the rows)
    epochs = best_epochs[0] + 1 if k == 1 else int(np.rint(np.mean(best_epochs) + 1))
    # The temperature is fitted on the inner logits of nets trained as the kept net is: each
    # fold's at that many epochs (or its last, where it stopped sooner), not at its own best
    # epoch; a net trained longer is more confident, and the refit trains for the mean.
    logits = torch.cat([c[min(epochs, len(c)) - 1] for c in curves])
    before = calibration(logits.softmax(-1), labels)
    # k folds: one best epoch and epoch count per fold (TensorBoard: one step per fold)
    summary: dict = (
        {"best_epoch": best_epochs[0], "epochs_run": epochs_run[0]}
        if k == 1
        else {"folds": k, "best_epoch": best_epochs, "epochs_run": epochs_run}
    )
    if calibrated:
        t = fit_temperature(logits, labels)
        net.temperature.fill_(t)
        after = calibration((logits / t).softmax(-1), labels)
        summary.update(temperature=t, ece_before=before["ece"], ece_after=after["ece"])
    if refit:
        # A selected net saw only its fit rows: with lifts held out, fewer lifts is less of
        # what generalises. The same initial weights are trained again on all the training
        # rows for the selected number of epochs, on the same learning-rate schedule. The
        # temperature fitted on the inner rows is kept: the refit net has seen them, so
        # nothing is left to refit it on (it may be a little more confident than the nets
        # the temperature was fitted to; README "Model selection and calibration").
        base.load_state_dict(initial)
        base.train()  # validation left it in eval mode (dropout, batch norm)
        _fit_epochs(cfg, ucfg, dm, store, modality, rows, base, epochs, f"{name}_refit")
        summary["refit_epochs"] = epochs
    log.info("%s: %s", name, summary)
    if logger:
        for key, v in summary.items():
            for step, value in enumerate(v if isinstance(v, list) else [v]):
                logger.experiment.add_scalar(f"selection/{key}", value, step)
        logger.experiment.flush()
    # the kept net's epochs: the best checkpoint's, or the refit's as many
    return {**summary, "epochs": epochs}


def _selection_folds(
    dm: FillDataModule, rows: np.ndarray, k: int, seed: int, knob: str
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(fit rows, inner rows) of each of k folds of ``rows`` for model selection, dealt as
    cross-fit stacking deals them (``_folds``; ``knob``: the key that sets k). Under the
    recording split every class needs 2 recordings, as for one inner set: a fold net must
    have seen the class of the lift it is validated on."""
    if dm.split_method == "recording":
        _, first = np.unique(dm.recordings[rows], return_index=True)
        counts = np.bincount(dm.labels[rows][first], minlength=dm.num_classes)
        short = [dm.class_names[c] for c in np.unique(dm.labels[rows]) if counts[c] < 2]
        if short:
            raise DataConfigError(
                f"{k}-fold selection needs >= 2 training recordings of every class; "
                f"{', '.join(short)} has fewer: use more recordings, unimodal=paper (fixed "
                "epochs, no selection) or data.split.method=sample"
            )
    return [(np.setdiff1d(rows, h), h) for h in _folds(dm, rows, k, seed, knob)]


def _select_epoch(
    cfg: DictConfig,
    ucfg: DictConfig,
    sel: DictConfig,
    dm: FillDataModule,
    store: ModelStore,
    modality: str,
    base: nn.Module,
    fit_rows: np.ndarray,
    inner: np.ndarray,
    logger: TensorBoardLogger | bool,
) -> tuple[int, int, LearningCurve]:
    """Fit ``base`` on ``fit_rows`` for at most the recipe's epochs, stopped early on the
    inner rows' ``selection.monitor``, and leave it at its best epoch's weights; return
    (best epoch, epochs run, the LearningCurve: the inner rows' logits of each epoch). Its
    learning curve goes to ``logger``."""
    module = _unimodal_module(ucfg, base, modality)
    monitor, mode = f"inner/{sel.monitor}", "max" if sel.monitor == "accuracy" else "min"
    ckpt_dir = Path(tempfile.mkdtemp(prefix=".select.", dir=store.root))
    best = ModelCheckpoint(
        dirpath=ckpt_dir,
        filename="best",
        monitor=monitor,
        mode=mode,
        save_top_k=1,
        save_last=False,
        save_weights_only=True,
    )
    curve = LearningCurve("inner")
    callbacks = [
        curve,
        EarlyStopping(
            monitor=monitor,
            mode=mode,
            patience=int(sel.patience),
            min_delta=float(sel.get("min_delta", 0.0)),
        ),
        best,
    ]
    trainer = _unimodal_trainer(cfg, int(ucfg.epochs), logger, callbacks)
    try:
        trainer.fit(
            module,
            train_dataloaders=_train_loader(ucfg, dm, fit_rows, modality),
            val_dataloaders=dm.loader(inner, shuffle=False, batch_size=1024, modalities=[modality]),
        )
        kept = torch.load(best.best_model_path, weights_only=True, map_location="cpu")
        module.load_state_dict(kept["state_dict"])
    finally:
        shutil.rmtree(ckpt_dir, ignore_errors=True)
    return int(kept["epoch"]), trainer.current_epoch, curve


def _fit_epochs(
    cfg: DictConfig,
    ucfg: DictConfig,
    dm: FillDataModule,
    store: ModelStore,
    modality: str,
    rows: np.ndarray,
    base: nn.Module,
    epochs: int,
    name: str,
) -> None:
    """``epochs`` of the recipe's training of ``base`` on ``rows``, on its learning-rate
    schedule, with nothing held out: a recipe without selection (the paper's fixed epochs),
    the refit, and a stacking fold net trained as the whole split's net was selected. Its
    learning curve goes under ``name``."""
    _unimodal_trainer(cfg, int(epochs), _net_logger(store, name), []).fit(
        _unimodal_module(ucfg, base, modality),
        train_dataloaders=_train_loader(ucfg, dm, rows, modality),
    )


def _net_logger(store: ModelStore, version: str) -> TensorBoardLogger | bool:
    """Learning curves of a net the store trains, under the run that trains it."""
    if store.log_dir is None:
        return False
    return TensorBoardLogger(
        save_dir=str(store.log_dir), name="nets", version=version, default_hp_metric=False
    )


def _unimodal_module(ucfg: DictConfig, base: nn.Module, modality: str) -> UnimodalModule:
    return UnimodalModule(
        net=base,
        modality=modality,
        optimizer=instantiate(ucfg.optimizer),
        step_rows=int(ucfg.batch_size),
        lr_schedule=instantiate(ucfg.lr_schedule) if ucfg.get("lr_schedule") else None,
    )


def _unimodal_trainer(cfg: DictConfig, epochs: int, logger, callbacks: list) -> L.Trainer:
    # One device: the store trains under a file lock, which a DDP launch (the other ranks
    # re-run the script and would wait on that lock) cannot share; the unimodal nets are
    # small, and the ranks then find them in the store.
    return trainer_for(
        cfg,
        max_epochs=epochs,
        logger=logger,
        enable_checkpointing=any(isinstance(c, ModelCheckpoint) for c in callbacks),
        enable_model_summary=False,
        callbacks=callbacks,
        devices=1,
        num_nodes=1,
        strategy="auto",
    )


def _train_loader(ucfg: DictConfig, dm: FillDataModule, rows: np.ndarray, modality: str):
    return dm.loader(
        rows,
        shuffle=True,
        batch_size=int(ucfg.batch_size) * int(ucfg.batches_per_read),
        modalities=[modality],
    )


def _folds(
    dm: FillDataModule, rows: np.ndarray, k: int, seed: int, knob: str = "strategy.folds"
) -> list[np.ndarray]:
    """k folds of the training rows, stratified by class as the outer split is (each class's
    recordings, or samples, dealt round the folds in turn, so a fold net misses a class only
    when that class has fewer than k of them); whole recordings per fold when the split is by
    recording, so no fold net has seen a neighbouring frame of the rows it predicts. ``knob``:
    the key that sets k (cross-fit stacking's, or model selection's)."""
    rng = np.random.default_rng(seed)
    labels = dm.labels[rows]
    if dm.split_method == "recording":
        units = np.unique(dm.recordings[rows])
        if len(units) < k:
            raise StrategyError(
                f"{knob}={k} needs at least {k} training recordings, there are "
                f"{len(units)}; lower {knob}"
            )
        first = {r: i for i, r in reversed(list(enumerate(dm.recordings[rows])))}
        unit_labels = labels[[first[u] for u in units]]
    else:
        units, unit_labels = rows, labels
    fold_of = np.empty(len(units), int)
    start = 0  # where the next class starts dealing: the folds stay even in size
    for c in np.unique(unit_labels):
        members = rng.permutation(np.flatnonzero(unit_labels == c))
        fold_of[members] = (start + np.arange(len(members))) % k
        start = (start + len(members)) % k
    if dm.split_method == "recording":
        return [rows[np.isin(dm.recordings[rows], units[fold_of == f])] for f in range(k)]
    return [np.sort(units[fold_of == f]) for f in range(k)]


class FeatureSet(torch.utils.data.Dataset):
    def __init__(self, features: torch.Tensor, labels: torch.Tensor) -> None:
        self.features, self.labels = features, labels

    def __len__(self) -> int:
        return len(self.labels)

    def __getitems__(self, idx: list[int]) -> dict[str, torch.Tensor]:
        i = torch.as_tensor(idx)
        return {"features": self.features[i], "label": self.labels[i]}


class FoldMean(nn.Module):
    """The mean of k nets' class probabilities (as log-probabilities, so that a softmax
    gives the mean back): cross-fit mid fusion evaluated on the fold nets whose outputs it
    was trained on (``strategy.evaluate_with: fold_mean``)."""

    def __init__(self, nets: list[nn.Module]) -> None:
        super().__init__()
        self.nets = nn.ModuleList(nets)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        probs = torch.stack([net(x).softmax(-1) for net in self.nets]).mean(0)
        return probs.clamp_min(1e-12).log()


def stacking_features(
    cfg: DictConfig,
    dm: FillDataModule,
    store: ModelStore,
    modalities: list[str],
    nets: dict[str, nn.Module],
    stacking: str,
    folds: int,
) -> tuple[torch.Tensor, dict[str, list[nn.Module]]]:
    """Training inputs of the mid-fusion net: the unimodal outputs on the training rows,
    in-sample (the paper) or out-of-fold (cross_fit: each row predicted by nets that never
    saw it); and the fold nets of each sense (none in-sample)."""
    rows = dm.train_rows
    if stacking == "in_sample":
        return torch.cat([predict_probs(nets[m], m, dm, rows) for m in modalities], 1), {}
    k = folds
    feats = torch.zeros(len(rows), len(modalities) * dm.num_classes)
    position = {int(r): i for i, r in enumerate(rows)}
    fold_nets: dict[str, list[nn.Module]] = {m: [] for m in modalities}
    for f, held_out in enumerate(_folds(dm, rows, k, int(cfg.seed))):
        fit_rows = np.setdiff1d(rows, held_out)
        at = torch.as_tensor([position[int(r)] for r in held_out])
        for j, m in enumerate(modalities):
            net = unimodal_net(cfg, dm, store, m, fit_rows, fold=(f, k))
            fold_nets[m].append(net)
            feats[at, j * dm.num_classes : (j + 1) * dm.num_classes] = predict_probs(
                net, m, dm, held_out
            )
    return feats, fold_nets


def save_final(module: Classifier, run_dir: Path) -> Path:
    path = run_dir / "checkpoints" / "final.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(module.state_dict(), path)
    return path
