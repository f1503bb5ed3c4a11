"""Gaussian-process engines of the GRAINS detector: the sklearn reference and an exact fast engine.

Both engines implement the same model (paper text S5, plus a constant mean-level term):

    y(t) = f(t) + eps,   f ~ GP(0, s2 * ExpSineSquared(l, T) + c2),   eps ~ N(0, sn2)

on a centred window (y minus its mean; t minus the window's mid time -- the kernel is stationary, so
the shift changes nothing but the conditioning). `predict` returns the mean and the standard
deviation of a new *observation* (noise included), as sklearn does when a WhiteKernel is part of the
kernel; that is the spread a z-score of a raw force reading must be measured against.

Fast engine. The periodic kernel has an exact Fourier expansion
    s2 exp(-2 sin^2(pi tau/T) / l^2) = s2 [ive(0, a) + 2 sum_k ive(k, a) cos(2 pi k tau/T)],  a = 1/l^2
(ive = exponentially scaled modified Bessel function, the weights sum to 1), so the GP is a Bayesian
linear model on the features 1, cos(2 pi k t/T), sin(2 pi k t/T), k = 1..K, with prior weight
variances s2*ive(0,a) + c2 (constant feature, the c2 term folded in) and 2 s2 ive(k, a). K is the
smallest order whose dropped weights sum to <= `tail_tol` (1e-13): the kernel is then reproduced to
an absolute error <= tail_tol * s2 at every lag, far below what a 1e-6 posterior match needs. Fitting
costs O(n D^2) (D = 2K+1) instead of O(n^3); the log marginal likelihood and its analytic gradient
over log(s2, l, T, sn2, c2) are maximised with L-BFGS-B, warm-started from the previous window.

Optional linear trend (drift of the force level): one more feature, t itself, with a fixed prior
slope variance trend_var (sklearn: ConstantKernel(trend_var) * DotProduct(sigma_0=0)); 0 = off.

Units: t in seconds, period_s in seconds, variances in N^2.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np

LOG_2PI = math.log(2.0 * math.pi)
# How far (in log T) the joint optimisation may move the period: after a cold scan, one grid step
# of the scan (the scan resolved the mode to that); from a warm start, 2 % (the period of a rake is
# fixed by its MV; a wrong warm period is caught by the detector's fit-quality guard, not here).
PERIOD_SCAN_BAND = 0.012
PERIOD_WARM_BAND = 0.02


def _one_blas_thread():
    """The fast engine's matrices are tiny (D <= ~160): BLAS threads only spin against each other
    (docs/detector.md, "Threads"), whatever the process set."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:            # sklearn brings threadpoolctl; without it, run as configured
        import contextlib
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


@dataclass(frozen=True)
class Hyper:
    """Kernel hyperparameters: s2 * ExpSineSquared(l, T) + c2 + White(sn2)."""
    signal_var: float     # s2, N^2
    length_scale: float   # l, dimensionless (sklearn ExpSineSquared length_scale)
    period_s: float       # T, seconds
    noise_var: float      # sn2, N^2
    const_var: float      # c2, N^2 (prior variance of the mean level)
    trend_var: float = 0.0  # N^2/s^2, prior variance of a linear-trend slope; 0 = no trend; never optimised

    def to_log(self) -> np.ndarray:
        """The five optimised parameters (trend_var is held fixed)."""
        return np.log([self.signal_var, self.length_scale, self.period_s, self.noise_var, self.const_var])

    @classmethod
    def from_log(cls, theta, trend_var: float = 0.0) -> "Hyper":
        v = np.exp(np.asarray(theta, dtype=float))
        return cls(*(float(x) for x in v), trend_var=float(trend_var))

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Hyper":
        return cls(**{k: float(d[k]) for k in ("signal_var", "length_scale", "period_s", "noise_var", "const_var")},
                   trend_var=float(d.get("trend_var", 0.0)))


