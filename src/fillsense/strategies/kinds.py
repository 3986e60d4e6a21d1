"""The kinds of strategy, one class each, named by ``_target_`` in conf/strategy/<name>.yaml.

A kind knows which senses it fuses, how it builds its module for training and its skeleton
for loading a trained run, whether it trains, whether it can abstain and which unimodal nets
it needs; train, predict, robustness and the tests ask it, and nothing dispatches on a name.
A new strategy is one yaml and one subclass of ``Strategy`` (README: "How to add a
strategy")."""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, ClassVar

import lightning as L
import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import DictConfig
from torch.utils.data import DataLoader

from fillsense.data import FillDataModule, identity_collate
from fillsense.data.datamodule import batch_sampler
from fillsense.nets import use_channels_last
from fillsense.strategies.build import (
    FeatureSet,
    FoldMean,
    StrategyError,
    check_batching,
    check_selection,
    recipe_key,
    sample_shape,
    sense_kinds,
    stacking_features,
    unimodal_net,
    unimodal_recipe,
    unimodal_skeleton,
)
from fillsense.strategies.modules import (
    Classifier,
    MidFusionModule,
    SensorFusionModule,
    UnimodalModule,
    VoteModule,
)
from fillsense.strategies.store import ModelStore
from fillsense.strategies.voting import VOTE_RULES, class_prior

log = logging.getLogger(__name__)
# What ``trainer.fit`` trains on, made in Lightning's ``train_dataloader`` hook: under DDP the
# process group exists only then, and each rank's loader must batch its own share.
LoaderFactory = Callable[[], DataLoader]


def strategy_of(node: DictConfig) -> Strategy:
    """The kind that a strategy config names (``_target_``), built from the config's keys."""
    name = node.get("name", "?")
    if "_target_" not in node:
        raise StrategyError(
            f"strategy {name}: its config names no class (_target_), as a config of an "
            "older fillsense; see conf/strategy/*.yaml for the form, or retrain the run"
        )
    try:
        # the nets' and optimizers' _target_ are built later, with their inputs
        kind = instantiate(node, _recursive_=False)
    except InstantiationException as e:
        if isinstance(e.__cause__, StrategyError):
            raise e.__cause__ from None
        raise StrategyError(f"strategy {name}: {e}") from None
    if not isinstance(kind, Strategy):
        raise StrategyError(
            f"strategy {name}: {node._target_} is not a fillsense.strategies.kinds.Strategy"
        )
    return kind


class Strategy(ABC):
    """A kind of strategy. ``shared``: keys an experiment sets for every strategy of its
    sweep (``strategy.stacking``, ``strategy.folds``), read by the kinds that have them."""

    fuses: ClassVar[bool] = True  # over two senses or more; False: exactly one
    trains: ClassVar[bool] = False  # the run fits the module (``trainer.fit``)

    def __init__(self, *, name: str, modalities: list[str], **shared: Any) -> None:
        self.name = name
        self.modalities = sorted(modalities)

    @property
    def can_abstain(self) -> bool:
        """Whether a prediction can be ``voting.UNDECIDED`` (counted as wrong)."""
        return False

    @property
    def scores_are_probabilities(self) -> bool:
        """Whether its class scores are probabilities (ECE and NLL are measured)."""
        return True

    @property
    def epochs(self) -> int:
        """The trainer's ``max_epochs`` (1 where it trains nothing)."""
        return 1

    def unimodal_nets(self, modalities: list[str]) -> list[str]:
        """The senses whose unimodal nets (conf/unimodal/) it uses from the store."""
        return sorted(modalities)

    def senses(self, requested: list[str] | None, available: list[str]) -> list[str]:
        """The senses a run uses: ``modalities=[...]`` where given, else the strategy's own
        (the shipped fusions': every sense of the data, ``${data.modalities}``); a fusion
        whose yaml lists senses the data does not have fuses the data's, and says so."""
        if requested:
            return sorted(requested)
        absent = [m for m in self.modalities if m not in available]
        kept = [m for m in self.modalities if m in available]
        if self.fuses and absent and len(kept) >= 2:
            log.info(
                "strategy %s: the data has no %s (data.modalities = %s): it fuses %s "
                "(modalities=[...] picks others)",
                self.name,
                ", ".join(absent),
                list(available),
                ", ".join(kept),
            )
            return kept
        return list(self.modalities)

    def check(
        self, modalities: list[str], available: list[str], cfg: DictConfig | None = None
    ) -> None:
        """Before any work: its senses and, given the composed config, the recipe of every
        unimodal net it uses (a kind with settings of its own checks them too)."""
        name = self.name
        if missing := [m for m in modalities if m not in available]:
            raise StrategyError(
                f"strategy {name}: modalities {missing} are not in the data "
                f"(data.modalities = {available}); add them there or choose "
                "modalities=[...] from those"
            )
        if not self.fuses and len(modalities) != 1:
            raise StrategyError(
                f"strategy {name} uses one modality, got {modalities}; pick it with "
                f"modalities=[<sense>] (one of {available})"
            )
        if self.fuses and len(modalities) < 2:
            raise StrategyError(
                f"strategy {name} fuses at least two modalities, got "
                f"{modalities}; pass e.g. modalities=[vision,tactile], or use "
                f"strategy={modalities[0] if modalities else 'tactile'}"
            )
        if cfg is not None:
            kinds = sense_kinds(cfg)
            for m in self.unimodal_nets(modalities):
                key = recipe_key(cfg.unimodal, m, kinds[m])
                check_batching(f"unimodal.{key}", cfg.unimodal[key])
                check_selection(f"unimodal.{key}", cfg.unimodal[key])

    @abstractmethod
    def build(
        self,
        cfg: DictConfig,
        dm: FillDataModule,
        store: ModelStore,
        modalities: list[str],
        world_size: int = 1,
    ) -> tuple[Classifier, LoaderFactory | None]:
        """The module to evaluate and, where the kind trains, its training loader's factory."""

    @abstractmethod
    def skeleton(
        self, cfg: DictConfig, dims: dict[str, list[int]], num_classes: int, modalities: list[str]
    ) -> Classifier:
        """The module with untrained weights, to load a run's checkpoint into."""


