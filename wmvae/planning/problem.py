"""A planning problem (one start, one goal, the planner and its settings) and a plan (the answer).

Shapes: ``H`` history frames, ``N`` patches, ``D`` latent channels, ``T`` the horizon
(model steps), ``A`` numbers in one model-step action (``frameskip * action_dim``).
Actions inside a problem (the warm start) are **normalised**; a :class:`Plan` gives its
actions in **scene units** and, for warm-starting the next plan, normalised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

if TYPE_CHECKING:
    from wmvae.planning.protocol import PlanningModel

NOVELTY_SCALES = ("raw", "train_mean", "calibrated")
"""How ``novelty_weight`` is read (:meth:`PlanProblem.novelty_divisor`):

- ``raw``: the paper's eq. 4, ``w * sum_t L_r(z_t)``; the right w differs by scene and model,
  since each VAE scores in its own units.
- ``train_mean``: ``w * sum_t L_r(z_t) / mu``, ``mu`` the typical in-distribution score of the
  model's novelty source (:func:`novelty_unit`): w in units of a typical training score.
- ``calibrated``: ``w * G0 / (T * mu) * sum_t L_r(z_t)``, ``G0`` the goal cost of the start
  (MSE(z_start, z_goal)): a plan whose every predicted state is as novel as a typical
  training latent pays ``w`` times the start's distance to the goal, so one w means the
  same trade-off for every scene, model, horizon and goal distance. It is still eq. 4, with
  a weight fixed per problem.
