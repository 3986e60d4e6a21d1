"""The unimodal recipes (conf/unimodal/): which entry trains a sense, its checks, its
candidates, and the untrained net it builds."""

from __future__ import annotations

from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf, open_dict
from torch import nn

from fillsense.ingest import parse_data_config
from fillsense.strategies.calibration import TemperatureScaled
from fillsense.strategies.errors import StrategyError
from fillsense.strategies.search import MONITORS


def check_batching(where: str, c: DictConfig) -> None:
    for key in ("batch_size", "batches_per_read"):
        v = c.get(key)
        if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
            raise StrategyError(f"{where}.{key} must be a positive integer, got {v!r}")
    if not isinstance(c.get("folds_at_once", False), bool):
        raise StrategyError(
            f"{where}.folds_at_once must be true or false, got {c.get('folds_at_once')!r}"
        )


# How long the refit trains on the whole training split: ``epochs``, the folds' mean best
# epoch count (each epoch then k/(k-1) the steps of a fold's); ``steps``, as many optimizer
# steps as the folds' nets took to that epoch, on the schedule at the same phase per step
# (docs/selection.md: the refit).
REFIT_LENGTHS = ("epochs", "steps")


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
    if sel.get("refit_length", "epochs") not in REFIT_LENGTHS:
        raise StrategyError(
            f"{where}.selection.refit_length must be one of {REFIT_LENGTHS}, got "
            f"{sel.get('refit_length')!r}"
        )


def sense_types(cfg: DictConfig) -> dict[str, str]:
    """Every sense of a composed (or a run's) config and its type, ``image`` or ``vector``:
    what its data config says (``DataConfig.sense_type``)."""
    data = parse_data_config(OmegaConf.to_container(cfg.data, resolve=True))
    return {m: data.sense_type(m) for m in data.streams}


def recipe_key(unimodal: DictConfig, sense: str, sense_type: str) -> str:
    """The entry of conf/unimodal/ that trains ``sense``: its own (``unimodal.<sense>``) where
    the recipe has one, else its type's (``unimodal.image``, ``unimodal.vector``)."""
    return sense if sense in unimodal else sense_type


def unimodal_recipe(unimodal: DictConfig, sense: str, sense_type: str) -> DictConfig:
    return unimodal[recipe_key(unimodal, sense, sense_type)]


def net_inputs(sense_type: str, dims) -> dict[str, int]:
    """The input keyword of a unimodal net builder for a sense of type ``sense_type`` and cache
    dims ``dims``: image side for the CNN, width for MLPs."""
    return {"image_size": dims[0]} if sense_type == "image" else {"in_dim": dims[0]}


def sample_shape(sense_type: str, dims) -> tuple[int, ...]:
    """The shape of one sample of a sense in a batch: the cache keeps an image as
    side x side x 3, a batch holds it channels first."""
    d = tuple(dims)
    return (3, d[0], d[1]) if sense_type == "image" else d


def net_config(ucfg: DictConfig, chosen: dict | None) -> dict:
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


def fallback_recipe(cfg: DictConfig, modality: str, sense_type: str) -> DictConfig:
    """The paper recipe's entry for ``modality`` (``unimodal.fallback``, composed from
    conf/unimodal/paper.yaml): what a sense trains by where selection has nothing to hold
    out."""
    fallback = cfg.unimodal.get("fallback")
    if fallback is None:
        raise StrategyError(
            f"unimodal.{recipe_key(cfg.unimodal, modality, sense_type)}.selection has too few "
            "training recordings to select on, and the recipe has no unimodal.fallback (the "
            "paper recipe, conf/unimodal/selected.yaml's defaults): add it, or use "
            "unimodal=paper"
        )
    return unimodal_recipe(fallback, modality, sense_type)


def with_selected_nets(cfg: DictConfig, nets: dict[str, dict] | None) -> DictConfig:
    """``cfg`` with each sense of ``nets`` (a run's ``unimodal_nets``: the builder config of
    the net its selection chose) given a recipe entry of its own whose ``net`` is that one:
    the skeleton of a run then is the net the run trained."""
    if not nets:
        return cfg
    cfg = cfg.copy()
    types = sense_types(cfg)
    with open_dict(cfg):
        for sense, net in nets.items():
            entry = unimodal_recipe(cfg.unimodal, sense, types[sense]).copy()
            entry.net = OmegaConf.create(net)
            cfg.unimodal[sense] = entry
    return cfg


def unimodal_skeleton(
    ucfg: DictConfig, sense_type: str, dims, num_classes: int, net: dict | None = None
) -> nn.Module:
    """The recipe's untrained net of a sense of type ``sense_type`` and cache dims ``dims``
    (``net``: the builder config its selection chose, else the recipe's ``net``); wrapped in a
    temperature when the recipe calibrates (``calibrate: true``), so that the temperature is
    stored with the weights."""
    built = instantiate(
        net if net is not None else ucfg.net,
        **net_inputs(sense_type, dims),
        num_classes=num_classes,
    )
    return TemperatureScaled(built) if ucfg.get("calibrate") else built
