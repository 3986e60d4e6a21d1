"""The stacked ensemble (``strategy=ensemble``): a log-linear pool of members, each member a
learner a user runs (every sense's unimodal net, and the fusions its config names: mid and
sensor fusion by default), its weights fit on the members' out-of-fold class probabilities
of the training rows only.

The pool's scores are ``softmax(sum_m w_m log p_m + b)``, each ``w_m`` in [0, 1], and a bias
``b`` per class, fit by minimising the log loss of the out-of-fold probabilities (convex: one
optimum). Its candidates include every member alone (``w = e_m, b = 0``), so it can lose to
its best member only by the estimation noise of a few numbers fit on every training row,
and the product vote (``w = 1``, ``b = -(n-1) log prior``), the Bayes rule of senses that are
independent given the class; a weight below 1 tempers an over-confident member, and a member
that carries nothing gets 0. A convex combination of the probabilities (a linear pool) would
keep the first property and lose the second: averaging probabilities does not add up
independent evidence.

Nested: the training rows are dealt into ``inner_folds`` folds by the split's rule; every
member is trained on each fold's rest and predicts the fold (a sense's net as its selection
chose it, a fusion as its own strategy trains it, mid fusion on the unimodal fold nets'
out-of-fold probabilities), and the pool is evaluated through the mean of each member's
fold models: the models the weights were fit on (a net refit on all the training rows is
more confident on new lifts than its fold nets were on theirs, and the weights would not
know it). The outer validation rows are never read before the final evaluation. With two
or three training groups (whole instances held out) the folds are as many as the groups
allow (at least 2), and the pool's few weights stay estimable where a net on the stacked
probabilities has too few rows of each group to learn from."""

from __future__ import annotations

import logging
from typing import Any

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, open_dict
from torch import nn
from torch.utils.data import DataLoader

from fillsense.data import identity_collate
from fillsense.data.datamodule import batch_sampler
from fillsense.data.splits import SplitError
from fillsense.strategies.errors import StrategyError
from fillsense.strategies.inference import (
    Batch,
    Evaluation,
    Inference,
    MidFusionInference,
    SensorFusionInference,
    UnimodalInference,
    batch_length,
    missing_probs,
    scored,
    where_present,
)
from fillsense.strategies.kinds import Strategy, TrainedFusion
from fillsense.strategies.stacking import FeatureSet, FoldMean, Stacking, stacking_features
from fillsense.strategies.voting import class_prior

log = logging.getLogger(__name__)
KNOB = "strategy.inner_folds"
FLOOR = 1e-12  # a probability's floor before its log (a member sure of a wrong class)


def fit_pool(log_probs: torch.Tensor, labels: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The pool's weights (M,) in [0, 1] and class bias (C,) minimising the mean log loss of
    ``softmax(sum_m w_m log_probs[m] + b)`` over the rows (``log_probs``: (M, N, C)), by
    L-BFGS-B from the best member alone. A weight is an exponent on the member's evidence:
    at most 1, a member's evidence is never counted more than once (unbounded, a member
    whose out-of-fold probabilities are near uniform got a weight of 60 on the weak-senses
    known-answer data, sharpening what its refit net says on new lifts sixty-fold). The
    bias's shift along all classes changes nothing: a 1e-6 ridge on it picks one."""
    from scipy.optimize import minimize

    lp = log_probs.double().numpy()
    y = labels.numpy()
    m, n, c = lp.shape
    rows = np.arange(n)

    def loss(theta: np.ndarray) -> tuple[float, np.ndarray]:
        w, b = theta[:m], theta[m:]
        z = np.einsum("m,mnc->nc", w, lp) + b
        z -= z.max(1, keepdims=True)
        logp = z - np.log(np.exp(z).sum(1, keepdims=True))
        g = np.exp(logp)
        g[rows, y] -= 1.0  # d loss / d z, times n
        value = -logp[rows, y].mean() + 1e-6 * (b**2).sum()
        grad_w = np.einsum("nc,mnc->m", g, lp) / n
        return value, np.concatenate([grad_w, g.sum(0) / n + 2e-6 * b])

    alone = [loss(np.concatenate([np.eye(m)[j], np.zeros(c)]))[0] for j in range(m)]
    start = np.concatenate([np.eye(m)[int(np.argmin(alone))], np.zeros(c)])
    bounds = [(0.0, 1.0)] * m + [(None, None)] * c
    found = minimize(loss, start, jac=True, method="L-BFGS-B", bounds=bounds)
    theta = found.x if found.fun <= loss(start)[0] else start
    return theta[:m], theta[m:]