@dataclass(frozen=True)
class HyperBounds:
    """Box bounds (linear units) for the optimiser; `clip` puts a warm start inside them."""
    signal_var: tuple[float, float]
    length_scale: tuple[float, float]
    period_s: tuple[float, float]
    noise_var: tuple[float, float]
    const_var: tuple[float, float]

    @classmethod
    def for_window(cls, y: np.ndarray, period_prior_s: float, period_tolerance: float = 0.3) -> "HyperBounds":
        """Bounds scaled to the window's variance; period within +-tolerance of the prior.

        The noise floor (1e-6 of the window variance, never below 1e-12 N^2) keeps sigma > 0 even
        on a perfectly clean trace, so z-scores stay finite. l >= 0.1 caps the number of harmonics
        (~80) and is sharper than anything a 62.5 Hz force trace resolves within one revolution.
        """
        v = max(float(np.var(y)), 1e-12)
        if not period_prior_s > 0:
            raise ValueError(f"period prior must be positive, got {period_prior_s}")
        tol = min(max(period_tolerance, 1e-3), 0.9)
        return cls(
            signal_var=(1e-6 * v, 1e2 * v),
            length_scale=(0.1, 10.0),
            period_s=(period_prior_s * (1 - tol), period_prior_s * (1 + tol)),
            noise_var=(max(1e-6 * v, 1e-12), 10.0 * v),
            const_var=(1e-6 * v, 1e2 * v),
        )

    def as_list(self) -> list[tuple[float, float]]:
        return [self.signal_var, self.length_scale, self.period_s, self.noise_var, self.const_var]

    def log_list(self) -> list[tuple[float, float]]:
        return [(math.log(lo), math.log(hi)) for lo, hi in self.as_list()]

    def clip(self, h: Hyper) -> Hyper:
        vals = h.to_log()
        out = [min(max(x, lo), hi) for x, (lo, hi) in zip(vals, self.log_list())]
        return Hyper.from_log(out, h.trend_var)


def phase_fold_residual(t: np.ndarray, y: np.ndarray, period_s: np.ndarray | float, bins: int) -> np.ndarray:
    """Residual variance of y around its seasonal (phase-binned) mean, for each trial period: the
    phase-dispersion statistic of Stellingwerf (1978), a cheap, model-free periodic baseline. Bin
    means cost one parameter each, so the residual sum is divided by n - bins (unbiased)."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    periods = np.atleast_1d(np.asarray(period_s, dtype=float))
    n = len(y)
    phase = np.mod(np.outer(1.0 / periods, t - t[0]), 1.0)                  # (P, n)
    idx = np.minimum((phase * bins).astype(np.int64), bins - 1) + bins * np.arange(len(periods))[:, None]
    cnt = np.bincount(idx.ravel(), minlength=bins * len(periods))
    s1 = np.bincount(idx.ravel(), weights=np.tile(y, len(periods)), minlength=bins * len(periods))
    s2 = float(y @ y)
    # residual sum of squares = sum y^2 - sum_b s1_b^2 / cnt_b
    with np.errstate(invalid="ignore", divide="ignore"):
        fit = np.where(cnt > 0, s1 * s1 / np.maximum(cnt, 1), 0.0).reshape(len(periods), bins).sum(axis=1)
    used = (cnt > 0).reshape(len(periods), bins).sum(axis=1)
    return (s2 - fit) / np.maximum(n - used, 1)


def fold_bins(period_samples: float) -> int:
    """Phase bins of the seasonal baseline: ~4 samples per bin (finer than the pattern's features at
    62.5 Hz and the length scales the GP fits), between 8 and 64 bins."""
    return int(min(max(round(period_samples / 4.0), 8), 64))


def scan_period_fold(t: np.ndarray, y: np.ndarray, lo_s: float, hi_s: float, points: int = 241) -> tuple[float, float]:
    """(period, residual variance) minimising the phase-fold residual over [lo, hi] (log grid).
    The grid is ~0.25 % apart: finer than the width of the period peak of a 2000-sample window
    (~T / cycles / harmonic, >= 0.5 %), so the global mode cannot fall between grid points."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float) - float(np.mean(y))
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    grid = np.exp(np.linspace(math.log(lo_s), math.log(hi_s), points))
    res = phase_fold_residual(t, y, grid, fold_bins(math.sqrt(lo_s * hi_s) / dt))
    i = int(np.argmin(res))
    return float(grid[i]), float(res[i])


