"""The strategy classes, one each, named by ``_target_`` in conf/strategy/<name>.yaml (saved
runs' configs name them here: ``fillsense.strategies.kinds.<Class>``). Their config is
resolved in ``config`` (``strategy_of``), their paths' specs are in ``specs``.

A strategy knows which senses it fuses, whether it trains, whether it can abstain and which
unimodal nets it needs; its one ``inference`` method lays out its path (a plain module,
``inference.py``) from the unimodal nets it is given: trained ones when a run builds it
(``build``), untrained ones when a trained run is loaded (``skeleton``), so the two cannot
disagree. Train, predict, robustness and the tests ask it; nothing dispatches on a name. A
strategy's config is strict: a key its class does not take is an error. A new strategy is
one yaml and one subclass of ``Strategy`` (docs: architecture)."""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, ClassVar

import lightning as L
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from torch import nn
from torch.utils.data import DataLoader

from fillsense.data import FillDataModule, identity_collate
from fillsense.data.datamodule import batch_sampler
from fillsense.data.splits import splitter_class
from fillsense.nets import use_channels_last
from fillsense.nets.fusion import DENSE_ARMS
from fillsense.strategies.errors import StrategyError
from fillsense.strategies.inference import (
    SENSE_DROPOUT_MODES,
    Inference,
    MidFusionInference,
    SensorFusionInference,
    TemporalInference,
    TemporalMidInference,
    UnimodalInference,
    VoteInference,
)
from fillsense.strategies.modules import (
    Classifier,
    MidFusionModule,
    SensorFusionModule,
    TemporalMidModule,
    TemporalModule,
)
from fillsense.strategies.recipes import (
    check_batching,
    check_selection,
    recipe_key,
    sample_shape,
    sense_types,
)
from fillsense.strategies.specs import ModelSpec, NetSource, SkeletonNets
from fillsense.strategies.stacking import KNOB as STACKING_KNOB
from fillsense.strategies.stacking import FeatureSet, FoldMean, Stacking, stacking_features
from fillsense.strategies.store import ModelStore
from fillsense.strategies.unimodal_training import TrainedNets
from fillsense.strategies.voting import VOTE_RULES, class_prior

log = logging.getLogger(__name__)
# What ``trainer.fit`` trains on, made in Lightning's ``train_dataloader`` hook: under DDP the
# process group exists only then, and each rank's loader must batch its own share.
LoaderFactory = Callable[[], DataLoader]


