"""The unimodal nets of a seed: trained by their recipe (conf/unimodal/) or taken from the
store. ``UnimodalTraining`` is one sense's training (its config, recipe, data, store);
``TrainedNets`` the nets a strategy asks for, the whole training split's and the stacking's
fold nets."""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf, open_dict
from torch import nn

from fillsense.data import FillDataModule
from fillsense.formats.inert_keys import NET_KEY_IGNORES
from fillsense.ingest import DataConfigError
from fillsense.nets import use_channels_last
from fillsense.strategies.calibration import TemperatureScaled, calibration, fit_temperature
from fillsense.strategies.errors import StrategyError
from fillsense.strategies.inference import UnimodalInference
from fillsense.strategies.metrics import ValidationCurve
from fillsense.strategies.modules import Classifier
from fillsense.strategies.recipes import (
    capacities,
    fallback_recipe,
    net_config,
    recipe_key,
    unimodal_recipe,
    unimodal_skeleton,
    with_optimizer,
)
from fillsense.strategies.search import CandidatesModule, InnerSelection, fold_loaders
from fillsense.strategies.store import ModelStore, store_key, versioned

log = logging.getLogger(__name__)

# The split's own fields (``dm.split_info()``) in a net's material: which rows it trains on
# follows from them and the cache. ``fold_seed`` only where split_info holds it (k-fold
# outer splits): a holdout's material, so its nets' seeds and store keys, stay as they were
SPLIT_FIELDS = ("method", "seed", "val_fraction", "group", "folds", "fold")
FOLD_FIELDS = ("fold_seed",)


def seeded(seed: int, channels_last: bool, make: Callable[[], nn.Module]) -> nn.Module:
    """``make()`` with every RNG seeded first, its convolutions channels-last where the run
    asks (``channels_last``): how every net a run trains is started."""
    L.seed_everything(seed, workers=True, verbose=False)
    net = make()
    if channels_last:
        use_channels_last(base_net(net))
    return net


def base_net(net: nn.Module) -> nn.Module:
    """The net under its temperature (the one that trains)."""
    return net.net if isinstance(net, TemperatureScaled) else net


def _seed_for(key: str) -> int:
    return int(key[:8], 16) % (2**31)


# What a net's material holds of its data rather than of its settings: the cache's key and
# the rows' digest (and a fold net's as_selected_for, the whole split's net's store key).
DATA_MATERIAL = ("cache", "rows")


def split_material(info: dict) -> dict:
    """The split's fields in a net's material (and so in its seed, ``seed_material``):
    ``SPLIT_FIELDS``, and ``FOLD_FIELDS`` where ``info`` (``dm.split_info()``) holds them."""
    return {k: info[k] for k in (*SPLIT_FIELDS, *FOLD_FIELDS) if k in SPLIT_FIELDS or k in info}


def seed_material(material: dict) -> dict:
    """The part of a net's store material (``UnimodalTraining.material``) that seeds it: the
    run seed, the sense, the split's fields, the fold, the recipe's net config, precision,
    the selection's plan and, for a fold net trained as the whole split's net was selected,
    the settings it trains by (epochs, architecture, optimizer, fallback). Never what holds
    the data: the cache key (a hash of the files' bytes and the ingest rules), the rows or
    the whole net's store key (which holds both). The store key keeps them, so a net is never
    reused on other data; but the same recordings ingested otherwise (another content hash,
    another topic in the bags, the causal rules, other row counts) start every net from the
    same weights and draw the same inner folds, and two caches compare run for run. The
    selected temperature is left out too: a float fitted on the data, it scales the logits
    after training and changes no weight; and the refit's length (``selection.refit_length``),
    which changes none of the selection's nets."""
    seed = {k: v for k, v in material.items() if k not in DATA_MATERIAL}
    if (seed.get("net") or {}).get("selection"):
        # how long the refit trains changes neither the initial weights nor the folds: the
        # refit lengths compare on the same selection
        selection = {k: v for k, v in seed["net"]["selection"].items() if k != "refit_length"}
        seed["net"] = {**seed["net"], "selection": selection}
    if "as_selected_for" in seed:
        drop = ("net", "temperature")
        seed["as_selected_for"] = {
            k: v for k, v in seed["as_selected_for"].items() if k not in drop
        }
    return seed