def initial_hyper(y: np.ndarray, period_prior_s: float, bounds: HyperBounds, t: np.ndarray | None = None) -> Hyper:
    """Cold start. With the sample times t: period from the phase-fold scan over the allowed band and
    noise = the fold's residual variance (what a periodic mean does not explain); without t: the
    prior period and the noise from the robust spread of first differences. The rest of the
    variance is periodic signal."""
    y = np.asarray(y, dtype=float)
    v = max(float(np.var(y)), 1e-12)
    period = period_prior_s
    if t is not None and len(y) >= 20:
        period, noise = scan_period_fold(t, y, *bounds.period_s)
    else:
        d = np.diff(y)
        noise = (1.4826 * float(np.median(np.abs(d - np.median(d))))) ** 2 / 2.0 if len(d) else 0.5 * v
    noise = min(max(noise, 0.05 * v), 0.9 * v)
    return bounds.clip(Hyper(signal_var=max(v - noise, 0.1 * v), length_scale=1.0, period_s=period,
                             noise_var=noise, const_var=v))


class GPEngine(Protocol):
    """fit(t, y, init_hyper) -> fitted hyper; predict(t_new) -> (mean, std) of new observations."""
    name: str

    def fit(self, t: np.ndarray, y: np.ndarray, init_hyper: Hyper, *, bounds: HyperBounds | None = None,
            optimize: bool = True, scan_period: bool = False) -> Hyper: ...

    def predict(self, t_new: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def fourier_weights(length_scale: float, tail_tol: float = 1e-13) -> tuple[np.ndarray, np.ndarray, float]:
    """Weights w_k (k = 0..K) of exp(-2 sin^2(pi tau/T)/l^2) = sum_k w_k cos(2 pi k tau/T), their
    derivatives dw_k/da (a = 1/l^2), and the dropped tail sum_{k>K} w_k (<= tail_tol)."""
    from scipy.special import ive

    a = 1.0 / (length_scale * length_scale)
    # ive(k, a) ~ exp(-k^2/(2a)) for k << a and faster beyond: this k_max leaves < 1e-30 out.
    k_max = int(math.ceil(a + 12.0 * math.sqrt(a) + 40.0))
    iv = ive(np.arange(k_max + 2), a)
    w = iv[: k_max + 1].copy()
    w[1:] *= 2.0
    tails = np.concatenate([np.cumsum(w[::-1])[::-1][1:], [0.0]])   # tails[K] = sum_{k>K} w_k
    big_k = int(np.argmax(tails <= tail_tol))
    # d ive(k, a)/da = (ive(k-1, a) + ive(k+1, a))/2 - ive(k, a), with ive(-1) = ive(1)
    below = np.concatenate([[iv[1]], iv[: k_max]])
    div = 0.5 * (below + iv[1: k_max + 2]) - iv[: k_max + 1]
    div[1:] *= 2.0
    return w[: big_k + 1], div[: big_k + 1], float(tails[big_k])


class FourierPeriodicEngine:
    """Exact periodic-kernel GP as a Bayesian linear model on truncated Fourier features."""
    name = "fast"

    def __init__(self, tail_tol: float = 1e-13, maxiter: int = 60, scan_points: int = 61):
        self.tail_tol = tail_tol
        self.maxiter = maxiter
        self.scan_points = scan_points
        self.hyper_: Hyper | None = None
        self.lml_: float = float("nan")
        self.n_evals_: int = 0
        self.optimizer_ok_: bool = True
        self._state = None

    # -- model ------------------------------------------------------------------------------------
    def _features(self, t: np.ndarray, h: Hyper):
        w, dw, _ = fourier_weights(h.length_scale, self.tail_tol)
        big_k = len(w) - 1
        trend = [h.trend_var] if h.trend_var > 0 else []
        lam = np.concatenate([[h.signal_var * w[0] + h.const_var], h.signal_var * w[1:], h.signal_var * w[1:], trend])
        ang = np.outer(t, (2.0 * math.pi / h.period_s) * np.arange(1, big_k + 1))
        cos, sin = np.cos(ang), np.sin(ang)
        sq = np.sqrt(lam)
        phi = np.empty((len(t), len(lam)))
        phi[:, 0] = sq[0]
        phi[:, 1: big_k + 1] = cos * sq[1: big_k + 1]
        phi[:, big_k + 1: 2 * big_k + 1] = sin * sq[big_k + 1: 2 * big_k + 1]
        if trend:                  # linear trend feature t (window-centred seconds), last column
            phi[:, -1] = t * sq[-1]
        return phi, lam, w, dw, ang, cos, sin

    def log_marginal_likelihood(self, theta: np.ndarray, t: np.ndarray, y: np.ndarray,
                                grad: bool = True, trend_var: float = 0.0):
        """LML of centred (t, y) at log-hyper theta, and its gradient w.r.t. theta (if grad)."""
        return self._lml(Hyper.from_log(theta, trend_var), t, y, grad)

    def _lml(self, h: Hyper, t: np.ndarray, y: np.ndarray, grad: bool):
        from scipy.linalg import cho_solve, cholesky

        n = len(y)
        phi, lam, w, dw, ang, cos, sin = self._features(t, h)
        d = phi.shape[1]
        sn2 = h.noise_var
        gram = phi.T @ phi
        r = phi.T @ y
        amat = gram / sn2
        amat[np.diag_indices(d)] += 1.0
        chol = cholesky(amat, lower=True, check_finite=False)
        beta = cho_solve((chol, True), r, check_finite=False) / sn2
        y_kinv_y = (float(y @ y) - float(r @ beta)) / sn2
        logdet = n * math.log(sn2) + 2.0 * float(np.sum(np.log(np.diag(chol))))
        lml = -0.5 * y_kinv_y - 0.5 * logdet - 0.5 * n * LOG_2PI
        if not grad:
            return lml, (chol, beta, h)
        big_k = len(w) - 1
        ainv = cho_solve((chol, True), np.eye(d), check_finite=False)
        # For a parameter entering only the prior variances lam: dLML = 1/2 sum rho_d (beta_d^2 - 1 + Ainv_dd)
        q = beta * beta - 1.0 + np.diag(ainv)
        n_trend = d - (2 * big_k + 1)      # the fixed trend feature has no derivative
        lam_per = np.concatenate([[h.signal_var * w[0]], lam[1: 2 * big_k + 1], np.zeros(n_trend)])
        g_s2 = 0.5 * float(np.sum(q * lam_per / lam))
        g_c2 = 0.5 * float(q[0] * h.const_var / lam[0])
        a = 1.0 / (h.length_scale ** 2)
        dlam_l = h.signal_var * (-2.0 * a) * np.concatenate([[dw[0]], dw[1:], dw[1:], np.zeros(n_trend)])
        g_l = 0.5 * float(np.sum(q * dlam_l / lam))
        resid = y - phi @ beta
        g_sn2 = 0.5 * (float(resid @ resid) / sn2 - (n - d + float(np.trace(ainv))))
        # Period: the features move; dPhi/dlogT = [0, k theta sin, -k theta cos] * sqrt(lam)
        sq = np.sqrt(lam)
        dphi = np.zeros_like(phi)
        dphi[:, 1: big_k + 1] = sin * ang * sq[1: big_k + 1]
        dphi[:, big_k + 1: 2 * big_k + 1] = -cos * ang * sq[big_k + 1: 2 * big_k + 1]
        alpha = resid / sn2
        g_t = float((dphi.T @ alpha) @ beta) - float(np.sum((phi @ ainv) * dphi)) / sn2
        return lml, np.array([g_s2, g_l, g_t, g_sn2, g_c2])

    # -- GPEngine -----------------------------------------------------------------------------------
    def fit(self, t, y, init_hyper: Hyper, *, bounds: HyperBounds | None = None, optimize: bool = True,
            scan_period: bool = False) -> Hyper:
        with _one_blas_thread():
            return self._fit(t, y, init_hyper, bounds, optimize, scan_period)

    def _fit(self, t, y, init_hyper: Hyper, bounds: HyperBounds | None, optimize: bool, scan_period: bool) -> Hyper:
        from scipy.optimize import minimize

        t = np.asarray(t, dtype=float)
        y = np.asarray(y, dtype=float)
        self._t_ref = 0.5 * (t[0] + t[-1])
        self._y_mean = float(np.mean(y))
        tc, yc = t - self._t_ref, y - self._y_mean
        self.n_evals_ = 0
        self.optimizer_ok_ = True
        theta0 = init_hyper.to_log()
        h = init_hyper
        if optimize:
            if bounds is None:
                raise ValueError("optimize=True needs bounds")
            log_bounds = bounds.log_list()
            theta0 = np.array([min(max(x, lo), hi) for x, (lo, hi) in zip(theta0, log_bounds)])
            trend_var = init_hyper.trend_var

            def objective(theta):
                self.n_evals_ += 1
                try:
                    val, g = self.log_marginal_likelihood(theta, tc, yc, grad=True, trend_var=trend_var)
                except (np.linalg.LinAlgError, ValueError, FloatingPointError):
                    return 1e25, np.zeros_like(theta)
                if not (math.isfinite(val) and np.all(np.isfinite(g))):
                    return 1e25, np.zeros_like(theta)
                return -val, -g

            # The LML peak in T is ~T/(cycles x harmonic) wide (~1 % for a 2000-sample window) and
            # its gradient there is huge: a joint L-BFGS-B step from a point where the other
            # parameters are still off jumps out of the peak into the flat side lobes, where a
            # model with no periodic signal (all variance "noise") is a local optimum (the flat GP
            # means of the sim benches). So: the period mode is found by a scan (cold) or taken
            # from the previous fit (warm); the other four are fitted at that period; the joint
            # refinement may move T only within that mode.
            period_band = PERIOD_SCAN_BAND if scan_period else PERIOD_WARM_BAND
            try:
                if scan_period:
                    theta0 = self._scan_period(theta0, log_bounds[2], tc, yc, trend_var)
                    theta0 = self._fit_at_period(objective, theta0, log_bounds)
                t_lo, t_hi = log_bounds[2]
                narrowed = list(log_bounds)
                narrowed[2] = (max(t_lo, theta0[2] - period_band), min(t_hi, theta0[2] + period_band))
                res = minimize(objective, theta0, jac=True, method="L-BFGS-B", bounds=narrowed,
                               options={"maxiter": self.maxiter})
                f0, _ = objective(theta0)
                if np.all(np.isfinite(res.x)) and res.fun <= f0 and res.fun < 1e24:
                    h = Hyper.from_log(res.x, trend_var)
                else:
                    h, self.optimizer_ok_ = Hyper.from_log(theta0, trend_var), False
            except Exception:            # keep the warm start: a failed fit must never stop the rake
                h, self.optimizer_ok_ = Hyper.from_log(theta0, trend_var), False
        self.lml_, self._state = self._lml(h, tc, yc, grad=False)
        self.hyper_ = h
        return h

    def _fit_at_period(self, objective, theta0: np.ndarray, log_bounds) -> np.ndarray:
        """L-BFGS-B over (s2, l, sn2, c2) with the period held at theta0's."""
        from scipy.optimize import minimize

        free = [0, 1, 3, 4]

        def sub(x):
            theta = theta0.copy()
            theta[free] = x
            val, g = objective(theta)
            return val, g[free]

        res = minimize(sub, theta0[free], jac=True, method="L-BFGS-B", bounds=[log_bounds[i] for i in free],
                       options={"maxiter": self.maxiter})
        if not (np.all(np.isfinite(res.x)) and res.fun < 1e24):
            return theta0
        out = theta0.copy()
        out[free] = res.x
        return out

    def _scan_period(self, theta0, period_log_bounds, tc, yc, trend_var: float) -> np.ndarray:
        """Cold start only: the LML is multimodal in T (side lobes every ~T/cycles); take the best
        of a grid over the allowed band before the local optimiser runs."""
        lo, hi = period_log_bounds
        best_theta, best = theta0, -math.inf
        for log_t in np.concatenate([[theta0[2]], np.linspace(lo, hi, self.scan_points)]):
            theta = theta0.copy()
            theta[2] = log_t
            try:
                val, _ = self.log_marginal_likelihood(theta, tc, yc, grad=False, trend_var=trend_var)
            except (np.linalg.LinAlgError, ValueError):
                continue
            if val > best:
                best, best_theta = val, theta
        return best_theta

    def predict_mean(self, t_new) -> np.ndarray:
        """Posterior mean only (the fit-quality check on the training window)."""
        if self._state is None:
            raise RuntimeError("predict before fit")
        chol, beta, h = self._state
        phi, *_ = self._features(np.asarray(t_new, dtype=float) - self._t_ref, h)
        return phi @ beta + self._y_mean

    def predict(self, t_new) -> tuple[np.ndarray, np.ndarray]:
        from scipy.linalg import solve_triangular

        if self._state is None:
            raise RuntimeError("predict before fit")
        chol, beta, h = self._state
        phi, *_ = self._features(np.asarray(t_new, dtype=float) - self._t_ref, h)
        mean = phi @ beta + self._y_mean
        with _one_blas_thread():
            v = solve_triangular(chol, phi.T, lower=True, check_finite=False)
        var = np.sum(v * v, axis=0) + h.noise_var
        return mean, np.sqrt(var)


class SklearnEngine:
    """Reference: sklearn GaussianProcessRegressor with C*ExpSineSquared + C + White (alpha = 0),
    plus C*DotProduct(sigma_0=0) (fixed) when the hyper carries a trend."""
    name = "sklearn"

    def __init__(self, n_restarts_optimizer: int = 0):
        self.n_restarts_optimizer = n_restarts_optimizer
        self.hyper_: Hyper | None = None
        self.lml_: float = float("nan")
        self._gpr = None

    @staticmethod
    def _kernel(h: Hyper, bounds: HyperBounds | None):
        from sklearn.gaussian_process.kernels import ConstantKernel, DotProduct, ExpSineSquared, WhiteKernel

        b = bounds.as_list() if bounds is not None else ["fixed"] * 5
        kernel = (ConstantKernel(h.signal_var, b[0])
                  * ExpSineSquared(h.length_scale, h.period_s, length_scale_bounds=b[1], periodicity_bounds=b[2])
                  + ConstantKernel(h.const_var, b[4])
                  + WhiteKernel(h.noise_var, b[3]))
        if h.trend_var > 0:
            kernel = kernel + ConstantKernel(h.trend_var, "fixed") * DotProduct(sigma_0=0.0, sigma_0_bounds="fixed")
        return kernel

    def fit(self, t, y, init_hyper: Hyper, *, bounds: HyperBounds | None = None, optimize: bool = True,
            scan_period: bool = False) -> Hyper:
        """`scan_period` is ignored: the reference runs sklearn's own optimiser from init_hyper."""
        from sklearn.gaussian_process import GaussianProcessRegressor

        t = np.asarray(t, dtype=float)
        y = np.asarray(y, dtype=float)
        self._t_ref = 0.5 * (t[0] + t[-1])
        self._y_mean = float(np.mean(y))
        if optimize and bounds is not None:
            init_hyper = bounds.clip(init_hyper)
        kernel = self._kernel(init_hyper, bounds if optimize else None)
        gpr = GaussianProcessRegressor(kernel, alpha=0.0, optimizer="fmin_l_bfgs_b" if optimize else None,
                                       n_restarts_optimizer=self.n_restarts_optimizer if optimize else 0,
                                       normalize_y=False, copy_X_train=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")       # bound hits (c2) are expected, not news
            gpr.fit((t - self._t_ref)[:, None], y - self._y_mean)
        k = gpr.kernel_.k1 if init_hyper.trend_var > 0 else gpr.kernel_
        self.hyper_ = Hyper(signal_var=float(k.k1.k1.k1.constant_value), length_scale=float(k.k1.k1.k2.length_scale),
                            period_s=float(k.k1.k1.k2.periodicity), noise_var=float(k.k2.noise_level),
                            const_var=float(k.k1.k2.constant_value), trend_var=init_hyper.trend_var)
        self.lml_ = float(gpr.log_marginal_likelihood_value_)
        self._gpr = gpr
        return self.hyper_

    def predict(self, t_new) -> tuple[np.ndarray, np.ndarray]:
        if self._gpr is None:
            raise RuntimeError("predict before fit")
        x = (np.asarray(t_new, dtype=float) - self._t_ref)[:, None]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mean, std = self._gpr.predict(x, return_std=True)
        return mean + self._y_mean, std

    def predict_mean(self, t_new) -> np.ndarray:
        if self._gpr is None:
            raise RuntimeError("predict before fit")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return self._gpr.predict((np.asarray(t_new, dtype=float) - self._t_ref)[:, None]) + self._y_mean


ENGINES = {"fast": FourierPeriodicEngine, "sklearn": SklearnEngine}


def make_engine(name: str) -> GPEngine:
    try:
        return ENGINES[name]()
    except KeyError:
        raise ValueError(f"unknown GP engine {name!r} (choose from {', '.join(ENGINES)})") from None