class Strategy(ABC):
    """A kind of strategy (its class; "kind" names nothing else in fillsense's code)."""

    fuses: ClassVar[bool] = True  # over two senses or more; False: exactly one
    trains: ClassVar[bool] = False  # the run fits the module (``trainer.fit``)
    # Its scores of a sample read the lift up to that sample (batches of whole lifts in time
    # order): a lift's last sample holds its own verdict on the lift. False: each sample alone.
    sequential: ClassVar[bool] = False

    def __init__(self, *, name: str, modalities: list[str]) -> None:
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
        unimodal net it uses (a strategy with settings of its own checks them too)."""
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
            types = sense_types(cfg)
            for m in self.unimodal_nets(modalities):
                key = recipe_key(cfg.unimodal, m, types[m])
                check_batching(f"unimodal.{key}", cfg.unimodal[key])
                check_selection(f"unimodal.{key}", cfg.unimodal[key])

    @abstractmethod
    def inference(
        self, cfg: DictConfig, spec: ModelSpec, nets: NetSource, dm: FillDataModule | None
    ) -> Inference:
        """Its path from the unimodal nets ``nets``; ``dm``: the training data, for what the
        path takes from it (a class prior), None for a skeleton."""

    def module(self, model: Inference) -> Classifier:
        """The LightningModule that trains and validates ``model``."""
        return Classifier(model)

    def own_net(self, model: Inference) -> nn.Module | None:
        """The part of ``model`` that the run trains (not from the store), if any."""
        return None

    def report(self, model: Inference) -> dict[str, Any]:
        """What metrics.json keeps of the trained ``model`` beside its scores, under its
        own keys (a stacked ensemble's member weights); TensorBoard gets its numbers."""
        return {}

    def eval_loader(self, dm: FillDataModule, rows, batch_size: int | None = None) -> DataLoader:
        """The batches its path is evaluated on (validation, robustness), in order;
        ``batch_size``: rows per batch (default the data's; a sequential kind batches its
        own number of whole lifts instead)."""
        return dm.loader(rows, shuffle=False, batch_size=batch_size)

    def train_loader(
        self, cfg: DictConfig, dm: FillDataModule, nets: TrainedNets, senses, world_size: int
    ) -> LoaderFactory:
        raise NotImplementedError(f"strategy {self.name} trains nothing")

    def build(
        self,
        cfg: DictConfig,
        dm: FillDataModule,
        store: ModelStore,
        modalities: list[str],
        world_size: int = 1,
    ) -> tuple[Classifier, LoaderFactory | None]:
        """The module to evaluate and, where the strategy trains, its training loader's
        factory. The unimodal nets and what the training loader needs (stacking features) are
        made first, then the run's seed starts the path's own net, whether or not the store
        had the unimodal nets already."""
        nets = TrainedNets(cfg, dm, store)
        for m in self.unimodal_nets(modalities):
            nets.net(m)  # trained (or loaded) first: the seed below starts the path's own net
        loader = self.train_loader(cfg, dm, nets, modalities, world_size) if self.trains else None
        L.seed_everything(int(cfg.seed), workers=True, verbose=False)
        model = self.inference(cfg, ModelSpec.of_data(dm, modalities), nets, dm)
        if cfg.get("channels_last") and (own := self.own_net(model)) is not None:
            use_channels_last(own)
        return self.module(model), loader

    def skeleton(
        self, cfg: DictConfig, dims: dict[str, list[int]], num_classes: int, modalities: list[str]
    ) -> Classifier:
        """The module with untrained weights, to load a run's checkpoint into."""
        types = sense_types(cfg)
        spec = ModelSpec(
            sorted(modalities),
            {m: types[m] for m in modalities},
            {m: tuple(d) for m, d in dims.items()},
            num_classes,
        )
        return self.module(self.inference(cfg, spec, SkeletonNets(cfg, spec), None))


class Unimodal(Strategy):
    """One sense, its unimodal net (conf/unimodal/)."""

    fuses = False

    def inference(self, cfg, spec, nets, dm):
        (m,) = spec.senses
        return UnimodalInference(nets.net(m), m)


class Vote(Strategy):
    """Decision fusion of the unimodal nets by ``rule`` (a name of ``voting.VOTE_RULES``:
    hard, soft, product)."""

    def __init__(self, *, name: str, modalities: list[str], rule: str) -> None:
        super().__init__(name=name, modalities=modalities)
        if rule not in VOTE_RULES:
            raise StrategyError(
                f"strategy {name}: rule must be one of {sorted(VOTE_RULES)}, got {rule!r}"
            )
        self.rule = VOTE_RULES[rule]()

    @property
    def can_abstain(self) -> bool:
        return self.rule.abstains

    @property
    def scores_are_probabilities(self) -> bool:
        return self.rule.probabilistic

    def inference(self, cfg, spec, nets, dm):
        prior = None
        if self.rule.needs_prior:
            # a skeleton's is a placeholder until the run's checkpoint (a buffer) is loaded
            prior = (
                class_prior(dm.labels[dm.train_rows], dm.class_names)
                if dm is not None
                else torch.full((spec.num_classes,), 1.0 / spec.num_classes)
            )
        return VoteInference({m: nets.net(m) for m in spec.senses}, self.rule, prior)


class TrainedFusion(Strategy):
    """A fusion with a net of its own (``net``), trained for ``epochs`` with ``optimizer``
    on ``batch_size`` rows per step, ``batches_per_read`` batches per loader read (stepped
    one by one: conf/unimodal/paper.yaml); ``sense_dropout``: the probability that a training
    sample loses each sense (at least one kept; 0: never); ``sense_dropout_mode``: the sample
    replaced by its dropped copy, or paired with it (modules.Classifier)."""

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
        sense_dropout: float = 0.0,
        sense_dropout_mode: str = "replace",
    ) -> None:
        super().__init__(name=name, modalities=modalities)
        self.net, self.optimizer = net, optimizer
        self._epochs, self.batch_size, self.batches_per_read = epochs, batch_size, batches_per_read
        self.sense_dropout, self.sense_dropout_mode = sense_dropout, sense_dropout_mode

    @property
    def epochs(self) -> int:
        return int(self._epochs)

    def check(self, modalities, available, cfg=None) -> None:
        super().check(modalities, available, cfg)
        check_batching(
            "strategy", {"batch_size": self.batch_size, "batches_per_read": self.batches_per_read}
        )
        p = self.sense_dropout
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0 <= p < 1:
            raise StrategyError(
                f"strategy.sense_dropout must be a probability in [0, 1), got {p!r} "
                "(0: no sense dropout)"
            )
        if self.sense_dropout_mode not in SENSE_DROPOUT_MODES:
            raise StrategyError(
                f"strategy.sense_dropout_mode must be one of {SENSE_DROPOUT_MODES} (replace: a "
                "sample is seen with its senses dropped; paired: whole and dropped), got "
                f"{self.sense_dropout_mode!r}"
            )

    # the LightningModule that trains it, built with ``module_settings``
    module_class: ClassVar[type[Classifier]] = Classifier

    def module_settings(self) -> dict[str, Any]:
        """The module's keywords besides the model and its optimizer: rows per step and the
        sense dropout; a kind adds its own."""
        return {
            "step_rows": int(self.batch_size),
            "sense_dropout": float(self.sense_dropout),
            "sense_dropout_mode": str(self.sense_dropout_mode),
        }

    def module(self, model: Inference) -> Classifier:
        return self.module_class(
            model, optimizer=instantiate(self.optimizer), **self.module_settings()
        )

    def train_batch(self, world_size: int) -> int:
        """Rows per loader read. Under DDP one step per read, so each step goes through DDP's
        own forward as DDP expects (a multi-GPU step is seldom bound by Lightning's per-batch
        cost anyway)."""
        return int(self.batch_size) * (int(self.batches_per_read) if world_size == 1 else 1)


