"""What the strategy kinds (``kinds``) share: the unimodal nets of a seed, trained here or
taken from the store, the stacking features of mid fusion and the checks of a config's
batching and model selection. Everything that varies is in the composed config."""

from __future__ import annotations

import logging
from pathlib import Path

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf, open_dict
from torch import nn

from fillsense.data import FillDataModule
from fillsense.ingest import DataConfigError, parse_data_config
from fillsense.nets import use_channels_last
from fillsense.strategies.calibration import TemperatureScaled, calibration, fit_temperature
from fillsense.strategies.modules import Classifier, UnimodalModule
from fillsense.strategies.search import MONITORS, CandidatesModule, InnerSelection
from fillsense.strategies.store import ModelStore, store_key, versioned

log = logging.getLogger(__name__)


class StrategyError(ValueError):
    """A strategy that cannot run with this config; says what to do."""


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
    listed = sel.get("capacity")
    if listed is not None and (
        not OmegaConf.is_list(listed)
        or not all(
            OmegaConf.is_dict(c)
            and set(c) <= {"net", "optimizer"}
            and all(c.get(k) is None or OmegaConf.is_dict(c.get(k)) for k in ("net", "optimizer"))
            and not {"_target_", "_partial_"} & set(c.get("optimizer") or {})
            for c in listed
        )
    ):
        raise StrategyError(
            f"{where}.selection.capacity must be a list of candidates, each with the net "
            "builder's keywords (net) and the optimizer settings it changes (optimizer, not "
            "its _target_), e.g. [{net: {hidden: []}, optimizer: {lr: 0.005}}, "
            f"{{net: {{hidden: [100]}}}}]; got {listed!r}"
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
    of its own fold: it is the net (capacity), trained for the epochs and with the
    temperature, that the whole training split's selection chose (a nested selection on half
    the lifts would hold out one lift per class or none; the stacking's fold nets are the same
    learner on fewer rows)."""
    kind = dm.config.kind(modality)
    ucfg = unimodal_recipe(cfg.unimodal, modality, kind)
    where = f"unimodal.{recipe_key(cfg.unimodal, modality, kind)}"
    fixed = None
    if fold is None or ucfg.get("selection") is None:
        material = _planned_material(cfg, dm, modality, rows, fold, warn=True)
    else:
        material = _net_material(cfg, dm, modality, rows, fold)
        whole = store_key(
            _keyed(_planned_material(cfg, dm, modality, dm.train_rows, None, warn=False), dm)
        )
        if not store.path(whole).exists():
            unimodal_net(cfg, dm, store, modality, dm.train_rows)  # selects, and stores it
        chosen = store.selected(whole)
        if not chosen or "epochs" not in chosen or "net" not in chosen:
            raise StrategyError(
                f"the stored {modality} net {whole} of seed {cfg.seed} says nothing of what its "
                f"training selected ({store.path(whole).with_suffix('.json')}); remove it from "
                f"{store.root} to train it again"
            )
        fixed = {
            "epochs": chosen["epochs"],
            "temperature": chosen.get("temperature"),
            "architecture": chosen["net"],  # the capacity the selection chose
            "optimizer": chosen.get("optimizer") or {},  # and its optimizer settings
            "fallback": chosen.get("fallback"),
        }
        material["as_selected_for"] = {"net": whole, **fixed}
    # the net's seed comes from what its weights depend on; the key adds the code's version
    seed = _seed_for(store_key(material))
    material = _keyed(material, dm)
    key = store_key(material)
    if cfg.get("reuse_only") and not store.path(key).exists():
        raise StrategyError(
            f"strategy {cfg.strategy.name}: no trained {modality} net for seed {cfg.seed} on "
            f"this data and split in {store.root} (reuse_only=true); train it first with "
            f"strategy=unimodal modalities=[{modality}] seed={cfg.seed}, or drop reuse_only"
        )
    name = modality + (f"_fold{fold[0]}of{fold[1]}" if fold else "") + f"_{key[:8]}"

    def build(selected: dict | None) -> nn.Module:
        # a stored net's own selection, else (a stacking fold net) the whole split's
        net_cfg = (selected or {}).get("net") or (fixed or {}).get("architecture")
        return unimodal_skeleton(ucfg, kind, dm.dims[modality], dm.num_classes, net_cfg)

    def new_net(net_cfg: dict | None) -> nn.Module:
        L.seed_everything(seed, workers=True, verbose=False)
        net = build({"net": net_cfg})
        if cfg.get("channels_last"):
            use_channels_last(_base(net))
        return net

    def train() -> tuple[nn.Module, dict | None]:
        if fixed is None:
            training = UnimodalTraining(cfg, ucfg, dm, store, modality, where, name, seed)
            return training.train(rows, new_net, material.get("selection_plan"))
        # a net trained as another was selected: its net, epochs and temperature
        net = new_net(fixed["architecture"])
        recipe = (
            _fallback_recipe(cfg, modality, kind)
            if fixed.get("fallback")
            else with_optimizer(ucfg, fixed["optimizer"])
        )
        base = _base(net)
        _fit_epochs(cfg, recipe, dm, store, modality, rows, base, fixed["epochs"], name)
        if isinstance(net, TemperatureScaled) and fixed["temperature"] is not None:
            net.temperature.fill_(float(fixed["temperature"]))
        return net, None

    net = store.get_or_train(key, material, build, train)
    if fold is None:
        store.nets[modality] = _net_config(ucfg, (store.selected(key) or {}).get("net"))
    return net


def _keyed(material: dict, dm: FillDataModule) -> dict:
    """A net's store key material with what decides whether a stored net can be reused but
    not its seed: the code's version, and the digest of its sense's normalisation (a net is
    never reused on inputs normalised otherwise)."""
    sense = material["modality"]
    return versioned({**material, "normalisation": dm.normalisation_digest(sense)})


def _planned_material(
    cfg: DictConfig,
    dm: FillDataModule,
    modality: str,
    rows: np.ndarray,
    fold: tuple[int, int] | None,
    warn: bool,
) -> dict:
    """The store key material of a net that its recipe trains itself (not as another was
    selected), with the selection's plan where the data decided otherwise than the recipe
    (fewer folds, or the fallback: ``selection_plan``)."""
    material = _net_material(cfg, dm, modality, rows, fold)
    kind = dm.config.kind(modality)
    ucfg = unimodal_recipe(cfg.unimodal, modality, kind)
    if ucfg.get("selection") is None:
        return material
    where = f"unimodal.{recipe_key(cfg.unimodal, modality, kind)}.selection"
    plan = selection_plan(dm, ucfg, rows, where, warn=warn)
    if plan != {"folds": int(ucfg.selection.get("folds", 1))}:
        material["selection_plan"] = plan
    return material


def _net_config(ucfg: DictConfig, chosen: dict | None) -> dict:
    """The net a recipe builds (``ucfg.net``), or the one its selection chose."""
    return dict(chosen) if chosen else OmegaConf.to_container(ucfg.net, resolve=True)


def capacities(ucfg: DictConfig) -> list[dict]:
    """The candidates a recipe's selection chooses among, each ``{"net": the builder config,
    "optimizer": the optimizer settings it changes}``: every entry of ``selection.capacity``
    (``net``: builder keywords laid over ``ucfg.net``; ``optimizer``: e.g. its own ``lr``)
    or, where there is none, ``ucfg.net`` alone."""
    base = OmegaConf.to_container(ucfg.net, resolve=True)
    sel = ucfg.get("selection")
    listed = sel.get("capacity") if sel is not None else None
    if not listed:
        return [{"net": base, "optimizer": {}}]
    out = []
    for entry in OmegaConf.to_container(OmegaConf.create(list(listed)), resolve=True):
        out.append(
            {"net": {**base, **entry.get("net", {})}, "optimizer": entry.get("optimizer", {})}
        )
    return out


def with_optimizer(ucfg: DictConfig, settings: dict | None) -> DictConfig:
    """``ucfg`` with its optimizer's ``settings`` (a chosen candidate's) laid over it."""
    if not settings:
        return ucfg
    recipe = ucfg.copy()
    with open_dict(recipe):
        recipe.optimizer = OmegaConf.merge(recipe.optimizer, settings)
    return recipe


def selection_plan(
    dm: FillDataModule, ucfg: DictConfig, rows: np.ndarray, where: str, warn: bool = True
) -> dict:
    """How a recipe's selection can run on ``rows``: ``{"folds": k}``, k the recipe's folds
    or, where a class has fewer training units (recordings under the recording split, else
    samples) than that, as many as every class can give one of to each fold; or
    ``{"fallback": "paper"}`` where a class has a single one (nothing to hold out): the paper
    recipe's fixed epochs, temperature 1. Each fallback is a warning naming what it does."""
    k = int(ucfg.selection.get("folds", 1))
    units = dm.recordings[rows] if dm.split_method == "recording" else np.asarray(rows)
    _, first = np.unique(units, return_index=True)
    labels = dm.labels[rows][first]
    counts = np.bincount(labels, minlength=dm.num_classes)
    present = np.unique(labels)
    fewest = int(counts[present].min()) if len(present) else 0
    short = ", ".join(dm.class_names[c] for c in present if counts[c] == fewest)
    unit = "training recording" if dm.split_method == "recording" else "training sample"
    if fewest >= max(k, 2):
        return {"folds": k}
    if fewest >= 2 and k > 1:
        if warn:
            log.warning(
                "%s: %s has %d %ss, fewer than folds=%d: selecting on %d folds",
                where,
                short,
                fewest,
                unit,
                k,
                fewest,
            )
        return {"folds": fewest}
    if warn:
        log.warning(
            "%s: %s has %d %s, none to hold out for selection: training by the paper recipe's "
            "fixed epochs (unimodal.fallback), temperature 1; record more lifts per class to "
            "select",
            where,
            short,
            fewest,
            unit,
        )
    return {"fallback": "paper"}