class PoolInference(Inference):
    """The log-linear pool of ``members`` (name -> path): each member's class probabilities,
    a unimodal member's uniform where its sense is missing (the others' paths have their own
    rule for it), pooled by the buffers ``weights`` and ``bias`` (saved with the run)."""

    def __init__(self, members: dict[str, Inference], num_classes: int) -> None:
        super().__init__()
        self.members = nn.ModuleDict(members)
        self.names = list(members)  # the weights' order
        self.senses = sorted({m for p in members.values() for m in p.senses})
        self.num_classes = num_classes
        self.register_buffer("weights", torch.zeros(len(members)))
        self.register_buffer("bias", torch.zeros(num_classes))

    def set_pool(self, weights: np.ndarray, bias: np.ndarray) -> None:
        self.weights.copy_(torch.as_tensor(weights, dtype=self.weights.dtype))
        self.bias.copy_(torch.as_tensor(bias, dtype=self.bias.dtype))

    def member_probs(self, batch: Batch) -> tuple[list[torch.Tensor], dict[str, torch.Tensor]]:
        """Each member's class probabilities (N, C), in ``names``' order, and each sense's."""
        n = batch_length(batch, self.senses)
        per: dict[str, torch.Tensor] = {}
        out = []
        for name in self.names:
            path = self.members[name]
            if isinstance(path, UnimodalInference):
                m = path.sense
                like = next(iter(batch.values()))
                uniform = missing_probs(n, self.num_classes, like)
                if m in batch:
                    per[m] = path.net(batch[m]).softmax(-1)
                    out.append(where_present(per[m], batch, m, uniform))
                else:
                    out.append(uniform)
            elif isinstance(path, MidFusionInference):  # the unimodal members' probabilities
                out.append(path.evaluate(batch, {m: p for m, p in per.items()}).scores)
            else:
                out.append(path.evaluate(batch).scores)
        return out, per

    def evaluate(self, batch: Batch) -> Evaluation:
        probs, per = self.member_probs(batch)
        logp = torch.stack(probs).clamp_min(FLOOR).log()
        logits = (self.weights.to(logp.dtype)[:, None, None] * logp).sum(0) + self.bias
        return scored(logits, per)