def predict_probs(net: nn.Module, sense: str, dm: FillDataModule, rows: np.ndarray) -> torch.Tensor:
    """The class probabilities of ``net`` on cache ``rows``."""
    net.eval()
    out = []
    home = next(net.parameters()).device
    try:
        with torch.no_grad():
            for batch in dm.loader(rows, shuffle=False, batch_size=256, modalities=[sense]):
                x = batch[sense]  # on the training device under data.device_cache
                out.append(net.to(x.device)(x).cpu())
    finally:
        net.to(home)  # the store keeps the weights where they were (host ones load anywhere)
    logits = torch.cat(out) if out else torch.zeros(0, dm.num_classes)
    return logits.softmax(-1)


def selection_plan(
    dm: FillDataModule, ucfg: DictConfig, rows: np.ndarray, where: str, warn: bool = True
) -> dict:
    """How a recipe's selection can run on ``rows``: ``{"folds": k}``, k the recipe's folds
    or, where a class has fewer training units (what the split holds out whole: recordings,
    samples) than that, as many as every class can give one of to each fold; or
    ``{"fallback": "paper"}`` where a class has a single one (nothing to hold out): the paper
    recipe's fixed epochs, temperature 1. Each fallback is a warning naming what it does."""
    k = int(ucfg.selection.get("folds", 1))
    counts = dm.splitter.unit_counts(rows)
    present = np.unique(dm.labels[rows])
    fewest = int(counts[present].min()) if len(present) else 0
    short = ", ".join(dm.class_names[c] for c in present if counts[c] == fewest)
    unit = f"training {dm.splitter.unit}"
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