def _fallback_recipe(cfg: DictConfig, modality: str, kind: str) -> DictConfig:
    """The paper recipe's entry for ``modality`` (``unimodal.fallback``, composed from
    conf/unimodal/paper.yaml): what a sense trains by where selection has nothing to hold
    out."""
    fallback = cfg.unimodal.get("fallback")
    if fallback is None:
        raise StrategyError(
            f"unimodal.{recipe_key(cfg.unimodal, modality, kind)}.selection has too few "
            "training recordings to select on, and the recipe has no unimodal.fallback (the "
            "paper recipe, conf/unimodal/selected.yaml's defaults): add it, or use "
            "unimodal=paper"
        )
    return unimodal_recipe(fallback, modality, kind)


def with_selected_nets(cfg: DictConfig, nets: dict[str, dict] | None) -> DictConfig:
    """``cfg`` with each sense of ``nets`` (a run's ``unimodal_nets``: the builder config of
    the net its selection chose) given a recipe entry of its own whose ``net`` is that one:
    the skeleton of a run then is the net the run trained."""
    if not nets:
        return cfg
    cfg = cfg.copy()
    kinds = sense_kinds(cfg)
    with open_dict(cfg):
        for sense, net in nets.items():
            entry = unimodal_recipe(cfg.unimodal, sense, kinds[sense]).copy()
            entry.net = OmegaConf.create(net)
            cfg.unimodal[sense] = entry
    return cfg