class StackedEnsemble(Strategy):
    """The log-linear pool of every sense's unimodal net and the ``fusions`` (strategy
    configs by name: conf/strategy/<name>.yaml, composed into this one), its weights fit on
    their out-of-fold probabilities over ``inner_folds`` inner folds of the training rows (fewer
    where the split's groups allow fewer). Nothing here is trained by gradient: the fusion
    members' nets are trained in the build, as their own strategies train them."""

    def __init__(
        self,
        *,
        name: str,
        modalities: list[str],
        inner_folds: int,
        fusions: DictConfig | None = None,
    ) -> None:
        super().__init__(name=name, modalities=modalities)
        self.inner_folds = inner_folds
        self.fusion_cfgs = dict(fusions or {})

    def fusions(self) -> dict[str, TrainedFusion]:
        from fillsense.strategies.config import strategy_of

        out = {}
        for key, node in self.fusion_cfgs.items():
            member = strategy_of(node)
            if not isinstance(member, TrainedFusion) or member.sequential:
                raise StrategyError(
                    f"strategy {self.name}: strategy.fusions.{key} must be a frame fusion that "
                    f"trains (mid_fusion, sensor_fusion, robust_fusion), got {node._target_}"
                )
            out[member.name] = member
        return out

    def check(self, modalities, available, cfg=None) -> None:
        super().check(modalities, available, cfg)
        k = self.inner_folds
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise StrategyError(
                f"strategy {self.name}: strategy.inner_folds must be an integer >= 1 (the inner "
                f"folds its weights are fit on; 1: none, the product vote), got {k!r}"
            )
        for member in self.fusions().values():
            member.check(modalities, available, cfg)

    def report(self, model: PoolInference) -> dict[str, Any]:
        weights = dict(zip(model.names, model.weights.tolist(), strict=True))
        return {"ensemble": {"weights": weights, "bias": model.bias.tolist()}}

    def inference(self, cfg, spec, nets, dm):
        fusions = self.fusions()
        if dm is None:  # a skeleton, of the folds the run had (its saved strategy.inner_folds)
            return self._pool(cfg, spec, nets, None, fusions, int(self.inner_folds))[0]
        k = self.fold_count(dm)
        if k != self.inner_folds:  # the saved config says what ran, for the run's skeleton
            with open_dict(cfg):
                cfg.strategy.inner_folds = k
        pool, folds = self._pool(cfg, spec, nets, dm, fusions, k)
        rows, senses, c = dm.train_rows, spec.senses, spec.num_classes
        if k < 2:  # nothing to hold out: the product vote of the unimodal members
            prior = class_prior(dm.labels[rows], dm.class_names).double().log().numpy()
            weights = np.array([1.0 if n in senses else 0.0 for n in pool.names])
            pool.set_pool(weights, -(len(senses) - 1) * prior)
            return pool
        # the unimodal members' out-of-fold probabilities, from the very fold nets whose mean
        # the pool evaluates (stacking's cross-fit over them)
        oof = stacking_features(Stacking("cross_fit", k, "fold_mean"), nets, senses)
        held = {m: oof[:, j * c : (j + 1) * c] for j, m in enumerate(senses)}
        out = [held[m] for m in senses]
        for member in fusions.values():
            oof_member = torch.zeros(len(rows), c)
            for f, (fold, model) in enumerate(
                zip(nets.folds(k, KNOB), folds[member.name], strict=True)
            ):
                at = torch.from_numpy(np.searchsorted(rows, fold))
                rest = np.setdiff1d(rows, fold)
                self._train(cfg, member, model, dm, nets, senses, rest, oof, seed=f + 1)
                oof_member[at] = self._probs(model, dm, fold, {m: p[at] for m, p in held.items()})
            out.append(oof_member)
        labels = torch.from_numpy(dm.labels[rows])
        weights, bias = fit_pool(torch.stack(out).clamp_min(FLOOR).log(), labels)
        pool.set_pool(weights, bias)
        log.info(
            "%s: weights %s, bias %s (on %d folds)",
            self.name,
            {n: round(float(w), 3) for n, w in zip(pool.names, weights, strict=True)},
            np.round(bias, 3).tolist(),
            k,
        )
        return pool

    def _pool(self, cfg, spec, nets, dm, fusions, k: int):
        """The pool's path and each fusion's fold paths (to train). Every member is the mean
        of its k fold models (``FoldMean``: the models whose out-of-fold probabilities the
        weights are fit on, so the pool meets at evaluation what it was fit on; a model
        refit on all the training rows is more confident on new lifts than its fold models
        were on theirs, and with two training instances it saw twice the data); k = 1: the
        whole training split's nets, untrained fusions (weighted 0)."""
        if k < 2:
            unimodal = {m: nets.net(m) for m in spec.senses}
        else:
            unimodal = {m: FoldMean(nets.fold_nets(m, k, KNOB)) for m in spec.senses}
        members: dict[str, Inference] = {m: UnimodalInference(n, m) for m, n in unimodal.items()}
        folds: dict[str, list[Inference]] = {}
        for member in fusions.values():
            paths = [member.inference(cfg, spec, nets, dm) for _ in range(max(k, 1))]
            folds[member.name] = paths
            path = member.inference(cfg, spec, nets, dm) if k < 2 else paths[0]
            if k >= 2:
                own = FoldMean([member.own_net(p) for p in paths])
                path = _with_own_net(path, own, unimodal)
            members[member.name] = path
        return PoolInference(members, spec.num_classes), folds

    def fold_count(self, dm) -> int:
        """``inner_folds``, or as many as every class has training units (groups) for; 1
        where a class has one (nothing to hold out), with a warning."""
        counts = dm.splitter.unit_counts(dm.train_rows)
        fewest = int(counts[np.unique(dm.labels[dm.train_rows])].min())
        if fewest < 2:
            log.warning(
                "%s: a class has %d training %s, none to hold out for the weights: the "
                "product vote of the unimodal nets (fusion members weighted 0, untrained); "
                "record more lifts per class to fit the weights",
                self.name,
                fewest,
                dm.splitter.unit,
            )
            return 1
        if fewest < self.inner_folds:
            log.warning(
                "%s: a class has %d training %ss, fewer than strategy.inner_folds=%d: %d folds",
                self.name,
                fewest,
                dm.splitter.unit,
                self.inner_folds,
                fewest,
            )
        return min(self.inner_folds, fewest)

    def _train(self, cfg, member, model, dm, nets, senses, rows, oof, seed: int) -> None:
        """``member``'s net in ``model`` trained on ``rows`` as its own strategy trains it;
        a mid fusion's on the unimodal members' out-of-fold probabilities ``oof`` of those
        rows (the inputs its fold predicts from, and its fold mean is evaluated on)."""
        L.seed_everything(int(cfg.seed) * 1000 + seed, workers=True, verbose=False)
        if isinstance(model, MidFusionInference):
            at = torch.from_numpy(np.searchsorted(dm.train_rows, rows))
            ds = FeatureSet(oof[at], torch.from_numpy(dm.labels[rows]))
            sampler = batch_sampler(ds, True, member.train_batch(1), int(cfg.seed))

            def loader():
                return DataLoader(ds, batch_sampler=sampler, collate_fn=identity_collate)
        else:
            try:
                loader = member.train_loader(cfg, dm, nets, senses, 1, rows=rows)
            except SplitError as e:
                raise StrategyError(f"strategy {self.name}: {e}") from None
        module = member.module(model)
        trainer = instantiate(
            cfg.trainer,
            max_epochs=member.epochs,
            logger=False,
            enable_checkpointing=False,
            enable_model_summary=False,
            callbacks=[],
            devices=1,
            num_nodes=1,
            strategy="auto",
        )
        trainer.fit(module, train_dataloaders=loader())
        model.cpu().eval()  # where a fold's predictions are made, and the run's trainer moves it

    @staticmethod
    def _probs(model: Inference, dm, rows, held: dict[str, torch.Tensor]) -> torch.Tensor:
        """``model``'s class probabilities of ``rows``; a mid fusion's through ``held``, the
        unimodal members' out-of-fold probabilities of those rows."""
        if isinstance(model, MidFusionInference):
            with torch.no_grad():
                return model.fusion(torch.cat([held[m] for m in model.senses], 1)).softmax(-1)
        out = []
        with torch.no_grad():
            for batch in dm.loader(rows, shuffle=False, batch_size=256):
                on_host = {k: v.cpu() for k, v in batch.items()}  # under data.device_cache
                out.append(model.evaluate(on_host).scores.float())
        return torch.cat(out)


def _with_own_net(path: Inference, own: nn.Module, unimodal: dict[str, nn.Module]) -> Inference:
    """A fusion's path whose own net is ``own`` (its fold nets' mean); a mid fusion's read
    the unimodal members' nets (their fold means)."""
    if isinstance(path, MidFusionInference):
        return type(path)(unimodal, own, path.num_classes)
    if isinstance(path, SensorFusionInference):
        return type(path)(own, path.senses, path.shapes)
    raise StrategyError(f"a fusion member of path {type(path).__name__}: not one the pool takes")