class UnimodalTraining:
    """The training of one sense's net by its recipe (``unimodal.<sense>`` or its type's
    entry). ``net(rows)`` is the net trained on ``rows`` (the training split, or a stacking
    fold of it), from the store where this seed has trained it already.

    Without ``selection``, the recipe's fixed epochs. With it, inner validation rows are
    carved from the rows by the split's rule (``dm.splitter``): one inner set (``folds: 1``)
    or k folds (each held out once). The capacities (``selection.capacity``) are fitted side
    by side on each fold's rest, each stopped early on its own inner metric and kept at its
    best epoch (``search.InnerSelection``); the capacity with the best mean inner metric is
    kept, with its folds' mean best epoch count; with ``calibrate`` the temperature is fitted
    on its inner logits at that epoch count. Learning curves go to TensorBoard in the store,
    written by the run that trains the net (``<store>/logs/<name>[_c<capacity>][_cv<i>of<k>]/``,
    ``<name>_refit/``): a fit for fixed epochs logs its accuracy on the run's validation split
    every epoch, a selection's fits their inner validation's."""

    def __init__(self, cfg: DictConfig, dm: FillDataModule, store: ModelStore, sense: str) -> None:
        self.cfg, self.dm, self.store, self.sense = cfg, dm, store, sense
        self.sense_type = dm.config.sense_type(sense)
        self.ucfg = unimodal_recipe(cfg.unimodal, sense, self.sense_type)
        self.where = f"unimodal.{recipe_key(cfg.unimodal, sense, self.sense_type)}"
        self.whole_key: str | None = None  # the store key of the whole training split's net

    # -- the store key
    def material(self, rows: np.ndarray, fold: tuple[int, int] | None) -> dict:
        """What the weights of the net on ``rows`` depend on (its store key's material,
        before what decides only whether a stored net can be reused: ``_keyed``)."""
        dm = self.dm
        material = {
            "cache": dm.meta["key"],
            "split": split_material(dm.split_info()),
            "seed": int(self.cfg.seed),
            "modality": self.sense,
            "fold": fold,
            "rows": store_key({"rows": rows.tolist()}),
            # how many batches a read holds changes no weight (the same steps): not in the key
            "net": {
                k: v
                for k, v in OmegaConf.to_container(self.ucfg, resolve=True).items()
                if k not in NET_KEY_IGNORES
            },
        }
        selection = material["net"].get("selection") or {}
        if selection.get("refit_length") == "epochs":  # as every net before the key
            selection.pop("refit_length")
        precision = str(self.cfg.trainer.get("precision", "32-true"))
        if precision not in ("32", "32-true"):  # a bf16-trained net is another net
            material["precision"] = precision
        return material

    def planned_material(self, rows: np.ndarray, fold: tuple[int, int] | None, warn: bool) -> dict:
        """The material of a net that its recipe trains itself (not as another was
        selected), with the selection's plan where the data decided otherwise than the
        recipe (fewer folds, or the fallback: ``selection_plan``)."""
        material = self.material(rows, fold)
        if self.ucfg.get("selection") is None:
            return material
        plan = selection_plan(self.dm, self.ucfg, rows, f"{self.where}.selection", warn=warn)
        if plan != {"folds": int(self.ucfg.selection.get("folds", 1))}:
            material["selection_plan"] = plan
        return material

    def _keyed(self, material: dict) -> dict:
        """``material`` with what decides whether a stored net can be reused but not its
        seed: the code's version, and the digest of the sense's normalisation (a net is never
        reused on inputs normalised otherwise)."""
        return versioned({**material, "normalisation": self.dm.normalisation_digest(self.sense)})

    # -- the net
    def net(self, rows: np.ndarray, fold: tuple[int, int] | None = None) -> nn.Module:
        """The net trained on ``rows``. Under a recipe that selects, a fold net of the
        training split is not selected again on an inner set of its own fold: it is the net
        (capacity), trained for the epochs and with the temperature, that the whole training
        split's selection chose (a nested selection on half the lifts would hold out one lift
        per class or none; the stacking's fold nets are the same learner on fewer rows)."""
        cfg, dm, store, sense = self.cfg, self.dm, self.store, self.sense
        fixed = None
        if fold is None or self.ucfg.get("selection") is None:
            material = self.planned_material(rows, fold, warn=True)
        else:
            material = self.material(rows, fold)
            whole = store_key(self._keyed(self.planned_material(dm.train_rows, None, False)))
            if not store.path(whole).exists():
                self.net(dm.train_rows)  # selects, and stores it
            chosen = store.selected(whole)
            if not chosen or "epochs" not in chosen or "net" not in chosen:
                raise StrategyError(
                    f"the stored {sense} net {whole} of seed {cfg.seed} says nothing of what "
                    f"its training selected ({store.path(whole).with_suffix('.json')}); remove "
                    f"it from {store.root} to train it again"
                )
            fixed = {
                "epochs": chosen["epochs"],
                "temperature": chosen.get("temperature"),
                "architecture": chosen["net"],  # the capacity the selection chose
                "optimizer": chosen.get("optimizer") or {},  # and its optimizer settings
                "fallback": chosen.get("fallback"),
            }
            material["as_selected_for"] = {"net": whole, **fixed}
        # the net's seed comes from its settings, not its data (seed_material); the key holds
        # both, and adds the code's version and the normalisation
        seed = _seed_for(store_key(seed_material(material)))
        material = self._keyed(material)
        key = store_key(material)
        if cfg.get("reuse_only") and not store.path(key).exists():
            raise StrategyError(
                f"strategy {cfg.strategy.name}: no trained {sense} net for seed {cfg.seed} on "
                f"this data and split in {store.root} (reuse_only=true); train it first with "
                f"strategy=unimodal modalities=[{sense}] seed={cfg.seed}, or drop reuse_only"
            )
        name = sense + (f"_fold{fold[0]}of{fold[1]}" if fold else "") + f"_{key[:8]}"

        def build(selected: dict | None) -> nn.Module:
            # a stored net's own selection, else (a stacking fold net) the whole split's
            net_cfg = (selected or {}).get("net") or (fixed or {}).get("architecture")
            return self.skeleton(net_cfg)

        def new_net(net_cfg: dict | None) -> nn.Module:
            return seeded(seed, bool(cfg.get("channels_last")), lambda: self.skeleton(net_cfg))

        def train() -> tuple[nn.Module, dict | None, dict | None]:
            self._forget_curves(name)  # of a training of this net that was killed
            if fixed is None:
                plan = material.get("selection_plan")
                return self._train(rows, new_net, name, seed, plan, curve=fold is None)
            # a net trained as another was selected: its net, epochs and temperature
            net = new_net(fixed["architecture"])
            recipe = (
                fallback_recipe(cfg, sense, self.sense_type)
                if fixed.get("fallback")
                else with_optimizer(self.ucfg, fixed["optimizer"])
            )
            self._fit_epochs(recipe, rows, base_net(net), fixed["epochs"], name, curve=False)
            if isinstance(net, TemperatureScaled) and fixed["temperature"] is not None:
                net.temperature.fill_(float(fixed["temperature"]))
            return net, None, None

        net = store.get_or_train(key, material, build, train)
        if fold is None:
            self.whole_key = key
            store.nets[sense] = net_config(self.ucfg, (store.selected(key) or {}).get("net"))
        return net

    def out_of_fold(self) -> tuple[np.ndarray, torch.Tensor] | None:
        """The whole training split's net's selection, out of fold: every training row and
        its class probabilities from the fold that held it out (the chosen capacity at the
        kept epoch count, with the kept temperature); None where the net was not selected on
        k > 1 folds (fixed epochs, one inner set, the fallback)."""
        if self.whole_key is None:
            self.net(self.dm.train_rows)
        found = self.store.out_of_fold(self.whole_key)
        if found is None:
            return None
        rows = found["rows"].numpy()
        if not np.array_equal(np.sort(rows), np.sort(self.dm.train_rows)):
            raise StrategyError(
                f"the stored {self.sense} net {self.whole_key}'s out-of-fold rows are not this "
                f"run's training rows ({self.store.out_of_fold_path(self.whole_key)}); remove "
                f"it from {self.store.root} to train it again"
            )
        return rows, found["probs"]

    def skeleton(self, net_cfg: dict | None = None) -> nn.Module:
        return unimodal_skeleton(
            self.ucfg, self.sense_type, self.dm.dims[self.sense], self.dm.num_classes, net_cfg
        )

    # -- training
    def _train(self, rows, new_net, name: str, seed: int, plan: dict | None, curve: bool = True):
        """The trained net (``new_net(net_config)`` builds a seeded untrained one) and what
        its training selected (None without ``selection``); ``curve``: a fit for fixed epochs
        logs its validation curve (``_fit_epochs``)."""
        ucfg, sel = self.ucfg, self.ucfg.get("selection")
        if sel is None:
            net = new_net(None)
            self._fit_epochs(ucfg, rows, base_net(net), int(ucfg.epochs), name, curve)
            return net, None, None
        plan = plan or {"folds": int(sel.get("folds", 1))}
        if "fallback" in plan:
            recipe = fallback_recipe(self.cfg, self.sense, self.sense_type)
            chosen = OmegaConf.to_container(recipe.net, resolve=True)
            net = new_net(chosen)  # the temperature stays 1
            self._fit_epochs(recipe, rows, base_net(net), int(recipe.epochs), name, curve)
            summary = {"fallback": "paper", "epochs": int(recipe.epochs), "temperature": 1.0}
            return net, {**summary, "net": chosen}, None
        k = int(plan["folds"])
        splitter = self.dm.splitter
        try:
            if k == 1:
                splits = [splitter.holdout(rows, float(sel.inner_fraction), seed, "inner split")]
            else:
                held = splitter.folds(rows, k, seed, f"{self.where}.selection.folds")
                splits = [(np.setdiff1d(rows, h), h) for h in held]
        except DataConfigError as e:
            raise StrategyError(f"{self.where}.selection: {e}") from None
        candidates = capacities(ucfg)
        numbered = list(enumerate(splits))
        # folds_at_once: every fold in one fit (the same steps, the framework's cost per epoch
        # and per step paid once for all: an eighth of an MLP selection's time), else one fit
        # per fold (a CNN's step is arithmetic, and one fold's activations are held at a time)
        groups = [numbered] if ucfg.get("folds_at_once") else [[f] for f in numbered]
        folds = [
            fit for group in groups for fit in self._fit_folds(new_net, candidates, name, group, k)
        ]
        # each capacity's mean best inner metric over the folds
        scores = [
            float(np.mean([fold[0][c].best_value for fold in folds]))
            for c in range(len(candidates))
        ]
        best = _best_capacity(scores, str(sel.monitor))
        kept = [fold[0][best] for fold in folds]
        inner_rows = [inner for _, inner in splits]
        return self._keep(
            rows, new_net, name, candidates, kept, inner_rows, folds[-1][1][best], scores, best
        )

    def _fit_folds(self, new_net, candidates: list[dict], name: str, splits: list, k: int):
        """Every capacity fitted on each of ``splits`` (``(f, (fit_rows, inner))``: fold f's
        rows) side by side in one fit, each stopped early on its fold's inner rows and left at
        its best epoch (``search``): each fold's CandidateFits and nets."""
        sel, n = self.ucfg.selection, len(candidates)

        def logger(f: int, c: int):
            tag = name if n == 1 else f"{name}_c{c}"
            return self._logger(tag if k == 1 else f"{tag}_cv{f}of{k}")

        nets, selections = [], []
        for j, (f, _) in enumerate(splits):
            # the same initial weights in every fold
            nets += [base_net(new_net(c["net"])) for c in candidates]
            selections.append(
                InnerSelection(
                    n,
                    str(sel.monitor),
                    int(sel.patience),
                    float(sel.get("min_delta", 0.0)),
                    [logger(f, c) for c in range(n)],
                    nets=list(range(j * n, (j + 1) * n)),
                    fold=j,
                )
            )
        module = CandidatesModule(
            nets=nets,
            modality=self.sense,
            optimizer=instantiate(self.ucfg.optimizer),
            folds=[j for j in range(len(splits)) for _ in candidates],
            group_settings=[c["optimizer"] for _ in splits for c in candidates],
            step_rows=int(self.ucfg.batch_size),
            lr_schedule=_lr_schedule(self.ucfg),
        )
        train, val = fold_loaders(
            [self._train_loader(self.ucfg, fit_rows) for _, (fit_rows, _) in splits],
            [
                self.dm.loader(inner, shuffle=False, batch_size=1024, modalities=[self.sense])
                for _, (_, inner) in splits
            ],
        )
        trainer = self._trainer(int(self.ucfg.epochs), False, selections)
        trainer.fit(module, train_dataloaders=train, val_dataloaders=val)
        return [
            (selection.fits, nets[j * n : (j + 1) * n]) for j, selection in enumerate(selections)
        ]

    def _keep(self, rows, new_net, name, candidates, kept, inner_rows, fold_net, scores, best):
        """The chosen capacity's net: its temperature from its folds' inner logits, and
        (``refit``) trained again from its initial weights on all ``rows``; without refit
        (one inner set) the fold's net at its best epoch. With k > 1 folds, also the folds'
        out-of-fold probabilities at the kept epoch count (``out_of_fold``): every row of
        ``rows`` predicted by the fold net that never saw it (cross-fit stacking's
        features)."""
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
        at = np.concatenate(inner_rows)
        if len(at) != len(labels) or not torch.equal(labels, torch.from_numpy(self.dm.labels[at])):
            raise StrategyError(
                f"{name}: the inner logits are not in the order of the inner rows (the loader "
                "reordered them); the selection cannot say which row each belongs to"
            )
        before = calibration(logits.softmax(-1), labels)
        t = 1.0
        summary: dict = (
            {"best_epoch": best_epochs[0], "epochs_run": epochs_run[0]}
            if k == 1
            else {"folds": k, "best_epoch": best_epochs, "epochs_run": epochs_run}
        )
        if len(candidates) > 1:
            summary.update(capacity=best, capacity_scores=scores)
        chosen = candidates[best]
        net = new_net(chosen["net"])
        base = base_net(net)
        if isinstance(net, TemperatureScaled):
            t = fit_temperature(logits, labels)
            net.temperature.fill_(t)
            after = calibration((logits / t).softmax(-1), labels)
            summary.update(temperature=t, ece_before=before["ece"], ece_after=after["ece"])
        if bool(sel.get("refit", False)):  # k folds: always (recipes.check_selection)
            # A selected net saw only its fit rows: with lifts held out, fewer lifts is less of
            # what generalises. The same initial weights are trained again on all the training
            # rows, for the selected number of epochs (refit_length: epochs) or for the steps
            # the folds' nets took to it (steps). The temperature fitted on the inner rows is
            # kept: the refit net has seen them, so nothing is left to refit it on; under
            # steps the folds' logits it was fitted on are those of the refit's own recipe
            # (the same steps at the same learning rates), under epochs the refit trains
            # k/(k-1) their steps (docs: model selection and calibration).
            recipe = with_optimizer(self.ucfg, chosen["optimizer"])
            refit_epochs = epochs
            if str(sel.get("refit_length", "epochs")) == "steps":
                recipe, refit_epochs = _steps_of_folds(recipe, epochs, len(rows), inner_rows)
            self._fit_epochs(recipe, rows, base, refit_epochs, f"{name}_refit")
            summary["refit_epochs"] = refit_epochs
        else:
            base.load_state_dict(fold_net.state_dict())
        log.info("%s: %s (candidate %s)", name, summary, chosen)
        logger = self._logger(name)
        if logger:
            for key, v in summary.items():
                for step, value in enumerate(v if isinstance(v, list) else [v]):
                    logger.experiment.add_scalar(f"selection/{key}", value, step)
            logger.experiment.close()  # its writer thread and file: a sweep's process runs on
        # the kept net's epochs: the best checkpoint's, or the refit's as many
        kept = {"epochs": epochs, "net": chosen["net"]}
        if chosen["optimizer"]:
            kept["optimizer"] = chosen["optimizer"]
        # Each fold at the kept epoch count (the folds' mean), not at its own best epoch: a
        # fold's best epoch was chosen on the very rows it would then predict.
        out_of_fold = (
            {"rows": torch.from_numpy(at).long(), "probs": (logits / t).softmax(-1).float()}
            if k > 1
            else None
        )
        return net, {**summary, **kept}, out_of_fold

    def _fit_epochs(
        self, recipe: DictConfig, rows, base: nn.Module, epochs: int, name: str, curve: bool = True
    ):
        """``epochs`` of the recipe's training of ``base`` on ``rows``, on its learning-rate
        schedule, with nothing held out: a recipe without selection (the paper's fixed
        epochs), the refit, and a stacking fold net. Its learning curve goes under ``name``:
        ``train/loss`` and, with ``curve``, its accuracy and loss on the run's validation
        split every epoch (``val/accuracy``, ``val/loss``). A stacking fold net logs no
        validation: it serves the fusion's training features only, it is two thirds of the
        nets make demo trains, and a CNN's pass over the validation split costs a third of
        its training epoch there (0.25 s of 0.8 s, one thread)."""
        module = Classifier(
            UnimodalInference(base, self.sense),
            optimizer=instantiate(recipe.optimizer),
            step_rows=int(recipe.batch_size),
            lr_schedule=_lr_schedule(recipe),
        )
        logger = self._logger(name)
        curve = bool(logger) and curve
        self._trainer(int(epochs), logger, [ValidationCurve()] if curve else []).fit(
            module,
            train_dataloaders=self._train_loader(recipe, rows),
            val_dataloaders=self._curve_loader() if curve else None,
        )

    def _curve_loader(self):
        """The run's validation rows of this sense, for a learning curve only."""
        loader = self.dm.loader(
            self.dm.val_rows, shuffle=False, batch_size=1024, modalities=[self.sense]
        )
        if isinstance(loader, torch.utils.data.DataLoader):
            # Each pass over a DataLoader draws its workers' base seed from the generator it
            # has, torch's global one by default: with one of its own, a curve logged or not
            # leaves the weights the same (the global stream drives dropout, where a net has it)
            loader.generator = torch.Generator()
        return loader

    def _logger(self, version: str) -> TensorBoardLogger | bool:
        """Learning curves of a net the store trains, in the store's log root (a net is
        trained once, whichever run needs it first)."""
        if self.store.log_dir is None:
            return False
        return TensorBoardLogger(
            save_dir=str(self.store.log_dir),
            name="",
            version=version,
            default_hp_metric=False,
        )

    def _forget_curves(self, name: str) -> None:
        """The curves an earlier training of the net ``name`` left (killed before it was
        stored): the new training's are its only ones."""
        if self.store.log_dir is not None:
            for d in [self.store.log_dir / name, *self.store.log_dir.glob(f"{name}_*")]:
                shutil.rmtree(d, ignore_errors=True)

    def _trainer(self, epochs: int, logger, callbacks: list) -> L.Trainer:
        # One device: the store trains under a file lock, which a DDP launch (the other ranks
        # re-run the script and would wait on that lock) cannot share; the unimodal nets are
        # small, and the ranks then find them in the store.
        return instantiate(
            self.cfg.trainer,
            max_epochs=epochs,
            logger=logger,
            enable_checkpointing=False,  # the inner fits keep their best weights in memory
            enable_model_summary=False,
            callbacks=callbacks,
            devices=1,
            num_nodes=1,
            strategy="auto",
        )

    def _train_loader(self, recipe: DictConfig, rows: np.ndarray):
        return self.dm.loader(
            rows,
            shuffle=True,
            batch_size=int(recipe.batch_size) * int(recipe.batches_per_read),
            modalities=[self.sense],
        )