class MidFusion(TrainedFusion):
    """A net on the concatenated class probabilities of the unimodal nets, trained on their
    training-split outputs as the experiment's ``stacking`` group says (conf/stacking/:
    in-sample, the paper's, or cross-fit over folds; evaluated through the whole split's
    nets or the mean of the fold nets)."""

    path: ClassVar[type[MidFusionInference]] = MidFusionInference  # its inference path
    module_class = MidFusionModule

    def check(self, modalities, available, cfg=None) -> None:
        super().check(modalities, available, cfg)
        if cfg is not None:
            Stacking.of(cfg)

    def own_net(self, model):
        return model.fusion

    def train_loader(self, cfg, dm, nets, senses, world_size):
        ds = FeatureSet(
            stacking_features(Stacking.of(cfg), nets, sorted(senses)),
            torch.from_numpy(dm.labels[dm.train_rows]),
        )

        def loader() -> DataLoader:
            sampler = batch_sampler(ds, True, self.train_batch(world_size), int(cfg.seed))
            return DataLoader(ds, batch_sampler=sampler, collate_fn=identity_collate)

        return loader

    def inference(self, cfg, spec, nets, dm):
        stacking = Stacking.of(cfg)
        if stacking.evaluate_with == "fold_mean":  # validation inputs like the training inputs
            unimodal = {
                m: FoldMean(nets.fold_nets(m, stacking.folds, STACKING_KNOB)) for m in spec.senses
            }
        else:
            unimodal = {m: nets.net(m) for m in spec.senses}
        fusion = instantiate(
            self.net,
            in_dim=MidFusionInference.in_dim(spec.senses, spec.num_classes),
            num_classes=spec.num_classes,
        )
        return self.path(unimodal, fusion, spec.num_classes)


