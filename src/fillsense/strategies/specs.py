"""What a strategy's inference path is laid out for (``ModelSpec``) and where its unimodal
nets come from (``NetSource``): trained ones (``unimodal.TrainedNets``) when a run builds it,
untrained ones of the same shapes (``SkeletonNets``) when a trained run is loaded back."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from omegaconf import DictConfig
from torch import nn

from fillsense.data import FillDataModule
from fillsense.strategies.recipes import unimodal_recipe, unimodal_skeleton


@dataclass(frozen=True)
class ModelSpec:
    """What a strategy's path is laid out for: its senses, each sense's type (image,
    vector) and cache dims, and the number of classes."""

    senses: list[str]
    types: dict[str, str]
    dims: dict[str, tuple[int, ...]]
    num_classes: int

    @classmethod
    def of_data(cls, dm: FillDataModule, senses: list[str]) -> ModelSpec:
        types = {m: dm.config.sense_type(m) for m in senses}
        return cls(sorted(senses), types, dict(dm.dims), dm.num_classes)


class NetSource(Protocol):
    """Where a path's unimodal nets come from: trained (``unimodal.TrainedNets``) or
    untrained, to load a run's weights into (``SkeletonNets``)."""

    def net(self, sense: str) -> nn.Module: ...

    def fold_nets(self, sense: str, k: int, knob: str) -> list[nn.Module]: ...


class SkeletonNets:
    """Untrained unimodal nets by the config's recipe (a run's: with the capacities its
    selection chose, ``recipes.with_selected_nets``)."""

    def __init__(self, cfg: DictConfig, spec: ModelSpec) -> None:
        self.cfg, self.spec = cfg, spec

    def net(self, sense: str) -> nn.Module:
        sense_type = self.spec.types[sense]
        ucfg = unimodal_recipe(self.cfg.unimodal, sense, sense_type)
        return unimodal_skeleton(ucfg, sense_type, self.spec.dims[sense], self.spec.num_classes)

    def fold_nets(self, sense: str, k: int, knob: str) -> list[nn.Module]:
        return [self.net(sense) for _ in range(k)]
