"""A small MLP ensemble regressor: torch to fit, numpy (or the compiled kernel) to predict.

All members are trained together: each layer's weights are stacked (M, in, out) and one
`torch.baddbmm` evaluates every member on the whole batch, so an ensemble of 5 costs
about what one network does. Inputs and targets are standardized per fit (a local
controller sees a small region of the global feature space). After `fit` the weights
live as float64 numpy arrays (`weights_`, `biases_`): prediction needs no torch, and a
saved generator stores them as plain arrays.

Sobolev training (`fit(X, y, jacobian=J, directions=D)`): besides the values, each member
fits the targets' derivatives at the training rows, J[i] = dy/dz at row i along the
row-space directions D[i] (one column per z). A local controller fit this way
(`learner.fit_on=sobolev`) learns its plan's TVLQR law: at every knot the control
[u, dt] and its Jacobian -K_j with respect to the state (and observed parameter)
deviation. The members' Jacobians are carried forward through the layers with the
values (forward mode), so one backward pass trains both.

Fitting runs on `device` (cpu, or cuda where torch sees one), in float64 with the same
seeded initial weights on either, so the two agree to rounding. On the CPU it runs on
`n_threads` torch threads (default 1, set once per process: these are tiny ops, and two
threads on a busy 2-core machine make them about 30x slower).

The ensemble's disagreement (the members' standard deviation) is available per query
(`disagreement`). It is not the coverage test of `detector=ensemble`: members standardized per
plan and extrapolating by their initial weights disagree at plan-dependent rates, which failed on
a domain (docs/neural.md); `toil.detectors.EnsembleDisagreement` has members of its own.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin

from toil.errors import ConfigError

ACTIVATIONS = ("tanh", "relu")


def _activate(h, activation: str):
    return np.tanh(h) if activation == "tanh" else np.maximum(h, 0.0)


def torch_device(torch, device: str, key: str = "learner.device"):
    """The torch device for `device` ('cpu', 'cuda', 'cuda:N'), or a ConfigError naming why not."""
    text = str(device)
    if text == "cpu":
        return torch.device("cpu")
    if text == "cuda" or text.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ConfigError(key, device, "CUDA is not available here (torch.cuda.is_available() is False); "
                                           "use cpu")
        try:
            dev = torch.device(text)
        except RuntimeError as exc:
            raise ConfigError(key, device, str(exc))
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(key, device, f"only {torch.cuda.device_count()} CUDA device(s) here")
        return dev
    raise ConfigError(key, device, "expected cpu, cuda or cuda:N")


class MLPEnsemble(RegressorMixin, BaseEstimator):
    def __init__(self, n_members: int = 5, hidden: int = 32, depth: int = 2, activation: str = "tanh",
                 max_iter: int = 600, learning_rate: float = 0.01, weight_decay: float = 0.0,
                 random_state: int | None = 0, jacobian_weight: float = 1.0, refit_output: bool = False,
                 ignore_constant: bool = True, device: str = "cpu", n_threads: int | None = 1):
        self.n_members = n_members
        self.hidden = hidden
        self.depth = depth
        self.activation = activation
        self.max_iter = max_iter
        self.learning_rate = learning_rate
        self.weight_decay = weight_decay
        self.random_state = random_state
        self.jacobian_weight = jacobian_weight
        self.refit_output = refit_output
        self.ignore_constant = ignore_constant
        self.device = device
        self.n_threads = n_threads

    # -- fitting ----------------------------------------------------------------------------
    def _check_params(self):
        for key in ("n_members", "hidden", "depth", "max_iter"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ConfigError(f"learner.regressor.{key}", value, "expected an integer >= 1")
        if self.activation not in ACTIVATIONS:
            raise ConfigError("learner.regressor.activation", self.activation, f"expected one of {ACTIVATIONS}")
        for key, positive in (("learning_rate", True), ("jacobian_weight", False), ("weight_decay", False)):
            value = getattr(self, key)
            ok = isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and np.isfinite(value)
            if not ok or value < 0 or (positive and value == 0):
                raise ConfigError(f"learner.regressor.{key}", value,
                                  "expected a positive number" if positive else "expected a number >= 0")
        n = self.n_threads
        if n is not None and (isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1):
            raise ConfigError("learner.regressor.n_threads", n, "expected an integer >= 1 or null")

    def fit(self, X, y, jacobian=None, directions=None):
        """Fit every member to (X, y); with `jacobian` (N, n_outputs, p) also to dy/dz at each
        row, z moving the row along `directions` (N, n_features, p; default the identity)."""
        import torch

        self._check_params()
        device = torch_device(torch, self.device)
        if device.type == "cpu" and self.n_threads is not None and torch.get_num_threads() != int(self.n_threads):
            torch.set_num_threads(int(self.n_threads))  # once per process: see the module docstring
        return self._fit(torch, device, X, y, jacobian, directions)

    def _fit(self, torch, device, X, y, jacobian, directions):
        X = np.asarray(X, dtype=float)
        y = np.asarray(y, dtype=float)
        self.n_outputs_ = 1 if y.ndim == 1 else y.shape[1]
        Y = y.reshape(len(y), -1)
        self.n_features_in_ = X.shape[1]
        self.x_mean_, self.x_scale_ = _standardizer(X)
        self.y_mean_, self.y_scale_ = _standardizer(Y)
        J = D = None
        if jacobian is not None:
            J = np.asarray(jacobian, dtype=float).reshape(len(X), Y.shape[1], -1)  # (N, n_out, p)
            D = (np.broadcast_to(np.eye(X.shape[1]), (len(X), X.shape[1], X.shape[1])) if directions is None
                 else np.asarray(directions, dtype=float).reshape(len(X), X.shape[1], -1))  # (N, d, p)
        # a column constant over the rows, which no slope target asks about, tells the fit nothing:
        # with `ignore_constant` the members ignore it (zero input weights), as a forest does,
        # instead of keeping the random initial weights on it (a condition constant along a plan,
        # queried at another one); `ignore_constant=False` keeps them
        inert = (X.std(axis=0) <= 1e-12) & bool(self.ignore_constant)
        if J is not None:  # a column some direction with a nonzero slope target moves
            asked = np.any(np.abs(J) > 0, axis=1)  # (N, p)
            inert &= ~np.any((np.abs(D) > 0) & asked[:, None, :], axis=(0, 2))
        gen = torch.Generator().manual_seed(int(self.random_state or 0))
        sizes = [X.shape[1]] + [int(self.hidden)] * int(self.depth) + [Y.shape[1]]
        M = int(self.n_members)
        Ws, bs = [], []
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):  # Glorot-uniform, one draw per member (on the CPU)
            bound = float(np.sqrt(6.0 / (fan_in + fan_out)))
            W = (torch.rand(M, fan_in, fan_out, generator=gen, dtype=torch.float64) * 2 - 1) * bound
            Ws.append(W.to(device).requires_grad_())
            bs.append(torch.zeros(M, 1, fan_out, dtype=torch.float64, device=device, requires_grad=True))
        as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=float)).to(device)  # noqa: E731
        in_mask = as_t((~inert).astype(float))[None, :, None]  # (1, d, 1) on the first layer's weights
        Xs = as_t((X - self.x_mean_) / self.x_scale_).expand(M, -1, -1)
        Ys = as_t((Y - self.y_mean_) / self.y_scale_).expand(M, -1, -1)
        tangents = targets = None
        if J is not None:
            # in the standardized units the members see: d x_std = D / x_scale, d y_std = dy / y_scale
            tangents = as_t(np.swapaxes(D / self.x_scale_[None, :, None], 1, 2))[None]  # (1, N, p, d)
            targets = as_t(np.swapaxes(J / self.y_scale_[None, :, None], 1, 2))[None]  # (1, N, p, n_out)
            # relative: each output's slope error over its mean squared target slope (the laws'
            # slopes in standardized units span orders of magnitude from plan to plan)
            j_norm = (targets ** 2).mean(dim=(0, 1, 2))
            j_norm = torch.where(j_norm > 1e-12, j_norm, torch.ones_like(j_norm))  # a zero target: absolute
        opt = torch.optim.Adam(Ws + bs, lr=float(self.learning_rate), weight_decay=float(self.weight_decay))
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=int(self.max_iter), eta_min=0.0)
        tanh = self.activation == "tanh"
        lam = float(self.jacobian_weight)
        for _ in range(int(self.max_iter)):
            opt.zero_grad(set_to_none=True)
            h, T = Xs, tangents
            for i, (W, b) in enumerate(zip(Ws[:-1], bs[:-1])):
                W = W * in_mask if i == 0 else W
                a = torch.baddbmm(b, h, W)
                h = torch.tanh(a) if tanh else torch.relu(a)
                if T is not None:  # forward mode: the tangent of every row along every direction
                    slope = 1.0 - h * h if tanh else (a > 0).to(a.dtype)
                    T = torch.matmul(T, W[:, None]) * slope[:, :, None, :]
            out = torch.baddbmm(bs[-1], h, Ws[-1])
            # mean over rows and outputs, summed over members: each member's own gradient
            loss = ((out - Ys) ** 2).mean(dim=(1, 2)).sum()
            if T is not None and lam > 0:
                slope_error = (torch.matmul(T, Ws[-1][:, None]) - targets) ** 2 / j_norm
                loss = loss + lam * slope_error.mean(dim=(1, 2, 3)).sum()
            loss.backward()
            opt.step()
            sched.step()
        self.weights_ = [(W * in_mask if i == 0 else W).detach().cpu().numpy().copy() for i, W in enumerate(Ws)]
        self.biases_ = [b.detach().cpu().numpy()[:, 0, :].copy() for b in bs]
        self.train_loss_ = float(loss.detach()) / M  # last iteration's
        if self.refit_output and self.depth >= 1:
            Xn = (X - self.x_mean_) / self.x_scale_
            Tn = None if tangents is None else tangents[0].cpu().numpy()
            Jn = None if targets is None else targets[0].cpu().numpy()
            self._refit_output_layer(Xn, (Y - self.y_mean_) / self.y_scale_, Tn, Jn, lam)
        return self

    def _refit_output_layer(self, Xn, Yn, Tn, Jn, lam, ridge: float = 1e-6):
        """Each member's output layer by linear least squares, the hidden layers as trained.

        The output is linear in that layer, so this is exact and cheap: the values at the rows
        are met exactly (where the rows' hidden features are linearly independent: at most
        `hidden` + 1 rows; otherwise in least squares), and within the layers that meet them,
        the Jacobian targets are fit in least squares, with a small ridge towards the trained
        layer. So a controller reproduces its own plan at the knots as the nominal does."""
        N, n_out = Yn.shape
        for m in range(len(self.weights_[0])):
            h, T = Xn, Tn
            for W, b in zip(self.weights_[:-1], self.biases_[:-1]):
                a = h @ W[m] + b[m]
                h = _activate(a, self.activation)
                if T is not None:
                    slope = 1.0 - h * h if self.activation == "tanh" else (a > 0).astype(float)
                    T = (T @ W[m]) * slope[:, None, :]
            H = h.shape[1]
            A = np.hstack([h, np.ones((N, 1))])  # values: A theta = Yn
            theta0 = np.vstack([self.weights_[-1][m], self.biases_[-1][m][None]])
            _, sv, Vt = np.linalg.svd(A, full_matrices=True)
            rank = int((sv > sv[0] * 1e-10).sum()) if len(sv) else 0
            if rank < N:  # more rows than the layer can meet exactly: least squares, values first
                rows, rhs = [A], [Yn]
                if T is not None and lam > 0:
                    w = np.sqrt(lam / T.shape[1]) * 1e-3
                    rows.append(w * np.hstack([T.reshape(-1, H), np.zeros((len(T) * T.shape[1], 1))]))
                    rhs.append(w * Jn.reshape(-1, n_out))
                rows.append(np.sqrt(ridge) * np.eye(H + 1))
                rhs.append(np.sqrt(ridge) * theta0)
                theta = np.linalg.lstsq(np.vstack(rows), np.vstack(rhs), rcond=None)[0]
            else:
                theta_p = np.linalg.lstsq(A, Yn, rcond=None)[0]  # the least-norm exact solution
                Z = Vt[rank:].T  # the layers that change no value at the rows
                rows, rhs = [np.sqrt(ridge) * Z], [np.sqrt(ridge) * (theta0 - theta_p)]
                if T is not None and lam > 0:
                    B = np.hstack([T.reshape(-1, H), np.zeros((len(T) * T.shape[1], 1))])
                    rows.insert(0, B @ Z)
                    rhs.insert(0, Jn.reshape(-1, n_out) - B @ theta_p)
                phi = np.linalg.lstsq(np.vstack(rows), np.vstack(rhs), rcond=None)[0]
                theta = theta_p + Z @ phi
            self.weights_[-1][m], self.biases_[-1][m] = theta[:H], theta[H]

    def jacobian(self, X) -> np.ndarray:
        """d predict / d X at each row: (B, n_outputs, n_features), the members' mean (numpy)."""
        X = np.asarray(X, dtype=float)
        X = X[None] if X.ndim == 1 else X
        M = len(self.weights_[0])
        h = np.broadcast_to((X - self.x_mean_) / self.x_scale_, (M,) + X.shape)
        T = np.broadcast_to(np.diag(1.0 / self.x_scale_), (M, len(X)) + (X.shape[1],) * 2)  # (M, B, d_in, d)
        for W, b in zip(self.weights_[:-1], self.biases_[:-1]):
            a = np.matmul(h, W) + b[:, None, :]
            h = _activate(a, self.activation)
            slope = 1.0 - h * h if self.activation == "tanh" else (a > 0).astype(float)
            T = np.matmul(T, W[:, None]) * slope[:, :, None, :]
        J = np.matmul(T, self.weights_[-1][:, None]) * self.y_scale_  # (M, B, d_in, n_out)
        return np.swapaxes(J.mean(axis=0), 1, 2)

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


