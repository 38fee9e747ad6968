"""Meta-learned conditional normalised maximum likelihood (meta-NML), as OUTPACE uses it.

CNML gives a query ``x`` the probability ``p(y | x) = p_y / (p_0 + p_1)``, where ``p_y`` is the
likelihood of label ``y`` under a classifier retrained on the data plus ``(x, y)``: a query far
from the data can be fitted with either label and gets ``p`` near 0.5, which is what makes
the classifier uncertainty-aware. Retraining per query is too slow, so meta-NML (Li et al.,
2021) meta-trains the classifier with second-order MAML so that ``inner_steps`` gradient
steps on a support batch plus the weighted query replace the retraining. Queries are
vectorised with ``torch.func``.
"""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.func import functional_call, grad, vmap

from pidcrl.mazes import MazeSpec
from pidcrl.networks import GoalConditionedMLP, position_scaler

__all__ = ["MetaNMLClassifier"]


class MetaNMLClassifier:
    """``p(final goal | s)`` by meta-NML.

    Args:
        spec: the maze (inputs are normalised by its goal bounds).

    Keyword Args:
        hidden: hidden widths (the reference uses 2048 x 2; that is tens of CPU minutes per
            epoch, hence the small default).
        epochs: meta-training steps per :meth:`fit`.
        inner_lr: step size of the adaptation.
        inner_steps: adaptation steps per query.
        query_weight: weight of the query in the adaptation loss.
        support_size: data points in each adaptation batch.
        meta_batch: queries per meta-training step.
        lr: meta-optimiser learning rate.
        generator: random generator.
    """

    def __init__(self, spec: MazeSpec, *, hidden=(64, 64), epochs: int = 20, inner_lr: float = 0.1,
                 inner_steps: int = 1, query_weight: float = 1.0, support_size: int = 64, meta_batch: int = 32,
                 lr: float = 1e-3, generator: torch.Generator | None = None):
        self.net = GoalConditionedMLP(scalers=[position_scaler(spec)], in_features=[2], out_features=1, hidden=hidden)
        self.params = {k: v.detach().clone().requires_grad_(True) for k, v in self.net.named_parameters()}
        self.optim = torch.optim.Adam(self.params.values(), lr=lr)
        self.epochs, self.inner_lr, self.inner_steps = epochs, inner_lr, inner_steps
        self.query_weight, self.support_size, self.meta_batch = query_weight, support_size, meta_batch
        self.generator = generator or torch.Generator().manual_seed(0)
        self.x = self.y = None

    # ------------------------------------------------------------ helpers
    def _logit(self, params, x):
        return functional_call(self.net, params, (x,)).squeeze(-1)

    def _loss(self, params, x, y):
        return nn.functional.binary_cross_entropy_with_logits(self._logit(params, x), y)

    def _adapt(self, params, sx, sy, qx, qy):
        """``inner_steps`` gradient steps on the support batch plus the weighted query."""

        def inner(p):
            return self._loss(p, sx, sy) + self.query_weight * self._loss(p, qx[None], qy[None])

        for _ in range(self.inner_steps):
            g = grad(inner)(params)
            params = {k: params[k] - self.inner_lr * g[k] for k in params}
        return params

    def _support(self):
        idx = torch.randint(len(self.x), (self.support_size,), generator=self.generator)
        return self.x[idx], self.y[idx]

    # ---------------------------------------------------------------- API
    def fit(self, positives: torch.Tensor, negatives: torch.Tensor) -> "MetaNMLClassifier":
        """Meta-trains on positives (label 1) and negatives (label 0) for ``epochs`` steps."""
        self.x = torch.cat([positives, negatives]).float()
        self.y = torch.cat([torch.ones(len(positives)), torch.zeros(len(negatives))])
        for _ in range(self.epochs):
            sx, sy = self._support()
            qi = torch.randint(len(self.x), (self.meta_batch,), generator=self.generator)
            qx = self.x[qi].repeat(2, 1)
            qy = torch.cat([torch.zeros(self.meta_batch), torch.ones(self.meta_batch)])

            def outer(qx1, qy1):
                adapted = self._adapt(self.params, sx, sy, qx1, qy1)
                return self._loss(adapted, qx1[None], qy1[None]) + self._loss(adapted, sx, sy)

            loss = vmap(outer)(qx, qy).mean()  # second order: grads flow through the adaptation
            self.optim.zero_grad()
            loss.backward()
            self.optim.step()
        return self

    def prob(self, states: torch.Tensor) -> torch.Tensor:
        """``p_NML(final goal | s) = p_1 / (p_0 + p_1)`` for states ``[N, 2]``."""
        sx, sy = self._support()
        params = {k: v.detach() for k, v in self.params.items()}

        def label_likelihood(x, y):
            adapted = self._adapt(params, sx, sy, x, y)
            p1 = torch.sigmoid(self._logit(adapted, x[None]))[0]
            return torch.where(y > 0.5, p1, 1 - p1)

        x = states.float()
        p0 = vmap(label_likelihood)(x, torch.zeros(len(x)))
        p1 = vmap(label_likelihood)(x, torch.ones(len(x)))
        return (p1 / (p0 + p1).clamp_min(1e-12)).detach()

    # ---------------------------------------------------------- checkpoint
    def state_dict(self) -> dict:
        """What carries over from one :meth:`fit` to the next: the meta-trained parameters and
        the meta-optimiser's state (copies; the data is refitted at every call)."""
        return {"params": {k: v.detach().clone() for k, v in self.params.items()},
                "optim": copy.deepcopy(self.optim.state_dict())}

    def load_state_dict(self, state: dict) -> None:
        """Restores :meth:`state_dict` in place (the optimiser keeps following :attr:`params`)."""
        with torch.no_grad():
            for k, v in state["params"].items():
                self.params[k].copy_(v)
        self.optim.load_state_dict(copy.deepcopy(state["optim"]))
