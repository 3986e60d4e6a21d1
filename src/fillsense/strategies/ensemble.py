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

Nested: the unimodal members' out-of-fold probabilities are their own selection's (the
recipe's k folds of the training rows, dealt by the split's rule), or else those of fold
nets on ``inner_folds`` folds; each fusion member is trained on every fold's rest and predicts its
held-out rows (mid fusion through the unimodal members' out-of-fold probabilities of those
rows), then trained once more on all the training rows for the pool. The outer validation
rows are never read before the final evaluation. With two or three training groups (whole
instances held out) the folds are as many as the groups allow (at least 2), and the pool's
few weights stay estimable where a net on the stacked probabilities has too few rows of
each group to learn from."""

from __future__ import annotations

import logging
from typing import Any

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from torch import nn

from fillsense.data.splits import SplitError
from fillsense.strategies.errors import StrategyError
from fillsense.strategies.inference import (
    Batch,
    Evaluation,
    Inference,
    MidFusionInference,
    UnimodalInference,
    batch_length,
    missing_probs,
    scored,
    where_present,
)
from fillsense.strategies.kinds import Strategy, TrainedFusion
from fillsense.strategies.stacking import Stacking, stacking_features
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
        if isinstance(k, bool) or not isinstance(k, int) or k < 2:
            raise StrategyError(
                f"strategy {self.name}: strategy.inner_folds must be an integer >= 2 (the inner "
                f"folds its weights are fit on), got {k!r}"
            )
        for member in self.fusions().values():
            member.check(modalities, available, cfg)

    def report(self, model: PoolInference) -> dict[str, Any]:
        weights = dict(zip(model.names, model.weights.tolist(), strict=True))
        return {"ensemble": {"weights": weights, "bias": model.bias.tolist()}}

    def inference(self, cfg, spec, nets, dm):
        members: dict[str, Inference] = {m: UnimodalInference(nets.net(m), m) for m in spec.senses}
        fusions = self.fusions()
        for member in fusions.values():
            members[member.name] = member.inference(cfg, spec, nets, dm)
        pool = PoolInference(members, spec.num_classes)
        if dm is None:  # a skeleton: the weights come with the run's checkpoint
            return pool
        rows, senses = dm.train_rows, spec.senses
        k = self.fold_count(dm)
        if k < 2:  # nothing to hold out: the product vote of the unimodal members
            prior = class_prior(dm.labels[rows], dm.class_names).double().log().numpy()
            weights = np.array([1.0 if n in senses else 0.0 for n in pool.names])
            pool.set_pool(weights, -(len(senses) - 1) * prior)
            return pool
        # the unimodal members' out-of-fold probabilities: their selection's where it ran on
        # k > 1 folds, else fold nets' on k folds (stacking's cross-fit, its own folds knob)
        oof = stacking_features(Stacking("cross_fit", k, "full"), nets, senses)
        c = spec.num_classes
        held = {m: oof[:, j * c : (j + 1) * c] for j, m in enumerate(senses)}
        out = [held[m] for m in senses]
        for member in fusions.values():
            oof_member = torch.zeros(len(rows), c)
            for f, fold in enumerate(nets.folds(k, KNOB)):
                at = torch.from_numpy(np.searchsorted(rows, fold))
                rest = np.setdiff1d(rows, fold)
                model = member.inference(cfg, spec, nets, dm)
                self._train(cfg, member, model, dm, nets, senses, rest, seed=f + 1)
                oof_member[at] = self._probs(model, dm, fold, {m: p[at] for m, p in held.items()})
            out.append(oof_member)
            self._train(cfg, member, members[member.name], dm, nets, senses, rows, seed=0)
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

    def _train(self, cfg, member, model, dm, nets, senses, rows, seed: int) -> None:
        """``member``'s net in ``model`` trained on ``rows`` as its own strategy trains it."""
        try:
            loader = member.train_loader(cfg, dm, nets, senses, 1, rows=rows)
        except SplitError as e:
            raise StrategyError(f"strategy {self.name}: {e}") from None
        L.seed_everything(int(cfg.seed) * 1000 + seed, workers=True, verbose=False)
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