"""

NOVELTY_UNIT_FIELDS = {"vae": "novelty_train_mean", "dropout": "dropout_train_mean"}
"""Per novelty source, the model attribute (and config field) holding its typical
in-distribution score, ``mu`` of :data:`NOVELTY_SCALES`: the VAE's mean score on the training
latents, or the mean dropout disagreement of open-loop predictions under training actions."""


def novelty_unit(model: object) -> tuple[str, float]:
    """(field name, value) of ``mu`` for ``model``'s novelty source (:data:`NOVELTY_UNIT_FIELDS`);
    a model without ``novelty_source`` scores with its VAE."""
    source = getattr(model, "novelty_source", "vae")
    name = NOVELTY_UNIT_FIELDS.get(source, "")
    return name, float(getattr(model, name, 0.0) or 0.0) if name else 0.0


def check_novelty_scale(scale: str, novelty_weight: float, unit: float, novelty_source: str = "vae") -> None:
    """The one rule for ``novelty_scale`` (the server checks requests with it too): a name of
    :data:`NOVELTY_SCALES`, and, when a scaled w is > 0, a model whose novelty source has a
    typical score ``unit`` > 0 (the scale's unit, :func:`novelty_unit`).
    Raises ValueError with the message, without a field name."""
    if scale not in NOVELTY_SCALES:
        raise ValueError(f"must be one of {', '.join(NOVELTY_SCALES)}, got {scale!r}")
    if scale == "raw" or novelty_weight <= 0:
        return
    field_name = NOVELTY_UNIT_FIELDS.get(novelty_source)
    if field_name is None:
        raise ValueError(f"{scale!r} has no unit for the novelty source {novelty_source!r}: use 'raw'")
    mu = float(unit or 0.0)
    if not (math.isfinite(mu) and mu > 0):
        made_by = (
            "a trained VAE" if novelty_source == "vae"
            else "measured by `wmvae train` for a predictor with dropout; retrain a checkpoint that lacks it"
        )
        raise ValueError(f"{scale!r} needs the model's {field_name} > 0 ({made_by}), got {unit!r}")


STOP_ITERATIONS = "iterations"
"""Stop reason: the iteration limit was reached (the default, as in DINO-WM)."""
STOP_STD = "std_tol"
"""Stop reason: every element of the sampling std fell below ``std_tol``."""
STOP_PATIENCE = "patience"
"""Stop reason: ``patience`` iterations in a row without a cost improvement."""
STOP_CANCELLED = "cancelled"
"""Stop reason: :meth:`wmvae.planning.PlanState.cancel` was called."""


def _as_float_tensor(value: object, name: str) -> Tensor:
    try:
        tensor = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"PlanProblem.{name} must be an array of numbers: {exc}") from None
    if tensor.dtype == torch.bool or tensor.is_complex():
        raise ValueError(f"PlanProblem.{name} must hold real numbers, got dtype {tensor.dtype}")
    return tensor.to(torch.float32)


def _check_finite(tensor: Tensor, name: str, *, allow_inf: bool = False) -> None:
    bad = torch.isnan(tensor) if allow_inf else ~torch.isfinite(tensor)
    if bool(bad.any()):
        what = "NaN" if allow_inf else "NaN or infinite values"
        raise ValueError(f"PlanProblem.{name} contains {what}")


@dataclass
class PlanProblem:
    """One CEM planning problem (Algorithm 1 with the eq. 4 cost).

    The defaults are DINO-WM's CEM (horizon 5, 300 samples, top-k 30, 30 iterations, sigma
    init 1) with the novelty term off (``novelty_weight=0``) and no early stopping.
    Tensors may be given as torch tensors or numpy arrays; they are stored as float32.
    Model-independent checks run on construction, shape checks against a model in
    :meth:`validate`; both raise ``ValueError`` naming the field.
    """

    z_start: Tensor
    """(H, N, D) latent history, oldest first; (N, D) is accepted for H = 1."""
    z_goal: Tensor
    """(N, D) goal latent."""
    horizon: int = 5
    """T: model steps planned."""
    samples: int = 300
    """Trajectories drawn per CEM iteration (sample 0 is the current mean)."""
    topk: int = 30
    """Elites (lowest eq. 4 cost) that refit the mean and std."""
    iterations: int = 30
    """Upper limit on CEM iterations."""
    novelty_weight: float = 0.0
    """w in eq. 4: weight of the summed per-step novelty. 0 is DINO-WM."""
    seed: int = 0
    """Seed of this problem's own generator: same seed, same samples, whatever else is planned alongside."""
    warm_start: Tensor | None = None
    """(T', A) normalised initial mean; T' < horizon is padded with the prior mean 0, T' > horizon truncated."""
    warm_elites: Tensor | None = None
    """(E, T', A) normalised trajectories that join the first iteration's candidates after
    sample 0, padded or truncated to the horizon as ``warm_start``: iCEM's elite memory across
    MPC steps (the previous plan's ``elites_normalized``, shifted past what was executed). For
    ``gd`` they are restarts (or seed candidates) 1..E. At most ``samples - 1``."""
    action_low: Tensor | None = None
    """Override of the model's lower action bound in scene units, (A,) or (action_dim,)."""
    action_high: Tensor | None = None
    """Override of the model's upper action bound in scene units, (A,) or (action_dim,)."""
    novelty_scale: str = "raw"
    """How ``novelty_weight`` is read: one of :data:`NOVELTY_SCALES` (``raw`` is the paper's)."""
    init_std: float = 1.0
    """Initial std of the sampling distribution in normalised units (Algorithm 1: N(0, 1))."""
    clip_samples: bool = True
    """Clamp every sample to the action bounds before it is rolled out, so that the cost
    ranks the actions that can actually be executed (DINO-WM does not clamp)."""
    std_tol: float = 0.0
    """Stop once every element of the std is below this (0: off)."""
    patience: int | None = None
    """Stop after this many iterations in a row whose best cost did not improve the best so
    far by more than ``min_improvement`` (None: off)."""
    min_improvement: float = 0.0
    """Absolute cost decrease that counts as an improvement for ``patience``."""
    planner: str = "cem"
    """Which planner of :data:`wmvae.planning.PLANNERS` solves it ('cem', 'icem', 'mppi', 'gd', 'lm')."""
    options: Any = None
    """That planner's own settings: a map of names to numbers, or its options dataclass (None:
    its defaults). Stored as the planner's options dataclass."""

    def __post_init__(self) -> None:
        self._check_settings()

        from wmvae.planning.registry import parse_options  # the registry imports the planners, which import this

        try:
            self.options = parse_options(self.planner, self.options, self.samples)
        except ValueError as exc:
            raise ValueError(f"PlanProblem.{exc}") from None

        self._check_latents()
        self._check_action_bounds()

    def _check_settings(self) -> None:
        """Check the counts and weights, stored as int and float."""
        for name in ("horizon", "samples", "topk", "iterations", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"PlanProblem.{name} must be an integer, got {value!r}")
            setattr(self, name, int(value))
        if self.horizon < 1:
            raise ValueError(f"PlanProblem.horizon must be >= 1, got {self.horizon}")
        if self.samples < 1:
            raise ValueError(f"PlanProblem.samples must be >= 1, got {self.samples}")
        if not 1 <= self.topk <= self.samples:
            raise ValueError(f"PlanProblem.topk must be in [1, samples={self.samples}], got {self.topk}")
        if self.iterations < 1:
            raise ValueError(f"PlanProblem.iterations must be >= 1, got {self.iterations}")
        for name in ("novelty_weight", "init_std", "std_tol", "min_improvement"):
            try:
                value = float(getattr(self, name))
            except (TypeError, ValueError):
                value = math.nan
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"PlanProblem.{name} must be a finite number >= 0, got {getattr(self, name)!r}")
            setattr(self, name, value)
        if self.init_std == 0:
            raise ValueError("PlanProblem.init_std must be > 0")
        try:  # the name only: the model's half of the rule waits for validate()
            check_novelty_scale(self.novelty_scale, 0.0, 0.0)
        except ValueError as exc:
            raise ValueError(f"PlanProblem.novelty_scale {exc}") from None
        if self.patience is not None:
            if isinstance(self.patience, bool) or not isinstance(self.patience, (int, np.integer)) or self.patience < 1:
                raise ValueError(f"PlanProblem.patience must be None or an integer >= 1, got {self.patience!r}")
            self.patience = int(self.patience)

    def _check_latents(self) -> None:
        """Check z_start, z_goal and the warm start, stored as float32 tensors (z_start as (H, N, D))."""
        self.z_start = _as_float_tensor(self.z_start, "z_start")
        if self.z_start.ndim == 2:
            self.z_start = self.z_start[None]
        if self.z_start.ndim != 3:
            raise ValueError(f"PlanProblem.z_start must be (H, N, D), got shape {tuple(self.z_start.shape)}")
        _check_finite(self.z_start, "z_start")
        self.z_goal = _as_float_tensor(self.z_goal, "z_goal")
        if self.z_goal.ndim != 2:
            raise ValueError(f"PlanProblem.z_goal must be (N, D), got shape {tuple(self.z_goal.shape)}")
        _check_finite(self.z_goal, "z_goal")
        if tuple(self.z_goal.shape) != tuple(self.z_start.shape[1:]):
            raise ValueError(
                f"PlanProblem.z_goal shape {tuple(self.z_goal.shape)} does not match z_start's latent shape "
                f"{tuple(self.z_start.shape[1:])}"
            )
        if self.warm_start is not None:
            self.warm_start = _as_float_tensor(self.warm_start, "warm_start")
            if self.warm_start.ndim != 2:
                raise ValueError(f"PlanProblem.warm_start must be (T', A), got shape {tuple(self.warm_start.shape)}")
            _check_finite(self.warm_start, "warm_start")
        if self.warm_elites is not None:
            self.warm_elites = _as_float_tensor(self.warm_elites, "warm_elites")
            if self.warm_elites.ndim != 3 or 0 in self.warm_elites.shape:
                raise ValueError(f"PlanProblem.warm_elites must be (E, T', A), got shape {tuple(self.warm_elites.shape)}")
            if self.warm_elites.shape[0] > self.samples - 1:
                raise ValueError(
                    f"PlanProblem.warm_elites may hold at most samples - 1 = {self.samples - 1} trajectories "
                    f"(sample 0 is the mean), got {self.warm_elites.shape[0]}"
                )
            _check_finite(self.warm_elites, "warm_elites")

    def _check_action_bounds(self) -> None:
        """Check the action bound overrides, stored as flat float32 tensors; given together or not at all."""
        for name in ("action_low", "action_high"):
            value = getattr(self, name)
            if value is not None:
                tensor = _as_float_tensor(value, name).reshape(-1)
                if tensor.numel() == 0:
                    raise ValueError(f"PlanProblem.{name} must not be empty")
                _check_finite(tensor, name, allow_inf=True)
                setattr(self, name, tensor)
        if (self.action_low is None) != (self.action_high is None):
            raise ValueError("PlanProblem.action_low and action_high must be given together")
        if self.action_low is not None:
            if self.action_low.shape != self.action_high.shape:
                raise ValueError(
                    f"PlanProblem.action_low {tuple(self.action_low.shape)} and action_high "
                    f"{tuple(self.action_high.shape)} must have the same length"
                )
            if bool((self.action_low > self.action_high).any()):
                raise ValueError("PlanProblem.action_low must be <= action_high element-wise")

    def validate(self, model: "PlanningModel") -> None:
        """Check the problem against ``model``: latent shapes, history, action width, novelty scale."""
        n, d = (int(v) for v in model.latent_shape)
        h = int(model.history)
        a = int(model.step_action_dim)
        if tuple(self.z_start.shape) != (h, n, d):
            raise ValueError(
                f"PlanProblem.z_start must be (H, N, D) = {(h, n, d)} for this model, got {tuple(self.z_start.shape)}"
            )
        if tuple(self.z_goal.shape) != (n, d):
            raise ValueError(f"PlanProblem.z_goal must be (N, D) = {(n, d)} for this model, got {tuple(self.z_goal.shape)}")
        if self.warm_start is not None and self.warm_start.shape[1] != a:
            raise ValueError(
                f"PlanProblem.warm_start must have A = {a} columns (normalised model-step actions), "
                f"got {self.warm_start.shape[1]}"
            )
        if self.warm_elites is not None and self.warm_elites.shape[2] != a:
            raise ValueError(
                f"PlanProblem.warm_elites must have A = {a} columns (normalised model-step actions), "
                f"got {self.warm_elites.shape[2]}"
            )
        if self.action_low is not None and a % self.action_low.numel() != 0:
            raise ValueError(
                f"PlanProblem.action_low/action_high must have A = {a} entries or a divisor of A "
                f"(one environment action, tiled frameskip times), got {self.action_low.numel()}"
            )
        try:
            check_novelty_scale(
                self.novelty_scale, self.novelty_weight, novelty_unit(model)[1], getattr(model, "novelty_source", "vae")
            )
        except ValueError as exc:
            raise ValueError(f"PlanProblem.novelty_scale {exc}") from None

    def novelty_divisor(self, model: "PlanningModel") -> float:
        """What ``novelty_weight`` is divided by to give eq. 4's raw weight (see :data:`NOVELTY_SCALES`);
        ``inf`` (no novelty term) for a calibrated problem whose start is its goal."""
        if self.novelty_scale == "raw" or self.novelty_weight == 0:
            return 1.0
        mu = novelty_unit(model)[1]
        if self.novelty_scale == "train_mean":
            return mu
        start_goal_cost = float((self.z_start[-1] - self.z_goal).pow(2).mean())
        return self.horizon * mu / start_goal_cost if start_goal_cost > 0 else math.inf