def _steps_of_folds(
    recipe: DictConfig, epochs: int, rows: int, inner_rows: list[np.ndarray]
) -> tuple[DictConfig, int]:
    """The refit's recipe and epoch count on ``rows`` rows for as many optimizer steps as
    the folds' nets took in ``epochs`` on their fit rows (the rows less each fold's
    ``inner_rows``): the epochs and the schedule's horizon (``recipe.epochs``, which an
    epoch-stepped schedule such as the cosine's T_max reads) both scaled by the fit rows'
    share, so that the learning rate at each step is the folds' at that step. At least one
    epoch."""
    share = 1.0 - float(np.mean([len(r) for r in inner_rows])) / rows
    scaled = recipe.copy()
    with open_dict(scaled):
        scaled.epochs = max(1, int(np.rint(int(recipe.epochs) * share)))
    return scaled, max(1, int(np.rint(epochs * share)))


def _lr_schedule(ucfg: DictConfig):
    return instantiate(ucfg.lr_schedule) if ucfg.get("lr_schedule") else None


def _best_capacity(scores: list[float], monitor: str) -> int:
    """The capacity with the best mean inner metric (the first, the smallest listed, of
    equals)."""
    return int(np.argmax(scores) if monitor == "accuracy" else np.argmin(scores))


class TrainedNets:
    """The unimodal nets a strategy of this run uses: each sense's on the whole training
    split (``net``) and, for stacking, its fold nets (``fold_nets``) with the folds they were
    trained without (``folds``, dealt by the split's rule). Each is trained once."""

    def __init__(self, cfg: DictConfig, dm: FillDataModule, store: ModelStore) -> None:
        self.cfg, self.dm, self.store = cfg, dm, store
        self._nets: dict[str, nn.Module] = {}
        self._fold_nets: dict[tuple[str, int], list[nn.Module]] = {}
        self._folds: dict[int, list[np.ndarray]] = {}
        self._trainings: dict[str, UnimodalTraining] = {}

    def training(self, sense: str) -> UnimodalTraining:
        if sense not in self._trainings:
            self._trainings[sense] = UnimodalTraining(self.cfg, self.dm, self.store, sense)
        return self._trainings[sense]

    def net(self, sense: str) -> nn.Module:
        if sense not in self._nets:
            self._nets[sense] = self.training(sense).net(self.dm.train_rows)
        return self._nets[sense]

    def out_of_fold(self, sense: str) -> tuple[np.ndarray, torch.Tensor] | None:
        """The training rows' out-of-fold probabilities that the sense's net's own selection
        gave (``UnimodalTraining.out_of_fold``), or None."""
        self.net(sense)
        return self.training(sense).out_of_fold()

    def folds(self, k: int, knob: str) -> list[np.ndarray]:
        """The k folds of the training split (held-out rows of each), dealt once."""
        if k not in self._folds:
            try:
                rows, seed = self.dm.train_rows, int(self.cfg.seed)
                self._folds[k] = self.dm.splitter.folds(rows, k, seed, knob)
            except DataConfigError as e:
                raise StrategyError(str(e)) from None
        return self._folds[k]

    def fold_nets(self, sense: str, k: int, knob: str) -> list[nn.Module]:
        if (sense, k) not in self._fold_nets:
            training = self.training(sense)
            rows = self.dm.train_rows
            self._fold_nets[sense, k] = [
                training.net(np.setdiff1d(rows, held), fold=(f, k))
                for f, held in enumerate(self.folds(k, knob))
            ]
        return self._fold_nets[sense, k]