def sobolev_targets(domain, trajectory, scaler, gains, feedback_params=(), eps: float = 1e-6,
                    along_track: bool = False) -> dict:
    """What `fit_on=sobolev` fits besides [u, dt] at the knots: the TVLQR law's Jacobian.

    The law is w = w_j - K_j z, z = [state_difference(x, x_j), condition - condition*] (the
    observed-parameter part when `feedback_params`). A regressor sees feature rows, so the
    derivative is asked along the row-space direction each z column moves the row in,
    F_j[:, i] = d row / d z_i at the knot (central differences of the domain's features and
    the scaler; exact for features [state, condition]), normalized to unit length:
    directions F_j[:, i] / |F_j[:, i]| and targets -K_j[:, i] / |F_j[:, i]|, i.e. the law's
    slope per unit of standardized feature. A z column the features do not move is dropped
    (zero direction and target).

    The derivative along the plan itself is left to the values (`along_track=False`): the law
    says how to correct a state that is ahead of or behind the plan (a duration that is
    shorter or longer), but along the plan the controls change as the knots say, and the two
    disagree (a plan of equal durations has no duration slope, its law a large one). So the
    targets are taken in the complement of the plan's tangent at the knot (central differences
    of the knot states, in the normalized coordinates). Returns fit keywords
    {"jacobian", "directions"}.
    """
    t = trajectory
    N, dx = t.horizon, t.states.shape[1]
    condition = np.asarray(t.condition, float)
    n_fb = len(feedback_params)
    if gains is None:
        gains = np.zeros((N, t.controls.shape[1] + 1, dx + n_fb))
    jac, dirs = [], []
    for j in range(N):
        x = np.asarray(t.states[j], float)
        z0 = np.concatenate([x, condition[:n_fb]])
        F = np.empty((len(scaler.mean_), dx + n_fb))
        for i in range(dx + n_fb):
            h = eps * max(1.0, abs(z0[i]))
            rows = []
            for sign in (1.0, -1.0):
                z = z0.copy()
                z[i] += sign * h
                c = condition.copy()
                c[:n_fb] = z[dx:]
                rows.append(scaler.transform(domain.features(z[None, :dx], c))[0])
            F[:, i] = (rows[0] - rows[1]) / (2 * h)
        norm = np.linalg.norm(F, axis=0)
        keep = norm > 1e-12
        scale = np.where(keep, 1.0 / np.where(keep, norm, 1.0), 0.0)
        D, G = F * scale, -np.asarray(gains[j], float) * scale
        if not along_track and N > 1:
            lo, hi = max(j - 1, 0), min(j + 1, t.n_knots - 1)
            tangent = np.concatenate([domain.state_difference(t.states[hi], t.states[lo]), np.zeros(n_fb)]) * norm
            if np.linalg.norm(tangent) > 1e-12:  # an orthonormal basis of its complement
                basis = np.linalg.svd(tangent[None] / np.linalg.norm(tangent))[2][1:].T  # (p, p - 1)
                D, G = D @ basis, G @ basis
        dirs.append(D)
        jac.append(G)
    return {"jacobian": np.array(jac), "directions": np.array(dirs)}