@dataclass
class Plan:
    """The answer to one :class:`PlanProblem`.

    The returned trajectory is the lowest-cost sample the CEM evaluated in any iteration.
    Sample 0 of every iteration is the current mean, so it is never worse (under the model)
    than any mean the CEM has evaluated; the final refitted mean is given too
    (``final_mean``, DINO-WM's output).
    """

    actions: np.ndarray
    """(T, A) float32 in scene units, clipped to the action bounds."""
    actions_normalized: np.ndarray
    """(T, A) float32 normalised: the trajectory that was rolled out (warm start for MPC)."""
    total_cost: float
    """eq. 4: goal_cost + novelty_cost of the returned trajectory."""
    goal_cost: float
    """L_g = MSE(z_T, z_goal) of the returned trajectory."""
    novelty_cost: float
    """w * sum_t L_r(z_t), w as the problem's ``novelty_scale`` reads it; 0 when w = 0."""
    novelty: np.ndarray
    """(T,) raw L_r of each predicted latent z_1..z_T of the returned trajectory."""
    iterations: int
    """CEM iterations run."""
    stop_reason: str
    """'iterations', 'std_tol', 'patience' or 'cancelled'."""
    wall_time_s: float
    """Seconds from :meth:`CEMPlanner.start` to the last iteration (shared with batch partners)."""
    seed: int
    final_mean: np.ndarray
    """(T, A) normalised mean of the sampling distribution after the last refit."""
    final_std: np.ndarray
    """(T, A) normalised element-wise std after the last refit."""
    elite_indices: np.ndarray
    """(K,) int64 sample indices of the last iteration's elites, lowest cost first."""
    elite_costs: np.ndarray
    """(K,) float64 eq. 4 costs of those elites."""
    cost_history: list[float] = field(default_factory=list)
    """Best cost of each iteration."""
    elites: np.ndarray | None = None
    """(K', T, A) float32 scene units: the elites the planner would carry into another
    iteration, lowest cost first (iCEM's kept elites, gd's with keep_elites; None for planners that keep none)."""
    elites_normalized: np.ndarray | None = None
    """(K', T, A) the same, normalised: shifted past the executed actions, the next MPC plan's
    ``warm_elites``."""
    predicted_latents: Tensor | None = None
    """(T, N, D) latents the model predicted for the returned trajectory (for decoding)."""

    @property
    def converged(self) -> bool:
        """True when a convergence criterion, not the iteration limit, stopped the CEM."""
        return self.stop_reason in (STOP_STD, STOP_PATIENCE)
