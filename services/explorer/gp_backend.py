"""The presence map's GP and EI search: bayes_opt 3.x over scikit-learn (presence_map.PresenceMap).

A module of its own because bayes_opt, sklearn and scipy.stats take about 3 s of CPU to import: the
explorer's runner imports it when an exploration starts, not at start-up (a graph that never explores
pays nothing), and PresenceMap when it first updates.
"""
from __future__ import annotations

import numpy as np
from bayes_opt import BayesianOptimization, acquisition
from bayes_opt.parameter import FloatParameter
from scipy.linalg import solve_triangular
from scipy.spatial.distance import cdist
from scipy.special import ndtr
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Product, Sum, WhiteKernel


def optimizer(c, bounds, random_state: int) -> BayesianOptimization:
    """A fresh optimiser with the map's fixed kernel C * RBF + White (c: presence_map.MapConfig)."""
    (xmin, xmax), (ymin, ymax) = bounds
    bo = BayesianOptimization(
        f=None, pbounds={"x": (xmin, xmax), "y": (ymin, ymax)},
        acquisition_function=LeanExpectedImprovement(xi=c.xi),
        allow_duplicate_points=True, random_state=random_state, verbose=0)
    kernel = (ConstantKernel(c.signal_var, constant_value_bounds="fixed")
              * RBF(c.length_scale_m, length_scale_bounds="fixed")
              + WhiteKernel(c.noise_var, noise_level_bounds="fixed"))
    bo.set_gp_params(kernel=kernel, alpha=1e-8, normalize_y=False, optimizer=None)
    if type(bo._gp) is GaussianProcessRegressor:
        bo._gp = LeanGPR(**bo._gp.get_params(deep=False))
        # bayes_opt wraps the kernel in its parameters' kernel_transform: the identity (values
        # unchanged) when every parameter is a float, as x and y are here
        configs = getattr(getattr(bo, "_space", None), "_params_config", None) or {}
        bo._gp.identity_transform = bool(configs) and all(type(p) is FloatParameter for p in configs.values())
    return bo


_NORM_PDF_C = np.sqrt(2 * np.pi)       # as scipy.stats' _norm_pdf


def expected_improvement(mean, std, y_max: float, xi: float):
    """Eq. S10, as bayes_opt's ExpectedImprovement computes it: a * Phi(z) + std * phi(z), a = mean -
    y_max - xi, z = a / std, with Phi and phi the floats scipy.stats' norm gives (ndtr, and
    exp(-z^2 / 2) / sqrt(2 pi)) without its distribution machinery."""
    a = mean - y_max - xi
    z = a / std
    return a * ndtr(z) + std * (np.exp(-z ** 2 / 2.0) / _NORM_PDF_C)


class LeanExpectedImprovement(acquisition.ExpectedImprovement):
    """bayes_opt's expected improvement, with the standard normal's cdf and pdf as scipy.stats
    computes them (ndtr; exp(-z^2 / 2) / sqrt(2 pi)) but without its distribution machinery. The
    L-BFGS-B search calls it one point at a time; norm.cdf + norm.pdf cost ~100-280 us per call
    there, against ~6 us. Same floats (test_explorer_map compares the two)."""

    def base_acq(self, mean, std):
        if self.y_max is None:
            return super().base_acq(mean, std)     # bayes_opt's own error
        return expected_improvement(mean, std, self.y_max, self.xi)