def unimodal_skeleton_of(cfg: DictConfig, sense: str, dims: dict, num_classes: int):
    """The untrained unimodal net of ``sense`` by the config's recipe (conf/unimodal/)."""
    kind = sense_kinds(cfg)[sense]
    return unimodal_skeleton(
        unimodal_recipe(cfg.unimodal, sense, kind), kind, dims[sense], num_classes
    )


class Unimodal(Strategy):
    """One sense, its unimodal net (conf/unimodal/)."""

    fuses = False

    def build(self, cfg, dm, store, modalities, world_size=1):
        (m,) = modalities
        net = unimodal_net(cfg, dm, store, m, dm.train_rows)
        return UnimodalModule(net=net, modality=m), None

    def skeleton(self, cfg, dims, num_classes, modalities):
        (m,) = modalities
        return UnimodalModule(net=unimodal_skeleton_of(cfg, m, dims, num_classes), modality=m)


class Vote(Strategy):
    """Decision fusion of the unimodal nets by ``rule``: hard (a tie is undecided), soft or
    product (modules.VoteModule)."""

    def __init__(self, *, name: str, modalities: list[str], rule: str, **shared: Any) -> None:
        super().__init__(name=name, modalities=modalities, **shared)
        if rule not in VOTE_RULES:
            raise StrategyError(f"strategy {name}: rule must be one of {VOTE_RULES}, got {rule!r}")
        self.rule = rule

    @property
    def can_abstain(self) -> bool:
        return self.rule == "hard"

    @property
    def scores_are_probabilities(self) -> bool:
        return self.rule != "hard"  # a hard vote's scores are vote shares

    def build(self, cfg, dm, store, modalities, world_size=1):
        nets = {m: unimodal_net(cfg, dm, store, m, dm.train_rows) for m in modalities}
        prior = (
            class_prior(dm.labels[dm.train_rows], dm.class_names)
            if self.rule == "product"
            else None
        )
        return VoteModule(nets=nets, rule=self.rule, prior=prior), None

    def skeleton(self, cfg, dims, num_classes, modalities):
        nets = {m: unimodal_skeleton_of(cfg, m, dims, num_classes) for m in modalities}
        # the prior is a buffer of the checkpoint: a placeholder until it is loaded
        prior = torch.full((num_classes,), 1.0 / num_classes) if self.rule == "product" else None
        return VoteModule(nets=nets, rule=self.rule, prior=prior)


class TrainedFusion(Strategy):
    """A fusion with a net of its own (``net``), trained for ``epochs`` with ``optimizer``
    on ``batch_size`` rows per step, ``batches_per_read`` batches per loader read (stepped
    one by one: conf/unimodal/paper.yaml)."""

    trains = True

    def __init__(
        self,
        *,
        name: str,
        modalities: list[str],
        net: DictConfig,
        optimizer: DictConfig,
        epochs: int,
        batch_size: int,
        batches_per_read: int,
        **shared: Any,
    ) -> None:
        super().__init__(name=name, modalities=modalities, **shared)
        self.net, self.optimizer = net, optimizer
        self._epochs, self.batch_size, self.batches_per_read = epochs, batch_size, batches_per_read

    @property
    def epochs(self) -> int:
        return int(self._epochs)

    def check(self, modalities, available, cfg=None) -> None:
        super().check(modalities, available, cfg)
        check_batching(
            "strategy", {"batch_size": self.batch_size, "batches_per_read": self.batches_per_read}
        )

    def train_batch(self, world_size: int) -> int:
        """Rows per loader read. Under DDP one step per read, so each step goes through DDP's
        own forward as DDP expects (a multi-GPU step is seldom bound by Lightning's per-batch
        cost anyway)."""
        return int(self.batch_size) * (int(self.batches_per_read) if world_size == 1 else 1)


