"""Monte-Carlo metrics of one comparison (docs/method.md section 7), with 95 % confidence intervals.

All statistics are over the ``S'`` runs that did not diverge (``Rollouts.diverged``; docs/method.md 7), at the
terminal stage ``τ = N`` unless stated. Notation: run ``s``, task ``i`` with position ``ϑ_i = g_i(q)``
(``n_i`` axes), task state ``x_i = [ϑ_i; J_i q̇]`` (``d_i = 2 n_i``), goal ``ϑ^goal_i``, HCC terminal target
``μ^d_{i,N}`` (:meth:`Scenario.terminal_targets`), terminal bound ``Σ^d_i`` (positions).

Key scheme of :func:`compute_metrics` (flat, per run label; ``<t>`` = task name, ``<a>`` = axis name: ``x``,
``y``, ``z`` for frame/CoM tasks, ``q<j>`` for joint tasks; ``K.ci = [lo, hi]`` is the 95 % interval of
``K`` and ``K.ci_method`` names its method):

======================== ========================================================================= ==========
key                      meaning                                                                   CI method
======================== ========================================================================= ==========
``status``               ``"ok"`` or the run's failure status (then only ``status``/``message``)
``samples``              Monte-Carlo runs ``S``
``used``                 runs in the statistics ``S' = S − diverged``
``diverged``             diverged runs (non-finite or ``|x| > 10³``), excluded from everything else
``diverged_frac``        ``diverged / S``                                                          Clopper-P.
``clip_events``          torque components clipped, summed over runs and steps (all ``S`` runs)
``clip_runs``            runs with at least one clipped component (all ``S`` runs)
``clip_mean``            clipped components per run (all ``S`` runs)                             t
``clip_max``             most clipped components in one run
``qp_failures``          HQP levels that fell back (from ``ControllerRun.info``, HQP only)
``<t>.mean_<a>``         terminal mean ``μ̂_{i,N}`` per axis                                       t
``<t>.l2_goal``          ``‖μ̂_{i,N} − ϑ^goal_i‖₂`` (Table I "L2 error")                           bootstrap
``<t>.l2_target``        ``‖μ̂_{i,N} − μ^d_{i,N}‖₂``                                                bootstrap
``<t>.var_<a>``          unbiased terminal variance per axis                                       chi-square
``<t>.var_ratio_<a>``    ``100 · var(run) / var(reference)`` in %, on the runs that diverged in   paired
                         neither (only when a reference is given)                                  bootstrap
``<t>.e_mean``           mean normalised terminal error ``E e_i`` (see :func:`normalised_errors`)  t
``<t>.chance``           list over ``τ = 1..N`` of ``P̂(‖x_{i,τ} − μ̂_{i,τ}‖ ≤ ε_i)``
``<t>.chance_min``       its minimum over ``τ = 1..N``                                             Clopper-P.
``<t>.chance_min_stage`` the stage of the minimum (first one on ties)
``<t>.chance_eta``       the level ``η_i`` it is compared with
``<t>.chance_eps``       the radius ``ε_i`` used
``<t>.chance_ok``        ``chance_min ≥ η_i`` (point estimate)
``<t>.cov_eig``          ascending eigenvalues of ``Σ̂_{i,N} − Σ^d_i``; ``.ci`` is a list of pairs  bootstrap
``<t>.cov_eig_max``      the largest of them (≤ 0 ⇔ ``Σ̂_{i,N} ⪯ Σ^d_i``)                            bootstrap
``<t>.cov_ok``           ``cov_eig_max ≤ 0`` (point estimate)
``<t>.promise``          "promise kept" ratio ``λ_max(Σ̂_{i,N}, Σ^d_i)`` (≤ 1 ⇔ bound met)         bootstrap
``<t>.promise_pred``     ``λ_max(Σ̂_{i,N}, Σ^pred_{i,N})``: Monte Carlo vs linear prediction       bootstrap
``<t>.pred_promise``     ``λ_max(Σ^pred_{i,N}, Σ^d_i)`` (deterministic, the linear model's own)
``<t>.pred_mean_<a>``    predicted terminal mean (deterministic)
``<t>.pred_var_<a>``     predicted terminal variance (deterministic)
``qlim.within``          with ``[limits] joint_limits``: list over ``τ = 1..N`` of lists over joints ``j``
                         of ``P̂(q_lo,j ≤ q_{j,τ} ≤ q_hi,j)`` (URDF limits; every controller)
``qlim.within_min``      its minimum over stages and joints                                        Clopper-P.
``qlim.within_min_joint`` the joint of the minimum (first one on ties), ``qlim.within_min_stage`` its stage
``qlim.eta``             the level ``η_q`` (``[limits] joint_eta``) it is compared with
``qlim.ok``              ``qlim.within_min ≥ η_q`` (point estimate)
``hv_frac.<k>><i>``      ``(1/S') Σ_s 1[e_k^{(s)} > e_i^{(s)}]`` for each pair k < i (priority)    Clopper-P.
``hv_mean.<k>><i>``      ``1[E e_k > E e_i]`` (0/1; its uncertainty is that of ``hv_diff``)
``hv_diff.<k>><i>``      ``E(e_k − e_i)`` over runs (paired)                                       t
``ci_level``             0.95; ``n_boot``, ``boot_seed``: bootstrap settings
======================== ========================================================================= ==========

``pred_*`` and ``promise_pred`` appear only for runs with :attr:`ControllerRun.predictions` of that task;
``var_ratio_*`` only when ``reference`` is not None (None if that run is missing or failed). A statistic that
is undefined (e.g. a variance from one run) is ``None`` (JSON null), never NaN, so that equal inputs give
equal dictionaries. Bootstrap: seeded percentile bootstrap over runs, ``n_boot`` resamples from
``numpy.random.default_rng([seed, crc32(label|key)])``; a variance ratio resamples the runs of both
controllers with the SAME indices (common random numbers make them paired).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import stats

from hccbench.hcc.chance import stack_specs
from hccbench.robot import TaskMapSpec

if TYPE_CHECKING:
    from hccbench.results import ControllerRun
    from hccbench.scenario import Scenario

CI_LEVEL = 0.95
CI_T = "t"
CI_CHI2 = "chi-square"
CI_CP = "clopper-pearson"
CI_BOOT = "bootstrap-percentile"
CI_BOOT_PAIRED = "bootstrap-percentile-paired"
CI_BOOT_INDEPENDENT = "bootstrap-percentile-independent"


# ================================================================================================ intervals
def t_interval(x: np.ndarray, level: float = CI_LEVEL) -> tuple[float, float] | None:
    """Student-t interval of a mean: ``x̄ ± t_{(1+level)/2, S−1} s/√S`` (exact for normal samples).

    Args:
        x: Samples (S,).
        level: Confidence level.

    Returns:
        ``(lo, hi)``, or None when ``S < 2``.
    """
    x = np.asarray(x, dtype=float)
    S = x.shape[0]
    if S < 2:
        return None
    m = float(x.mean())
    half = float(stats.t.ppf(0.5 + level / 2, S - 1)) * float(x.std(ddof=1)) / np.sqrt(S)
    return m - half, m + half


def chi2_interval(x: np.ndarray, level: float = CI_LEVEL) -> tuple[float, float] | None:
    """Chi-square interval of a variance: ``[(S−1)s²/χ²_{(1+level)/2}, (S−1)s²/χ²_{(1−level)/2}]``.

    Exact for normal samples (``(S−1)s²/σ² ~ χ²_{S−1}``).

    Returns:
        ``(lo, hi)``, or None when ``S < 2``.
    """
    x = np.asarray(x, dtype=float)
    S = x.shape[0]
    if S < 2:
        return None
    ss = float(x.var(ddof=1)) * (S - 1)
    a = 1.0 - level
    return ss / float(stats.chi2.ppf(1 - a / 2, S - 1)), ss / float(stats.chi2.ppf(a / 2, S - 1))


def clopper_pearson(k: int, n: int, level: float = CI_LEVEL) -> tuple[float, float] | None:
    """Exact (Clopper-Pearson) interval of a binomial proportion ``k/n``.

    ``lo = B^{-1}(α/2; k, n−k+1)`` (0 if k = 0), ``hi = B^{-1}(1−α/2; k+1, n−k)`` (1 if k = n),
    ``α = 1−level``; coverage ≥ level for every true proportion.

    Returns:
        ``(lo, hi)``, or None when ``n = 0``.
    """
    if n <= 0:
        return None
    a = 1.0 - level
    lo = 0.0 if k == 0 else float(stats.beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def bootstrap_interval(
    statistic: Callable[[np.ndarray], np.ndarray],
    n: int,
    n_boot: int,
    rng: np.random.Generator,
    level: float = CI_LEVEL,
) -> np.ndarray | None:
    """Percentile bootstrap over runs.

    Args:
        statistic: Maps an index array (B, n) of resampled run indices to replicates (B,) or (B, p). Pass the
            same indices to several controllers' samples for a paired bootstrap.
        n: Number of runs.
        n_boot: Resamples B.
        rng: Seeded generator.
        level: Confidence level.

    Returns:
        ``[lo, hi]`` (2,) or (p, 2) from the ``(1∓level)/2`` quantiles of the finite replicates; None when
        ``n < 2`` or fewer than half the replicates are finite.
    """
    if n < 2 or n_boot < 1:
        return None
    idx = rng.integers(0, n, size=(n_boot, n))
    return percentile_interval(np.asarray(statistic(idx), dtype=float), level)


def percentile_interval(reps: np.ndarray, level: float = CI_LEVEL) -> np.ndarray | None:
    """``[lo, hi]`` from the ``(1∓level)/2`` quantiles of replicates: (B,) -> (2,), (B, p) -> (p, 2).

    Non-finite replicates are dropped; None when fewer than half of them are finite (for any column).
    """
    reps = np.asarray(reps, dtype=float)
    single = reps.ndim == 1
    reps = reps[:, None] if single else reps
    a = 1.0 - level
    out = np.empty((reps.shape[1], 2))
    for j in range(reps.shape[1]):
        r = reps[:, j]
        r = r[np.isfinite(r)]
        if r.size == 0 or r.size < reps.shape[0] / 2:
            return None
        out[j] = np.quantile(r, [a / 2, 1 - a / 2])
    return out[0] if single else out


# ============================================================================================ statistics
def axis_names(spec: TaskMapSpec) -> list[str]:
    """Axis labels of a task: ``x``/``y``/``z`` for frame and CoM tasks, ``q<j>`` for joint tasks."""
    if spec.kind == "joint":
        return [f"q{j}" for j in spec.joints]
    return ["xyz"[a] for a in spec.axes]


def terminal_mean(pos: np.ndarray) -> np.ndarray:
    """``μ̂_{i,N} = (1/S) Σ_s ϑ_{i,N}^{(s)}`` of terminal positions (S, n_i)."""
    return np.asarray(pos, dtype=float).mean(axis=0)


def unbiased_variance(pos: np.ndarray) -> np.ndarray:
    """Per-axis unbiased variance ``(1/(S−1)) Σ_s (ϑ^{(s)} − μ̂)²`` of (S, n_i) samples."""
    return np.asarray(pos, dtype=float).var(axis=0, ddof=1)


def unbiased_covariance(pos: np.ndarray) -> np.ndarray:
    """Unbiased covariance ``Σ̂ = (1/(S−1)) Σ_s (ϑ^{(s)} − μ̂)(ϑ^{(s)} − μ̂)ᵀ`` (n_i, n_i)."""
    x = np.asarray(pos, dtype=float)
    d = x - x.mean(axis=0)
    return d.T @ d / (x.shape[0] - 1)


def variance_ratio_percent(var: np.ndarray, var_ref: np.ndarray) -> np.ndarray:
    """``Ratio = 100 · var / var_ref`` (%), per axis (docs/method.md 7; Table I's HCC/OSC ratio)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return 100.0 * np.asarray(var, dtype=float) / np.asarray(var_ref, dtype=float)


def normalised_errors(pos: np.ndarray, target: np.ndarray, sigma_d: np.ndarray) -> np.ndarray:
    """``e_i = √((ϑ_{i,N} − μ^d_{i,N})ᵀ (Σ^d_i)^{-1} (ϑ_{i,N} − μ^d_{i,N}) / n_i)`` per run.

    Args:
        pos: Terminal positions (S, n_i).
        target: ``μ^d_{i,N}`` (n_i,).
        sigma_d: ``Σ^d_i`` (n_i, n_i), positive definite.

    Returns:
        (S,) errors in units of the bound's standard deviation (e ≈ 1 when the run's error is as large as
        the bound allows on average).
    """
    d = np.asarray(pos, dtype=float) - np.asarray(target, dtype=float)
    L = np.linalg.cholesky(np.asarray(sigma_d, dtype=float))
    w = np.linalg.solve(L, d.T)  # L^{-1} d
    return np.sqrt((w * w).sum(axis=0) / d.shape[1])


def hierarchy_violation(e_high: np.ndarray, e_low: np.ndarray) -> tuple[float, int]:
    """``HV_frac = (1/S) Σ_s 1[e_k^{(s)} > e_i^{(s)}]`` and ``HV_mean = 1[E e_k > E e_i]`` for k < i.

    Args:
        e_high: Normalised errors of the higher-priority task k (S,).
        e_low: Normalised errors of the lower-priority task i (S,), same runs.
    """
    e_high, e_low = np.asarray(e_high, dtype=float), np.asarray(e_low, dtype=float)
    return float(np.mean(e_high > e_low)), int(e_high.mean() > e_low.mean())


def chance_satisfaction(x: np.ndarray, eps: float) -> np.ndarray:
    """Empirical ``P̂(‖x_{i,τ} − μ̂_{i,τ}‖ ≤ ε_i)`` per stage, ``μ̂_{i,τ}`` the sample mean at that stage.

    Args:
        x: Task states (S, N+1, d) (full state ``[ϑ; J q̇]`` or positions only).
        eps: Radius ``ε_i``.

    Returns:
        (N+1,) fractions of runs inside the ball.
    """
    x = np.asarray(x, dtype=float)
    dev = x - x.mean(axis=0, keepdims=True)
    return (np.sqrt((dev * dev).sum(axis=-1)) <= eps).mean(axis=0)


def joint_limit_satisfaction(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Per stage and joint, the fraction of runs inside the joint limits: ``P̂(q_lo,j ≤ q_{j,τ} ≤ q_hi,j)``.

    Args:
        q: (S', T, n) joint positions of the runs (rad or m).
        lower: (n,) lower limits (−inf: none).
        upper: (n,) upper limits (+inf: none).

    Returns:
        (T, n) fractions.
    """
    inside = (q >= np.asarray(lower)[None, None, :]) & (q <= np.asarray(upper)[None, None, :])
    return inside.mean(axis=0)


def covariance_excess_eigs(cov: np.ndarray, sigma_d: np.ndarray) -> np.ndarray:
    """Ascending eigenvalues of ``Σ̂_{i,N} − Σ^d_i`` (all ≤ 0 ⇔ the terminal bound holds)."""
    D = np.asarray(cov, dtype=float) - np.asarray(sigma_d, dtype=float)
    return np.linalg.eigvalsh(0.5 * (D + D.swapaxes(-1, -2)))


def largest_generalized_eig(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``λ_max(A, B) = λ_max(L^{-1} A L^{-T})``, ``B = L Lᵀ``: the smallest c with ``A ⪯ c B``.

    Batched over leading axes of ``A``; ``B`` (n, n) must be positive definite.
    """
    L = np.linalg.cholesky(np.asarray(B, dtype=float))
    Li = np.linalg.inv(L)
    C = Li @ np.asarray(A, dtype=float) @ Li.T
    return np.linalg.eigvalsh(0.5 * (C + C.swapaxes(-1, -2)))[..., -1]


def clip_counts(clipped: np.ndarray) -> np.ndarray:
    """Clipped torque components per run: ``Σ_τ clipped[s, τ]`` (S,)."""
    return np.asarray(clipped).sum(axis=1)


# ============================================================================================ assembly
def _f(x: Any) -> float | None:
    """Finite float or None."""
    if x is None:
        return None
    v = float(x)
    return v if np.isfinite(v) else None


def _pair(ci: Any) -> list[float | None] | None:
    if ci is None:
        return None
    return [_f(ci[0]), _f(ci[1])]


def _rng(seed: int, *parts: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32("|".join(parts).encode())])


class _Out:
    """Flat output dict with ``.ci``/``.ci_method`` helpers."""

    def __init__(self) -> None:
        self.d: dict[str, Any] = {}

    def put(self, key: str, value: Any, ci: Any = None, method: str | None = None) -> None:
        self.d[key] = value
        if method is not None:
            self.d[key + ".ci"] = ci
            self.d[key + ".ci_method"] = method


def _used(run: ControllerRun) -> np.ndarray:
    ro = run.rollouts
    assert ro is not None
    return ~np.asarray(ro.diverged, dtype=bool)


def _task_states(scenario: Scenario, run: ControllerRun) -> list[np.ndarray]:
    if run.task_states:
        return [np.asarray(x, dtype=float) for x in run.task_states]
    assert run.rollouts is not None
    return scenario.task_states(run.rollouts.X)


def _moments_boot(pos: np.ndarray, idx: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Resampled means (B, n_i) and unbiased covariances (B, n_i, n_i) of positions (S', n_i) at ``idx``."""
    if idx is None:
        return None, None
    xb = pos[idx]  # (B, S', n_i)
    mb = xb.mean(axis=1)  # (B, n_i) resampled means
    db = xb - mb[:, None, :]
    return mb, np.einsum("bsi,bsj->bij", db, db) / (pos.shape[0] - 1)


def _boot(reps: np.ndarray | None, level: float) -> Any:
    """Percentile interval(s) of bootstrap replicates (B,) or (B, p), JSON-ready."""
    if reps is None:
        return None
    ci = percentile_interval(reps, level)
    if ci is None:
        return None
    return _pair(ci) if ci.ndim == 1 else [_pair(c) for c in ci]


def _position_metrics(
    out: _Out,
    t: str,
    axes: list[str],
    pos: np.ndarray,
    goal: np.ndarray,
    target: np.ndarray | None,
    mb: np.ndarray | None,
    level: float,
) -> None:
    """``<t>.mean_<a>``, ``<t>.l2_goal``, ``<t>.l2_target`` and ``<t>.var_<a>`` of terminal positions (S', n_i)."""
    Su, ni = pos.shape
    mu = terminal_mean(pos) if Su else np.full(ni, np.nan)
    for a, ax in enumerate(axes):
        out.put(f"{t}.mean_{ax}", _f(mu[a]), _pair(t_interval(pos[:, a], level)), CI_T)
    for key, ref in (("l2_goal", goal), ("l2_target", target)):
        if ref is None:
            out.put(f"{t}.{key}", None, None, CI_BOOT)
            continue
        out.put(
            f"{t}.{key}",
            _f(np.linalg.norm(mu - ref)) if Su else None,
            _boot(None if mb is None else np.linalg.norm(mb - ref, axis=-1), level),
            CI_BOOT,
        )
    var = unbiased_variance(pos) if Su >= 2 else np.full(ni, np.nan)
    for a, ax in enumerate(axes):
        out.put(f"{t}.var_{ax}", _f(var[a]), _pair(chi2_interval(pos[:, a], level)), CI_CHI2)


def _covariance_metrics(
    out: _Out, t: str, pos: np.ndarray, sig: np.ndarray, Cb: np.ndarray | None, level: float
) -> np.ndarray | None:
    """``<t>.cov_eig``, ``.cov_eig_max``, ``.cov_ok`` and ``.promise`` = ``λ_max(Σ̂_{i,N}, Σ^d_i)``.

    Returns:
        ``Σ̂_{i,N}``, or None with fewer than two runs (then every key is None).
    """
    if pos.shape[0] >= 2 and Cb is not None:
        cov = unbiased_covariance(pos)
        eig = covariance_excess_eigs(cov, sig)
        eig_b = covariance_excess_eigs(Cb, sig)  # (B, n_i) ascending
        out.put(f"{t}.cov_eig", [float(v) for v in eig], _boot(eig_b, level), CI_BOOT)
        out.put(f"{t}.cov_eig_max", _f(eig[-1]), _boot(eig_b[:, -1], level), CI_BOOT)
        out.put(f"{t}.cov_ok", bool(eig[-1] <= 0.0))
        out.put(
            f"{t}.promise",
            _f(largest_generalized_eig(cov, sig)),
            _boot(largest_generalized_eig(Cb, sig), level),
            CI_BOOT,
        )
        return cov
    out.put(f"{t}.cov_eig", None, None, CI_BOOT)
    out.put(f"{t}.cov_eig_max", None, None, CI_BOOT)
    out.put(f"{t}.cov_ok", None)
    out.put(f"{t}.promise", None, None, CI_BOOT)
    return None


def _chance_metrics(out: _Out, t: str, frac: np.ndarray | None, n: int, eta: float, eps: float, level: float) -> None:
    """``<t>.chance*`` from per-stage satisfactions ``frac`` (stages 1..N) over ``n`` runs (None: no runs)."""
    if frac is not None and n:
        k_min = int(np.argmin(frac))
        fmin = float(frac[k_min])
        cp = clopper_pearson(int(round(fmin * n)), n, level)
        out.put(f"{t}.chance", [float(v) for v in frac])
        out.put(f"{t}.chance_min", fmin, _pair(cp), CI_CP)
        out.put(f"{t}.chance_min_stage", k_min + 1)
        out.put(f"{t}.chance_ok", bool(fmin >= eta))
    else:
        out.put(f"{t}.chance", None)
        out.put(f"{t}.chance_min", None, None, CI_CP)
        out.put(f"{t}.chance_min_stage", None)
        out.put(f"{t}.chance_ok", None)
    out.put(f"{t}.chance_eta", float(eta))
    out.put(f"{t}.chance_eps", float(eps))


def _joint_limit_metrics(out: _Out, frac: np.ndarray | None, n: int, eta: float, level: float) -> None:
    """``qlim.*`` from per-stage-and-joint fractions ``frac`` (stages 1..N, joints) over ``n`` runs (None: none)."""
    if frac is not None and n and frac.size:
        k, j = np.unravel_index(int(np.argmin(frac)), frac.shape)
        fmin = float(frac[k, j])
        out.put("qlim.within", [[float(v) for v in row] for row in frac])
        out.put("qlim.within_min", fmin, _pair(clopper_pearson(int(round(fmin * n)), n, level)), CI_CP)
        out.put("qlim.within_min_joint", int(j))
        out.put("qlim.within_min_stage", int(k) + 1)
        out.put("qlim.ok", bool(fmin >= eta))
    else:
        out.put("qlim.within", None)
        out.put("qlim.within_min", None, None, CI_CP)
        out.put("qlim.within_min_joint", None)
        out.put("qlim.within_min_stage", None)
        out.put("qlim.ok", None)
    out.put("qlim.eta", float(eta))


def _hierarchy_metrics(out: _Out, names: list[str], errors: list[np.ndarray] | None, level: float) -> None:
    """``hv_frac``, ``hv_mean`` and ``hv_diff`` for every priority pair k < i (None without runs or targets)."""
    for k in range(len(names)):
        for i in range(k + 1, len(names)):
            key = f"{names[k]}>{names[i]}"
            n = 0 if errors is None else errors[k].shape[0]
            if errors is not None and n:
                frac, ind = hierarchy_violation(errors[k], errors[i])
                cnt = int((errors[k] > errors[i]).sum())
                out.put(f"hv_frac.{key}", frac, _pair(clopper_pearson(cnt, n, level)), CI_CP)
                out.put(f"hv_mean.{key}", ind)
                diff = errors[k] - errors[i]
                out.put(f"hv_diff.{key}", _f(diff.mean()), _pair(t_interval(diff, level)), CI_T)
            else:
                out.put(f"hv_frac.{key}", None, None, CI_CP)
                out.put(f"hv_mean.{key}", None)
                out.put(f"hv_diff.{key}", None, None, CI_T)


def run_metrics(
    scenario: Scenario,
    run: ControllerRun,
    ref: ControllerRun | None = None,
    with_ratio: bool = False,
    n_boot: int = 1000,
    seed: int = 0,
    level: float = CI_LEVEL,
) -> dict[str, Any]:
    """Flat metrics of one run (see the module docstring for the keys).

    Args:
        scenario: The comparison's scenario.
        run: The run.
        ref: Reference run of the variance ratios (None: ratios are None).
        with_ratio: Emit ``var_ratio_*`` keys.
        n_boot: Bootstrap resamples.
        seed: Bootstrap seed.
        level: Confidence level.
    """
    out = _Out()
    if run.status != "ok" or run.rollouts is None:
        return {"status": run.status if run.status != "ok" else "error", "message": run.message}
    st = scenario.stack
    ro = run.rollouts
    label = run.label
    used = _used(run)
    S = int(used.shape[0])
    Su = int(used.sum())
    out.put("status", "ok")
    out.put("samples", S)
    out.put("used", Su)
    out.put("diverged", S - Su)
    out.put("diverged_frac", _f((S - Su) / S), _pair(clopper_pearson(S - Su, S, level)), CI_CP)
    _clip_metrics(out, clip_counts(ro.clipped), level)
    if "qp_failures" in run.info:
        out.put("qp_failures", int(run.info["qp_failures"]))

    states = _task_states(scenario, run)
    targets = scenario.terminal_targets()
    specs = stack_specs(st)  # radii and constrained part of the task state, one rule (docs/method.md §4)
    ref_ok = ref is not None and ref.status == "ok" and ref.rollouts is not None
    ref_states = _task_states(scenario, ref) if ref_ok else None  # type: ignore[arg-type]
    errors: list[np.ndarray] = []
    for i, task in enumerate(st.tasks):
        t = task.name
        ni = task.dim
        axes = axis_names(task.map)
        xs = states[i][used]  # (S', N+1, d_i)
        pos = xs[:, -1, :ni]  # (S', n_i)
        # one set of resampled runs per (label, task), shared by this task's bootstrap statistics
        idx = _rng(seed, label, t).integers(0, Su, size=(n_boot, Su)) if Su >= 2 else None
        mb, Cb = _moments_boot(pos, idx)
        _position_metrics(out, t, axes, pos, task.goal, targets[i], mb, level)

        if with_ratio:
            _ratio(out, t, ni, axes, run, ref if ref_ok else None, states[i], ref_states, i, n_boot, seed, level)

        e = normalised_errors(pos, targets[i], task.sigma_d) if Su else np.zeros(0)
        errors.append(e)
        out.put(f"{t}.e_mean", _f(e.mean()) if Su else None, _pair(t_interval(e, level)), CI_T)

        # chance constraints, stages 1..N
        sel = specs[i].select(xs)
        frac = chance_satisfaction(sel, specs[i].eps)[1:] if Su else None
        _chance_metrics(out, t, frac, Su, task.eta, specs[i].eps, level)

        # terminal covariance against the bound, promise kept
        _covariance_metrics(out, t, pos, task.sigma_d, Cb, level)

        pred = run.predictions.get(t)
        if pred is not None:
            pm = np.asarray(pred.mean, dtype=float)[-1, :ni]
            pc = np.asarray(pred.cov, dtype=float)[-1, :ni, :ni]
            pc = 0.5 * (pc + pc.T)
            for a, ax in enumerate(axes):
                out.put(f"{t}.pred_mean_{ax}", _f(pm[a]))
                out.put(f"{t}.pred_var_{ax}", _f(pc[a, a]))
            out.put(f"{t}.pred_promise", _f(largest_generalized_eig(pc, task.sigma_d)))
            _promise_pred(out, t, pos, pc, Cb, level)

    # hierarchy violation for every priority pair k < i
    _hierarchy_metrics(out, [t.name for t in st.tasks], errors, level)

    if getattr(st, "joint_limits", False):  # the stack's joint limits, realised by every controller
        rob = scenario.robot
        q = np.asarray(ro.X, dtype=float)[used][:, 1:, : rob.n]
        frac = joint_limit_satisfaction(q, rob.q_lower, rob.q_upper) if Su else None
        _joint_limit_metrics(out, frac, Su, float(st.joint_eta), level)

    out.put("ci_level", float(level))
    out.put("n_boot", int(n_boot))
    out.put("boot_seed", int(seed))
    return out.d


def _promise_pred(out: _Out, t: str, pos: np.ndarray, pc: np.ndarray, Cb: np.ndarray | None, level: float) -> None:
    """``<t>.promise_pred = λ_max(Σ̂_{i,N}, Σ^pred_{i,N})`` (None unless Σ^pred is positive definite, S' ≥ 2)."""
    try:
        np.linalg.cholesky(pc)
        pc_ok = True
    except np.linalg.LinAlgError:
        pc_ok = False
    if pc_ok and pos.shape[0] >= 2 and Cb is not None:
        out.put(
            f"{t}.promise_pred",
            _f(largest_generalized_eig(unbiased_covariance(pos), pc)),
            _boot(largest_generalized_eig(Cb, pc), level),
            CI_BOOT,
        )
    else:
        out.put(f"{t}.promise_pred", None, None, CI_BOOT)


def _clip_metrics(out: _Out, clips: np.ndarray, level: float) -> None:
    """``clip_events``, ``clip_runs``, ``clip_mean``, ``clip_max`` from clipped components per run (S,)."""
    out.put("clip_events", int(clips.sum()))
    out.put("clip_runs", int((clips > 0).sum()))
    out.put("clip_mean", _f(clips.mean()), _pair(t_interval(clips, level)), CI_T)
    out.put("clip_max", int(clips.max(initial=0)))


def _ratio(
    out: _Out,
    t: str,
    ni: int,
    axes: list[str],
    run: ControllerRun,
    ref: ControllerRun | None,
    xs_all: np.ndarray,
    ref_states: list[np.ndarray] | None,
    i: int,
    n_boot: int,
    seed: int,
    level: float,
) -> None:
    """``<t>.var_ratio_<a>``: paired (same runs, same resampling indices) when both have S runs."""
    keys = [f"{t}.var_ratio_{ax}" for ax in axes]
    if ref is None or ref_states is None:
        for k in keys:
            out.put(k, None, None, CI_BOOT_PAIRED)
        return
    a_used, b_used = _used(run), _used(ref)
    a_pos = xs_all[:, -1, :ni]
    b_pos = ref_states[i][:, -1, :ni]
    rng = _rng(seed, run.label, ref.label, t, "ratio")
    if a_used.shape == b_used.shape:
        both = a_used & b_used
        _ratio_of_positions(out, keys, a_pos[both], b_pos[both], True, rng, n_boot, level)
    else:  # no common random numbers: independent resampling of the two runs
        _ratio_of_positions(out, keys, a_pos[a_used], b_pos[b_used], False, rng, n_boot, level)


def _ratio_of_positions(
    out: _Out,
    keys: list[str],
    pa: np.ndarray,
    pb: np.ndarray,
    paired: bool,
    rng: np.random.Generator,
    n_boot: int,
    level: float,
    trace_key: str | None = None,
) -> None:
    """``100 · var(pa) / var(pb)`` per axis with a paired (same rows) or independent percentile bootstrap.

    With ``trace_key``, also ``100 · tr Σ̂(pa) / tr Σ̂(pb)`` from the same resamples (the per-axis numbers do not
    depend on it).
    """
    na, nb = pa.shape[0], pb.shape[0]
    va = vb = None  # resampled variances (B, n_i)
    if paired:
        point = variance_ratio_percent(unbiased_variance(pa), unbiased_variance(pb)) if na >= 2 else None
        ci = None
        if na >= 2 and n_boot >= 1:  # bootstrap_interval, with the replicates kept for the trace
            idx = rng.integers(0, na, size=(n_boot, na))
            va, vb = pa[idx].var(axis=1, ddof=1), pb[idx].var(axis=1, ddof=1)
            ci = percentile_interval(np.asarray(variance_ratio_percent(va, vb), dtype=float), level)
        method = CI_BOOT_PAIRED
    else:
        point = variance_ratio_percent(unbiased_variance(pa), unbiased_variance(pb)) if min(na, nb) >= 2 else None
        ci = None
        if min(na, nb) >= 2:
            ia = rng.integers(0, na, size=(n_boot, na))
            ib = rng.integers(0, nb, size=(n_boot, nb))
            va, vb = pa[ia].var(axis=1, ddof=1), pb[ib].var(axis=1, ddof=1)
            reps = variance_ratio_percent(va, vb)
            ci = np.quantile(reps, [(1 - level) / 2, (1 + level) / 2], axis=0).T
        method = CI_BOOT_INDEPENDENT
    for a, k in enumerate(keys):
        pa_ = None if point is None else _f(point[a])
        cia = None if ci is None else _pair(np.atleast_2d(ci)[a])
        out.put(k, pa_, cia, method)
    if trace_key is not None:
        tr = _f(100.0 * unbiased_variance(pa).sum() / unbiased_variance(pb).sum()) if point is not None else None
        reps_tr = None if va is None or vb is None else 100.0 * va.sum(axis=-1) / vb.sum(axis=-1)
        out.put(trace_key, tr, _boot(reps_tr, level), method)


def compute_metrics(
    scenario: Scenario,
    runs: Mapping[str, ControllerRun] | Sequence[ControllerRun],
    reference: str | None = "osc",
    n_boot: int = 1000,
    seed: int = 0,
) -> dict[str, dict[str, Any]]:
    """Metrics of every run of one comparison (see the module docstring for the keys and CI methods).

    Args:
        scenario: The comparison's scenario (stack, targets, chance radii).
        runs: Runs by label (a sequence is keyed by ``run.label``).
        reference: Label of the variance-ratio reference (OSC with noise), or None for no ratios.
        n_boot: Bootstrap resamples per interval.
        seed: Bootstrap seed (same inputs and seed ⇒ bit-identical output).

    Returns:
        ``{label: flat JSON-ready dict}`` in the order of ``runs``.
    """
    by_label = dict(runs) if isinstance(runs, Mapping) else {r.label: r for r in runs}
    ref = by_label.get(reference) if reference is not None else None
    return {
        label: run_metrics(scenario, run, ref, reference is not None, n_boot, seed) for label, run in by_label.items()
    }


# ============================================================================================ pooled over seeds
@dataclass(frozen=True)
class PoolTask:
    """What the pooled statistics need of one task (read from a stored stack configuration).

    Attributes:
        name: Task name.
        axes: Axis names (:func:`axis_names`).
        goal: ``ϑ^goal_i`` (n_i,).
        sigma_d: ``Σ^d_i`` (n_i, n_i).
        eta: Chance level ``η_i``.
    """

    name: str
    axes: tuple[str, ...]
    goal: np.ndarray
    sigma_d: np.ndarray
    eta: float


@dataclass(frozen=True)
class PoolCell:
    """One seed's stored result of one controller.

    Attributes:
        metrics: The cell's stored metrics (:func:`run_metrics`).
        terminal: Per task, the (S', n_i) terminal positions of the runs that did not diverge, in run order.
        clipped: (S, N) clipped torque components per run and stage, or None when not stored.
        predicted: Per task, the linear model's terminal task-state covariance (d_i, d_i) (HCC variants).
    """

    metrics: Mapping[str, Any]
    terminal: Mapping[str, np.ndarray]
    clipped: np.ndarray | None = None
    predicted: Mapping[str, np.ndarray] = field(default_factory=dict)


def _stack_rows(cells: Sequence[PoolCell], task: str, n: int) -> np.ndarray:
    rows = [np.asarray(c.terminal.get(task, np.zeros((0, n))), dtype=float).reshape(-1, n) for c in cells]
    return np.concatenate(rows, axis=0) if rows else np.zeros((0, n))


def _pooled_chance(cells: Sequence[PoolCell], t: str) -> tuple[np.ndarray | None, int]:
    """Per-stage satisfaction pooled over seeds, ``Σ_s S'_s p̂_{s,τ} / Σ_s S'_s``, and ``Σ_s S'_s``."""
    lists = [(c.metrics.get(f"{t}.chance"), int(c.metrics.get("used") or 0)) for c in cells]
    if not lists or any(v is None or n == 0 for v, n in lists) or len({len(v) for v, _ in lists}) != 1:
        return None, 0
    n = sum(k for _, k in lists)
    return np.sum([np.asarray(v, dtype=float) * k for v, k in lists], axis=0) / n, n


def _pooled_joint_limits(cells: Sequence[PoolCell]) -> tuple[np.ndarray | None, int]:
    """Per-stage-and-joint limit satisfaction pooled over seeds (weights ``S'_s``), and ``Σ_s S'_s``."""
    lists = [(c.metrics.get("qlim.within"), int(c.metrics.get("used") or 0)) for c in cells]
    if not lists or any(v is None or n == 0 for v, n in lists):
        return None, 0
    arrs = [np.asarray(v, dtype=float) for v, _ in lists]
    if len({a.shape for a in arrs}) != 1:
        return None, 0
    n = sum(k for _, k in lists)
    return np.sum([a * k for a, (_, k) in zip(arrs, lists, strict=True)], axis=0) / n, n


def _promise_max(
    out: _Out,
    tasks: Sequence[PoolTask],
    pos: list[np.ndarray],
    Cbs: list[np.ndarray | None] | None,
    rng: np.random.Generator,
    n_boot: int,
    level: float,
) -> None:
    """``promise_max = max_i λ_max(Σ̂_{i,N}, Σ^d_i)`` (every task's bound kept ⇔ ≤ 1), bootstrap over runs.

    One set of resampled runs for all tasks (a run's tasks are one sample), so the interval is the max's own:
    ``Cbs`` are the tasks' resampled covariances when they share their resampled runs, else they are drawn
    here from ``rng``.
    """
    n = pos[0].shape[0] if pos else 0
    if n < 2 or any(p.shape[0] != n for p in pos):
        out.put("promise_max", None, None, CI_BOOT)
        out.put("promise_max_task", None)
        return
    lam = [float(largest_generalized_eig(unbiased_covariance(p), t.sigma_d)) for p, t in zip(pos, tasks)]
    if Cbs is None or any(C is None for C in Cbs):
        idx = rng.integers(0, n, size=(n_boot, n))
        Cbs = [_moments_boot(p, idx)[1] for p in pos]
    reps = np.max([largest_generalized_eig(C, t.sigma_d) for C, t in zip(Cbs, tasks)], axis=0)
    j = int(np.argmax(lam))
    out.put("promise_max", _f(lam[j]), _boot(reps, level), CI_BOOT)
    out.put("promise_max_task", tasks[j].name)


def pooled_metrics(
    label: str,
    tasks: Sequence[PoolTask],
    cells: Sequence[PoolCell],
    targets: Sequence[np.ndarray] | None,
    reference: Sequence[PoolCell] | None = None,
    reference_label: str = "osc",
) -> dict[str, Any]:
    """Metrics of one controller over the runs of all its seeds pooled (the seeds' runs are i.i.d.).

    Every seed runs the same closed loop (one shared SDP preparation) on its own noise bank, so the ``Σ_s S'_s``
    runs of all seeds are one sample of the closed-loop distribution: terminal statistics are recomputed on
    the concatenated terminal positions with the same rules and interval methods as :func:`run_metrics`, counts
    are summed, and per-stage chance satisfactions are averaged with the runs as weights. Bootstrap resamples
    the pooled runs, one resampling shared by every task (seeded by the cells' ``boot_seed`` and the label;
    with one seed exactly the indices of :func:`run_metrics`, so one seed reproduces the stored metrics). A
    variance ratio is paired when no seed of either controller lost a run to divergence (then row ``s`` of both
    is the same noise), else independent; the trace ratio uses the variance ratios' resamples.

    Extra keys: ``seeds``; ``<t>.var_ratio_trace`` = ``100 · tr Σ̂_{i,N} / tr Σ̂_{i,N}(reference)`` (%);
    ``promise_max`` = the largest ``<t>.promise`` over tasks with its own interval and ``promise_max_task``.
    Deterministic keys (``pred_*``) are taken from the first seed.

    Args:
        label: The controller's cell label (bootstrap stream).
        tasks: The stack's tasks in priority order.
        cells: The controller's cells with status ok, one per seed, in seed order.
        targets: ``μ^d_{i,N}`` per task (None: ``l2_target``, ``e_mean`` and ``hv_*`` are None).
        reference: The reference controller's cells for the same seeds (None: no ratios).
        reference_label: Its label (bootstrap stream of the ratios).

    Returns:
        Flat dict with the keys of :func:`run_metrics` (``promise_pred`` excepted) plus the extra keys.
    """
    out = _Out()
    m0 = cells[0].metrics
    n_boot, seed, level = int(m0.get("n_boot", 1000)), int(m0.get("boot_seed", 0)), float(m0.get("ci_level", CI_LEVEL))
    one = len(cells) == 1

    def stream(*parts: str) -> np.random.Generator:
        return _rng(seed, *parts) if one else _rng(seed, *parts, "pooled")

    S = sum(int(c.metrics.get("samples") or 0) for c in cells)
    Su = sum(int(c.metrics.get("used") or 0) for c in cells)
    out.put("status", "ok")
    out.put("seeds", len(cells))
    out.put("samples", S)
    out.put("used", Su)
    out.put("diverged", S - Su)
    out.put("diverged_frac", _f((S - Su) / S) if S else None, _pair(clopper_pearson(S - Su, S, level)), CI_CP)
    if all(c.clipped is not None for c in cells):
        _clip_metrics(out, np.concatenate([clip_counts(np.asarray(c.clipped)) for c in cells]), level)
    if any("qp_failures" in c.metrics for c in cells):
        out.put("qp_failures", int(sum(int(c.metrics.get("qp_failures") or 0) for c in cells)))
    ref_ok = reference is not None and len(reference) == len(cells)
    paired = ref_ok and all(int(c.metrics.get("diverged") or 0) == 0 for c in [*cells, *(reference or [])])
    pos = [_stack_rows(cells, t.name, len(t.axes)) for t in tasks]
    n = pos[0].shape[0] if pos else 0
    # one seed: the per-task resampling of run_metrics; pooled: one resampling of the runs for every task
    shared = None if one or n < 2 else stream(label, "runs").integers(0, n, size=(n_boot, n))
    Cbs: list[np.ndarray | None] = []
    errors: list[np.ndarray] | None = [] if targets is not None else None
    for i, task in enumerate(tasks):
        t, p = task.name, pos[i]
        n = p.shape[0]
        idx = (stream(label, t).integers(0, n, size=(n_boot, n)) if one else shared) if n >= 2 else None
        mb, Cb = _moments_boot(p, idx)
        Cbs.append(Cb)
        _position_metrics(out, t, list(task.axes), p, task.goal, None if targets is None else targets[i], mb, level)
        if ref_ok:
            pr = _stack_rows(reference or [], t, len(task.axes))
            keys = [f"{t}.var_ratio_{ax}" for ax in task.axes]
            rng = stream(label, reference_label, t, "ratio")
            _ratio_of_positions(out, keys, p, pr, paired, rng, n_boot, level, f"{t}.var_ratio_trace")
        if targets is not None and errors is not None:
            e = normalised_errors(p, targets[i], task.sigma_d) if n else np.zeros(0)
            errors.append(e)
            out.put(f"{t}.e_mean", _f(e.mean()) if n else None, _pair(t_interval(e, level)), CI_T)
        else:
            out.put(f"{t}.e_mean", None, None, CI_T)
        frac, nf = _pooled_chance(cells, t)
        _chance_metrics(out, t, frac, nf, task.eta, float(m0.get(f"{t}.chance_eps") or math.nan), level)
        _covariance_metrics(out, t, p, task.sigma_d, Cb, level)
        for k, v in m0.items():
            if k.startswith(f"{t}.pred_"):
                out.put(k, v)
        pc = cells[0].predicted.get(t)
        if pc is not None:
            ni = len(task.axes)
            pc = np.asarray(pc, dtype=float)[:ni, :ni]
            _promise_pred(out, t, p, 0.5 * (pc + pc.T), Cb, level)
    _hierarchy_metrics(out, [t.name for t in tasks], errors, level)
    if "qlim.eta" in m0:
        qf, nq = _pooled_joint_limits(cells)
        _joint_limit_metrics(out, qf, nq, float(m0["qlim.eta"]), level)
    _promise_max(out, tasks, pos, None if one else Cbs, stream(label, "promise_max"), n_boot, level)
    out.put("ci_level", level)
    out.put("n_boot", n_boot)
    out.put("boot_seed", seed)
    return out.d