class LeanGPR(GaussianProcessRegressor):
    """sklearn's GP with the posterior mean / std computed as sklearn 1.9 does, minus its input
    validation when the input is already a finite float64 (n, d) array: EI's L-BFGS-B in
    bayes_opt's suggest() predicts one point at a time, and validation (check_array and its
    dataframe probes) was two thirds of each 0.6 ms call. Same operations, same floats
    (test_explorer_map compares it with sklearn's predict); anything else goes to sklearn."""

    def predict(self, X, return_std=False, return_cov=False):
        if (return_cov or not isinstance(X, np.ndarray) or X.dtype != np.float64 or X.ndim != 2
                or not hasattr(self, "X_train_") or X.shape[1] != getattr(self, "n_features_in_", -1)
                or not np.isfinite(X).all()):
            return super().predict(X, return_std=return_std, return_cov=return_cov)
        lean = self._lean_parts()
        if lean is None:
            k_trans = self.kernel_(X, self.X_train_)
        else:   # C * RBF + White of (X, X_train_), sklearn's operations in its order
            c, scale, train_scaled = lean
            k_trans = (np.full((X.shape[0], train_scaled.shape[0]), c.constant_value,
                               dtype=np.array(c.constant_value).dtype)
                       * np.exp(-0.5 * cdist(X / scale, train_scaled, metric="sqeuclidean"))
                       + np.zeros((X.shape[0], train_scaled.shape[0])))
        y_mean = k_trans @ self.alpha_
        y_mean = self._y_train_std * y_mean + self._y_train_mean
        if y_mean.ndim > 1 and y_mean.shape[1] == 1:
            y_mean = np.squeeze(y_mean, axis=1)
        if not return_std:
            return y_mean
        v = solve_triangular(self.L_, k_trans.T, lower=True, check_finite=False)
        y_var = self.kernel_.diag(X).copy()
        y_var -= np.einsum("ij,ji->i", v.T, v)
        y_var[y_var < 0] = 0.0
        y_var = np.outer(y_var, self._y_train_std ** 2).reshape(*y_var.shape, -1)
        if y_var.shape[1] == 1:
            y_var = np.squeeze(y_var, axis=1)
        return y_mean, np.sqrt(y_var)

    def _lean_parts(self):
        """(ConstantKernel, length scale, X_train_ / length scale) when kernel_ is exactly
        C * RBF(isotropic) + White, else None; worked out once per fit (a fit makes a new kernel_ and
        X_train_), where sklearn divides the training points again on every call (one point per
        call in EI's search)."""
        k = self.kernel_
        cached = getattr(self, "_lean_cache", None)
        if cached is not None and cached[0] is k and cached[1] is self.X_train_:
            return cached[2]
        parts = None
        if (isinstance(k, Sum) and (type(k) is Sum or getattr(self, "identity_transform", False))
                and type(k.k1) is Product and type(k.k1.k1) is ConstantKernel
                and type(k.k1.k2) is RBF and type(k.k2) is WhiteKernel and np.ndim(k.k1.k2.length_scale) == 0):
            scale = np.squeeze(k.k1.k2.length_scale).astype(float)      # as sklearn's _check_length_scale
            parts = (k.k1.k1, scale, self.X_train_ / scale)
        self._lean_cache = (k, self.X_train_, parts)
        return parts


def register_all(bo: BayesianOptimization, pts: np.ndarray, y: np.ndarray) -> None:
    """bo.register of every (point, target), in order. bayes_opt 3.x registers one point at a
    time, listing all points for its logger and formatting an out-of-bounds warning (the free
    margin's zeros) each time: O(n^2), 60 % of an update with 300 zeros. Its TargetSpace is filled
    the same way here (the points, targets and duplicate cache it would hold: test_explorer_map
    checks the two agree); anything unexpected falls back to register()."""
    space = getattr(bo, "_space", None)
    try:
        from bayes_opt.target_space import _hashable
        fast = (space is not None and len(space) == 0 and list(space.keys) == ["x", "y"]
                and getattr(space, "_constraint", True) is None
                and all(hasattr(space, a) for a in ("_params", "_target", "_cache", "n_duplicate_points")))
    except ImportError:
        fast = False
    if not fast:
        for (px, py), t in zip(pts, y):
            bo.register(params={"x": px, "y": py}, target=float(t))
        return
    x = np.asarray(pts, dtype=float).reshape(-1, 2)
    cache = dict(space._cache)
    dup = 0
    for row, t in zip(x, y):
        key = _hashable(row)
        dup += key in cache
        cache[key] = float(t)
    space._params = np.concatenate([space._params, x])
    space._target = np.concatenate([space._target, np.asarray(y, dtype=float)])
    space._cache = cache
    space.n_duplicate_points += dup