EVALUATE_WITH = ("full", "fold_mean")
STACKING = ("in_sample", "cross_fit")


class MidFusion(TrainedFusion):
    """A net on the concatenated class probabilities of the unimodal nets, trained on their
    training-split outputs: in-sample (``stacking: in_sample``, the paper) or out-of-fold
    (``cross_fit`` over ``folds``). Under cross_fit it is evaluated through the unimodal nets
    of the whole training split (``evaluate_with: full``) or the mean of the fold nets
    (``fold_mean``, the inputs it was trained on)."""

    def __init__(
        self,
        *,
        stacking: str,
        folds: int,
        evaluate_with: str = "full",
        **settings: Any,
    ) -> None:
        super().__init__(**settings)
        if stacking not in STACKING:
            raise StrategyError(f"strategy.stacking must be one of {STACKING}, got {stacking!r}")
        if evaluate_with not in EVALUATE_WITH:
            raise StrategyError(
                f"strategy.evaluate_with must be one of {EVALUATE_WITH}, got {evaluate_with!r}"
            )
        if evaluate_with == "fold_mean" and stacking != "cross_fit":
            raise StrategyError(
                "strategy.evaluate_with=fold_mean needs strategy.stacking=cross_fit (in_sample "
                f"trains no fold nets), got stacking={stacking!r}"
            )
        self.stacking, self.folds, self.evaluate_with = stacking, int(folds), evaluate_with

    def build(self, cfg, dm, store, modalities, world_size=1):
        nets = {m: unimodal_net(cfg, dm, store, m, dm.train_rows) for m in modalities}
        feats, fold_nets = stacking_features(
            cfg, dm, store, modalities, nets, self.stacking, self.folds
        )
        if self.evaluate_with == "fold_mean":  # validation inputs like the training inputs
            nets = {m: FoldMean(fold_nets[m]) for m in modalities}
        labels = torch.from_numpy(dm.labels[dm.train_rows])
        L.seed_everything(int(cfg.seed), workers=True, verbose=False)
        fusion = instantiate(self.net, in_dim=feats.shape[1], num_classes=dm.num_classes)
        module = MidFusionModule(
            nets=nets,
            fusion=fusion,
            num_classes=dm.num_classes,
            optimizer=instantiate(self.optimizer),
            step_rows=int(self.batch_size),
        )
        ds = FeatureSet(feats, labels)

        def loader() -> DataLoader:
            sampler = batch_sampler(ds, True, self.train_batch(world_size), int(cfg.seed))
            return DataLoader(ds, batch_sampler=sampler, collate_fn=identity_collate)

        return module, loader

    def skeleton(self, cfg, dims, num_classes, modalities):
        def uni(m: str):
            return unimodal_skeleton_of(cfg, m, dims, num_classes)

        if self.evaluate_with == "fold_mean":
            nets = {m: FoldMean([uni(m) for _ in range(self.folds)]) for m in modalities}
        else:
            nets = {m: uni(m) for m in modalities}
        fusion = instantiate(
            self.net, in_dim=len(modalities) * num_classes, num_classes=num_classes
        )
        return MidFusionModule(nets=nets, fusion=fusion, num_classes=num_classes)


class SensorFusion(TrainedFusion):
    """One net over the raw senses, trained end to end; it uses no unimodal net."""

    def unimodal_nets(self, modalities: list[str]) -> list[str]:
        return []

    def build(self, cfg, dm, store, modalities, world_size=1):
        L.seed_everything(int(cfg.seed), workers=True, verbose=False)
        module = self._module(
            dm.dims,
            {m: dm.config.kind(m) for m in modalities},
            dm.num_classes,
            modalities,
            optimizer=instantiate(self.optimizer),
            step_rows=int(self.batch_size),
        )
        if cfg.get("channels_last"):
            use_channels_last(module.net)
        return module, lambda: dm.loader(dm.train_rows, True, self.train_batch(world_size))

    def skeleton(self, cfg, dims, num_classes, modalities):
        return self._module(dims, sense_kinds(cfg), num_classes, modalities)

    def _module(
        self, dims, kinds: dict[str, str], num_classes: int, modalities: list[str], **training: Any
    ) -> SensorFusionModule:
        net = instantiate(
            self.net,
            dims={m: tuple(dims[m]) for m in modalities},
            images=[m for m in modalities if kinds[m] == "image"],
            num_classes=num_classes,
        )
        shapes = {m: sample_shape(kinds[m], dims[m]) for m in modalities}
        return SensorFusionModule(net=net, modalities=modalities, shapes=shapes, **training)
