"""A small MLP ensemble regressor: torch to fit, numpy (or the compiled kernel) to predict.

All members are trained together: each layer's weights are stacked (M, in, out) and one
`torch.baddbmm` evaluates every member on the whole batch, so an ensemble of 5 costs
about what one network does. Inputs and targets are standardized per fit (a local
controller sees a small region of the global feature space). After `fit` the weights
live as float64 numpy arrays (`weights_`, `biases_`): prediction needs no torch, and a
saved generator stores them as plain arrays.

The ensemble's disagreement (the members' standard deviation) is available per query
(`disagreement`), e.g. as an extra coverage signal.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin

from toil.errors import ConfigError

ACTIVATIONS = ("tanh", "relu")


def _activate(h, activation: str):
    return np.tanh(h) if activation == "tanh" else np.maximum(h, 0.0)


class MLPEnsemble(RegressorMixin, BaseEstimator):
    def __init__(self, n_members: int = 5, hidden: int = 32, depth: int = 2, activation: str = "tanh",
                 max_iter: int = 600, learning_rate: float = 0.01, weight_decay: float = 0.0,
                 random_state: int | None = 0):
        self.n_members = n_members
        self.hidden = hidden
        self.depth = depth
        self.activation = activation
        self.max_iter = max_iter
        self.learning_rate = learning_rate
        self.weight_decay = weight_decay
        self.random_state = random_state

    # -- fitting ----------------------------------------------------------------------------
    def _check_params(self):
        for key in ("n_members", "hidden", "depth", "max_iter"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ConfigError(f"learner.regressor.{key}", value, "expected an integer >= 1")
        if self.activation not in ACTIVATIONS:
            raise ConfigError("learner.regressor.activation", self.activation, f"expected one of {ACTIVATIONS}")
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ConfigError("learner.regressor.learning_rate", self.learning_rate, "expected a positive number")

    def fit(self, X, y):
        import torch

        # (no torch.set_num_threads here: in torch 2.13, going 2 -> 1 -> 2 threads makes every
        # later small op ~1000x slower; a caller that wants one thread sets it once)
        return self._fit(torch, X, y)

    def _fit(self, torch, X, y):
        self._check_params()
        X = np.asarray(X, dtype=float)
        y = np.asarray(y, dtype=float)
        self.n_outputs_ = 1 if y.ndim == 1 else y.shape[1]
        Y = y.reshape(len(y), -1)
        self.n_features_in_ = X.shape[1]
        self.x_mean_, self.x_scale_ = _standardizer(X)
        self.y_mean_, self.y_scale_ = _standardizer(Y)
        gen = torch.Generator().manual_seed(int(self.random_state or 0))
        sizes = [X.shape[1]] + [int(self.hidden)] * int(self.depth) + [Y.shape[1]]
        M = int(self.n_members)
        Ws, bs = [], []
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):  # Glorot-uniform, one draw per member
            bound = float(np.sqrt(6.0 / (fan_in + fan_out)))
            Ws.append(((torch.rand(M, fan_in, fan_out, generator=gen, dtype=torch.float64) * 2 - 1) * bound)
                      .requires_grad_())
            bs.append(torch.zeros(M, 1, fan_out, dtype=torch.float64, requires_grad=True))
        Xs = torch.from_numpy((X - self.x_mean_) / self.x_scale_).expand(M, -1, -1)
        Ys = torch.from_numpy((Y - self.y_mean_) / self.y_scale_).expand(M, -1, -1)
        opt = torch.optim.Adam(Ws + bs, lr=float(self.learning_rate), weight_decay=float(self.weight_decay))
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=int(self.max_iter), eta_min=0.0)
        act = torch.tanh if self.activation == "tanh" else torch.relu
        for _ in range(int(self.max_iter)):
            opt.zero_grad(set_to_none=True)
            h = Xs
            for W, b in zip(Ws[:-1], bs[:-1]):
                h = act(torch.baddbmm(b, h, W))
            out = torch.baddbmm(bs[-1], h, Ws[-1])
            # mean over rows and outputs, summed over members: each member's own gradient
            loss = ((out - Ys) ** 2).mean(dim=(1, 2)).sum()
            loss.backward()
            opt.step()
            sched.step()
        self.weights_ = [W.detach().numpy().copy() for W in Ws]
        self.biases_ = [b.detach().numpy()[:, 0, :].copy() for b in bs]
        self.train_loss_ = float(loss.detach()) / M  # last iteration's
        return self

    # -- prediction (numpy: no torch dispatch on the hot path) ------------------------------
    def predict_members(self, X) -> np.ndarray:
        """Every member's prediction: (M, B, n_outputs), in target units."""
        X = np.asarray(X, dtype=float)
        X = X[None] if X.ndim == 1 else X
        h = np.broadcast_to((X - self.x_mean_) / self.x_scale_, (len(self.weights_[0]),) + X.shape)
        for W, b in zip(self.weights_[:-1], self.biases_[:-1]):
            h = _activate(np.matmul(h, W) + b[:, None, :], self.activation)
        out = np.matmul(h, self.weights_[-1]) + self.biases_[-1][:, None, :]
        return out * self.y_scale_ + self.y_mean_

    def predict(self, X) -> np.ndarray:
        out = self.predict_members(X).mean(axis=0)
        return out[:, 0] if self.n_outputs_ == 1 else out

    def disagreement(self, X) -> np.ndarray:
        """Standard deviation of the members' predictions: (B, n_outputs)."""
        return self.predict_members(X).std(axis=0)

    # -- plain arrays, for saving and for the compiled kernel --------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = {"x_mean": self.x_mean_, "x_scale": self.x_scale_, "y_mean": self.y_mean_,
                  "y_scale": self.y_scale_}
        for i, (W, b) in enumerate(zip(self.weights_, self.biases_)):
            arrays[f"W{i}"], arrays[f"b{i}"] = W, b
        return arrays

    def set_arrays(self, arrays: dict[str, np.ndarray], n_outputs: int) -> "MLPEnsemble":
        n_layers = sum(1 for k in arrays if k.startswith("W"))
        self.weights_ = [np.asarray(arrays[f"W{i}"], float) for i in range(n_layers)]
        self.biases_ = [np.asarray(arrays[f"b{i}"], float) for i in range(n_layers)]
        self.x_mean_, self.x_scale_ = np.asarray(arrays["x_mean"], float), np.asarray(arrays["x_scale"], float)
        self.y_mean_, self.y_scale_ = np.asarray(arrays["y_mean"], float), np.asarray(arrays["y_scale"], float)
        self.n_outputs_ = int(n_outputs)
        self.n_features_in_ = len(self.x_mean_)
        return self


def _standardizer(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    scale = A.std(axis=0)
    return A.mean(axis=0), np.where(scale > 1e-12, scale, 1.0)