def unimodal_skeleton(
    ucfg: DictConfig, kind: str, dims, num_classes: int, net: dict | None = None
) -> nn.Module:
    """The recipe's untrained net of a sense of type ``kind`` and cache dims ``dims`` (``net``:
    the builder config its selection chose, else the recipe's ``net``); wrapped in a
    temperature when the recipe calibrates (``calibrate: true``), so that the temperature is
    stored with the weights."""
    built = instantiate(
        net if net is not None else ucfg.net, **net_inputs(kind, dims), num_classes=num_classes
    )
    return TemperatureScaled(built) if ucfg.get("calibrate") else built


class UnimodalTraining:
    """The training of one sense's net by its recipe ``ucfg`` (``where``: its config key,
    ``name``: its learning curves' name). Without ``selection``, the recipe's fixed epochs.
    With it, inner validation rows are carved from the rows by the outer split's rule: one
    inner set (``folds: 1``, ``FillDataModule.inner_split``) or k folds of them (each fold held
    out once, as cross-fit stacking deals them). The capacities (``selection.capacity``) are
    fitted side by side on each fold's rest, each stopped early on its own inner metric and
    kept at its best epoch (``search.InnerSelection``); the capacity with the best mean inner
    metric is kept, with its folds' mean best epoch count; with ``calibrate`` the temperature
    is fitted on its inner logits at that epoch count. Learning curves go to TensorBoard under
    the run that trains the net (``<run>/nets/<name>[_c<capacity>][_cv<i>of<k>]/``)."""

    def __init__(
        self,
        cfg: DictConfig,
        ucfg: DictConfig,
        dm: FillDataModule,
        store: ModelStore,
        modality: str,
        where: str,
        name: str,
        seed: int,
    ) -> None:
        self.cfg, self.ucfg, self.dm, self.store = cfg, ucfg, dm, store
        self.modality, self.where, self.name, self.seed = modality, where, name, seed

    def fit_epochs(self, recipe: DictConfig, rows, base: nn.Module, epochs: int, name: str):
        _fit_epochs(self.cfg, recipe, self.dm, self.store, self.modality, rows, base, epochs, name)

    def train(self, rows: np.ndarray, new_net, plan: dict | None) -> tuple[nn.Module, dict | None]:
        """The trained net (``new_net(net_config)`` builds a seeded untrained one) and what
        its training selected (None without ``selection``)."""
        ucfg, sel = self.ucfg, self.ucfg.get("selection")
        if sel is None:
            net = new_net(None)
            self.fit_epochs(ucfg, rows, _base(net), int(ucfg.epochs), self.name)
            return net, None
        plan = plan or {"folds": int(sel.get("folds", 1))}
        if "fallback" in plan:
            recipe = _fallback_recipe(self.cfg, self.modality, self.dm.config.kind(self.modality))
            chosen = OmegaConf.to_container(recipe.net, resolve=True)
            net = new_net(chosen)  # the temperature stays 1
            self.fit_epochs(recipe, rows, _base(net), int(recipe.epochs), self.name)
            summary = {"fallback": "paper", "epochs": int(recipe.epochs), "temperature": 1.0}
            return net, {**summary, "net": chosen}
        k = int(plan["folds"])
        try:
            splits = (
                [self.dm.inner_split(rows, float(sel.inner_fraction), self.seed)]
                if k == 1
                else _selection_folds(self.dm, rows, k, self.seed, f"{self.where}.folds")
            )
        except (DataConfigError, StrategyError) as e:
            raise StrategyError(f"{self.where}: {e}") from None
        candidates = capacities(ucfg)
        folds = [
            self._fit_fold(new_net, candidates, f, fit_rows, inner, k)
            for f, (fit_rows, inner) in enumerate(splits)
        ]
        # each capacity's mean best inner metric over the folds
        scores = [
            float(np.mean([fold[0][c].best_value for fold in folds]))
            for c in range(len(candidates))
        ]
        best = _best_capacity(scores, str(sel.monitor))
        kept = [fold[0][best] for fold in folds]
        return self._keep(rows, new_net, candidates, kept, folds[-1][1][best], scores, best)

    def _fit_fold(self, new_net, candidates: list[dict], f: int, fit_rows, inner, k: int):
        """Every capacity fitted on fold ``f``'s fit rows side by side, each stopped early on
        the inner rows and left at its best epoch (``search``): their CandidateFits and
        nets."""
        sel, n = self.ucfg.selection, len(candidates)
        nets = [_base(new_net(c["net"])) for c in candidates]  # the same initial weights each fold

        def logger(c: int):
            tag = self.name if n == 1 else f"{self.name}_c{c}"
            return _net_logger(self.store, tag if k == 1 else f"{tag}_cv{f}of{k}")

        selection = InnerSelection(
            n,
            str(sel.monitor),
            int(sel.patience),
            float(sel.get("min_delta", 0.0)),
            [logger(c) for c in range(n)],
        )
        module = CandidatesModule(
            nets=nets,
            modality=self.modality,
            optimizer=instantiate(self.ucfg.optimizer),
            group_settings=[c["optimizer"] for c in candidates],
            step_rows=int(self.ucfg.batch_size),
            lr_schedule=_lr_schedule(self.ucfg),
        )
        trainer = _unimodal_trainer(self.cfg, int(self.ucfg.epochs), False, [selection])
        trainer.fit(
            module,
            train_dataloaders=_train_loader(self.ucfg, self.dm, fit_rows, self.modality),
            val_dataloaders=self.dm.loader(
                inner, shuffle=False, batch_size=1024, modalities=[self.modality]
            ),
        )
        return selection.fits, nets

    def _keep(self, rows, new_net, candidates, kept, fold_net, scores, best: int):
        """The chosen capacity's net: its temperature from its folds' inner logits, and
        (``refit``) trained again from its initial weights on all ``rows``; without refit
        (one inner set) the fold's net at its best epoch."""
        sel, k = self.ucfg.selection, len(kept)
        best_epochs = [fit.best_epoch for fit in kept]
        epochs_run = [fit.epochs_run for fit in kept]
        labels = torch.cat([fit.labels for fit in kept])
        # k folds: the mean of their best epoch counts (each fold net saw (k-1)/k of the rows)
        epochs = best_epochs[0] + 1 if k == 1 else int(np.rint(np.mean(best_epochs) + 1))
        # The temperature is fitted on the inner logits of nets trained as the kept net is:
        # each fold's at that many epochs (or its last, where it stopped sooner), not at its own
        # best epoch; a net trained longer is more confident, and the refit trains for the mean.
        logits = torch.cat([fit.logits[min(epochs, len(fit.logits)) - 1] for fit in kept])
        before = calibration(logits.softmax(-1), labels)
        summary: dict = (
            {"best_epoch": best_epochs[0], "epochs_run": epochs_run[0]}
            if k == 1
            else {"folds": k, "best_epoch": best_epochs, "epochs_run": epochs_run}
        )
        if len(candidates) > 1:
            summary.update(capacity=best, capacity_scores=scores)
        chosen = candidates[best]
        net = new_net(chosen["net"])
        base = _base(net)
        if isinstance(net, TemperatureScaled):
            t = fit_temperature(logits, labels)
            net.temperature.fill_(t)
            after = calibration((logits / t).softmax(-1), labels)
            summary.update(temperature=t, ece_before=before["ece"], ece_after=after["ece"])
        if bool(sel.get("refit", False)):  # k folds: always (check_selection)
            # A selected net saw only its fit rows: with lifts held out, fewer lifts is less of
            # what generalises. The same initial weights are trained again on all the training
            # rows for the selected number of epochs, on the same learning-rate schedule. The
            # temperature fitted on the inner rows is kept: the refit net has seen them, so
            # nothing is left to refit it on (it may be a little more confident than the nets
            # the temperature was fitted to; README "Model selection and calibration").
            recipe = with_optimizer(self.ucfg, chosen["optimizer"])
            self.fit_epochs(recipe, rows, base, epochs, f"{self.name}_refit")
            summary["refit_epochs"] = epochs
        else:
            base.load_state_dict(fold_net.state_dict())
        log.info("%s: %s (candidate %s)", self.name, summary, chosen)
        logger = _net_logger(self.store, self.name)
        if logger:
            for key, v in summary.items():
                for step, value in enumerate(v if isinstance(v, list) else [v]):
                    logger.experiment.add_scalar(f"selection/{key}", value, step)
            logger.experiment.flush()
        # the kept net's epochs: the best checkpoint's, or the refit's as many
        kept = {"epochs": epochs, "net": chosen["net"]}
        if chosen["optimizer"]:
            kept["optimizer"] = chosen["optimizer"]
        return net, {**summary, **kept}


def _base(net: nn.Module) -> nn.Module:
    return net.net if isinstance(net, TemperatureScaled) else net


def _best_capacity(scores: list[float], monitor: str) -> int:
    """The capacity with the best mean inner metric (the first, the smallest listed, of
    equals)."""
    return int(np.argmax(scores) if monitor == "accuracy" else np.argmin(scores))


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
        lr_schedule=_lr_schedule(ucfg),
    )


def _lr_schedule(ucfg: DictConfig):
    return instantiate(ucfg.lr_schedule) if ucfg.get("lr_schedule") else None


def _unimodal_trainer(cfg: DictConfig, epochs: int, logger, callbacks: list) -> L.Trainer:
    # One device: the store trains under a file lock, which a DDP launch (the other ranks
    # re-run the script and would wait on that lock) cannot share; the unimodal nets are
    # small, and the ranks then find them in the store.
    return trainer_for(
        cfg,
        max_epochs=epochs,
        logger=logger,
        enable_checkpointing=False,  # the inner fits keep their best weights in memory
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