class SensorFusion(TrainedFusion):
    """One net over the raw senses, trained end to end; it uses no unimodal net.
    ``sense_loss``: the weight of its sense heads' loss (modules.SensorFusionModule; 0: the
    net has none)."""

    path: ClassVar[type[SensorFusionInference]] = SensorFusionInference  # its inference path
    module_class = SensorFusionModule

    def __init__(self, *, sense_loss: float = 0.0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.sense_loss = sense_loss

    def module_settings(self) -> dict[str, Any]:
        return {**super().module_settings(), "sense_loss": float(self.sense_loss)}

    def unimodal_nets(self, modalities: list[str]) -> list[str]:
        return []

    def own_net(self, model):
        return model.net

    def check(self, modalities, available, cfg=None) -> None:
        super().check(modalities, available, cfg)
        arms = self.net.get("dense_arms", DENSE_ARMS[0])  # runs from before it: the joint arm
        if arms not in DENSE_ARMS:
            raise StrategyError(
                f"strategy {self.name}: strategy.net.dense_arms must be one of {DENSE_ARMS} "
                f"(joint: the paper's one arm over the vector senses; per_sense: one each), "
                f"got {arms!r}"
            )
        w = self.sense_loss
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not w >= 0:
            raise StrategyError(
                f"strategy {self.name}: strategy.sense_loss must be a number >= 0 (the weight "
                f"of the sense heads' loss; 0: no sense heads), got {w!r}"
            )
        streams = cfg.data.get("streams", {}) if cfg is not None else {}
        vectors = [m for m in modalities if streams.get(m, {}).get("type") != "image"]
        if w and arms == "joint" and len(vectors) > 1:
            raise StrategyError(
                f"strategy {self.name}: strategy.sense_loss needs a head on each sense's own "
                f"arm, but with strategy.net.dense_arms=joint the senses {sorted(vectors)} "
                "share one; set strategy.net.dense_arms=per_sense"
            )

    def train_loader(self, cfg, dm, nets, senses, world_size, rows=None):
        # rows: a part of the training split (a stacked ensemble's fold member)
        rows = dm.train_rows if rows is None else rows
        return lambda: dm.loader(rows, True, self.train_batch(world_size))

    def inference(self, cfg, spec, nets, dm):
        net = instantiate(
            self.net,
            dims={m: tuple(spec.dims[m]) for m in spec.senses},
            images=[m for m in spec.senses if spec.types[m] == "image"],
            num_classes=spec.num_classes,
            **({"sense_heads": True} if self.sense_loss else {}),
        )
        shapes = {m: sample_shape(spec.types[m], spec.dims[m]) for m in spec.senses}
        return self.path(net, spec.senses, shapes)


class WholeLifts:
    """What a sequential kind adds to a trained fusion: batches of ``batch_size`` whole lifts
    (one step each: its rows are never cut into steps, so ``batches_per_read`` is 1), a check
    of its GRU's settings and of a split that keeps lifts whole, and evaluation on lifts.
    ``frame_epochs``: epochs before those ``epochs`` in which only the frame encoder trains,
    on its own evidence, on shuffled batches of ``frame_batch_size`` samples (a frame
    strategy's training; the sequence's steps see few lifts each, and their rows are
    correlated). ``lift_sense_dropout``: whether the lift epochs drop senses too (else only
    the frame epochs do). Mixed in before the kind it makes sequential."""

    sequential = True

    def __init__(
        self,
        *,
        name: str,
        modalities: list[str],
        net: DictConfig,
        optimizer: DictConfig,
        epochs: int,
        batch_size: int,
        sense_dropout: float = 0.0,
        sense_dropout_mode: str = "replace",
        frame_epochs: int = 0,
        frame_batch_size: int = 32,
        lift_sense_dropout: bool = True,
    ) -> None:
        super().__init__(
            name=name,
            modalities=modalities,
            net=net,
            optimizer=optimizer,
            epochs=epochs,
            batch_size=batch_size,
            batches_per_read=1,
            sense_dropout=sense_dropout,
            sense_dropout_mode=sense_dropout_mode,
        )
        self.frame_epochs, self.frame_batch_size = frame_epochs, frame_batch_size
        self.lift_sense_dropout = lift_sense_dropout

    @property
    def epochs(self) -> int:
        return int(self.frame_epochs) + int(self._epochs)

    def module_settings(self) -> dict[str, Any]:
        return {
            **super().module_settings(),
            "step_rows": None,  # a step is one batch of whole lifts, never cut
            "frame_epochs": int(self.frame_epochs),
            "lift_sense_dropout": bool(self.lift_sense_dropout),
        }

    def frames_first(self) -> tuple[int, int]:
        """The lift loader's ``frames_first``: the frame epochs and their batch size."""
        return int(self.frame_epochs), int(self.frame_batch_size)

    def check(self, modalities, available, cfg=None) -> None:
        super().check(modalities, available, cfg)
        hidden, layers = self.net.get("hidden"), self.net.get("layers")
        if not (
            isinstance(hidden, int) and hidden >= 0 and isinstance(layers, int) and layers >= 1
        ):
            raise StrategyError(
                f"strategy {self.name}: strategy.net.hidden must be an integer >= 0 (0: no GRU) "
                f"and strategy.net.layers >= 1, got hidden={hidden!r}, layers={layers!r}"
            )
        if not isinstance(self.lift_sense_dropout, bool):
            raise StrategyError(
                f"strategy {self.name}: strategy.lift_sense_dropout must be true or false, "
                f"got {self.lift_sense_dropout!r}"
            )
        for key in ("frame_epochs", "frame_batch_size"):
            value = getattr(self, key)
            least = 0 if key == "frame_epochs" else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise StrategyError(
                    f"strategy {self.name}: strategy.{key} must be an integer >= {least}, "
                    f"got {value!r}"
                )
        if cfg is not None and not splitter_class(cfg.data.split.method).keeps_lifts_whole:
            raise StrategyError(
                f"strategy {self.name} reads whole lifts, but data.split.method="
                f"{cfg.data.split.method} deals the samples of one lift to both training and "
                "validation; use data.split.method=recording (or group, with data.split.group)"
            )

    def eval_loader(self, dm, rows, batch_size=None):
        return dm.loader(rows, shuffle=False, batch_size=int(self.batch_size), lifts=True)


class Temporal(WholeLifts, SensorFusion):
    """A lift as a sequence (``nets.TemporalFusionNet``, whose frame encoder is the sensor
    fusion net): trained on batches of ``batch_size`` whole lifts, its scores after each
    sample read the lift up to it, so the last sample's are its verdict on the lift and any
    earlier one's the verdict so far. It needs a split that keeps lifts whole (recording or
    group)."""

    path = TemporalInference
    module_class = TemporalModule

    def __init__(self, *, sense_loss: float = 0.0, **kwargs) -> None:
        # WholeLifts names its settings (it pins batches_per_read), so sensor fusion's one
        # setting of its own comes in here
        super().__init__(**kwargs)
        self.sense_loss = sense_loss

    def train_loader(self, cfg, dm, nets, senses, world_size):
        batch, first = int(self.batch_size), self.frames_first()
        return lambda: dm.loader(dm.train_rows, True, batch, lifts=True, frames_first=first)


class TemporalMidFusion(WholeLifts, MidFusion):
    """Mid fusion over a lift as a sequence (``nets.build_temporal_stacking``): each sample's
    unimodal probabilities through mid fusion's net give its own evidence, accumulated over
    the lift so far with a GRU's correction, as the temporal strategy accumulates its sensor
    fusion net's. Trained on batches of ``batch_size`` whole lifts of the stacking features
    (conf/stacking/, as mid fusion); needs a split that keeps lifts whole."""

    path = TemporalMidInference
    module_class = TemporalMidModule

    def train_loader(self, cfg, dm, nets, senses, world_size):
        rows = dm.train_rows
        ds = FeatureSet(
            stacking_features(Stacking.of(cfg), nets, sorted(senses)),
            torch.from_numpy(dm.labels[rows]),
            torch.from_numpy(dm.lift_ids()[rows]),
        )

        def loader() -> DataLoader:
            batches = dm.lift_batches(rows, True, int(self.batch_size), self.frames_first())
            return DataLoader(ds, batch_sampler=batches, collate_fn=identity_collate)

        return loader
