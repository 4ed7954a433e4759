"""How a sampling planner of the CEM family draws its candidates: CEM and iCEM.

Both refit a diagonal Gaussian on the ``topk`` lowest-cost samples of each iteration
(:mod:`wmvae.planning.cem`); they differ only in what this module decides per problem and
iteration:

- how many samples to draw (:meth:`CEMOptions.population`),
- the noise they are drawn with (:meth:`CEMOptions.noise`),
- how many of the previous iteration's elites re-enter the candidates (:meth:`CEMOptions.kept_elites`),
- how the elites refit the mean and std (:meth:`CEMOptions.elite_weights`, :attr:`CEMOptions.refit_std`).

iCEM (Pinneri et al., "Sample-efficient cross-entropy method for real-time planning",
CoRL 2020) draws temporally correlated ("coloured", power spectrum 1/f^beta) noise, keeps a
fraction of the elites across iterations and shrinks the population geometrically, so that
later, narrower iterations cost less. Its elite memory across MPC steps is the plan's
``elites_normalized``, shifted past the executed actions into the next problem's
``warm_elites`` (:mod:`wmvae.planning.mpc` does it). As iCEM does, and unlike DINO-WM's CEM,
which executes the final mean, every planner of the family answers the best trajectory it
evaluated (the mean is sample 0 of each iteration, so it is never worse in the model).

Shapes: ``S`` samples, ``T`` horizon, ``A`` numbers in one model-step action.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


class OptionError(ValueError):
    """A planner option that is unknown or out of range; ``option`` is its name."""

    def __init__(self, option: str, message: str) -> None:
        super().__init__(f"options.{option} {message}")
        self.option = option


@dataclass(frozen=True)
class CEMOptions:
    """CEM (Algorithm 1, as DINO-WM): every iteration draws ``samples`` white-noise samples.

    Its settings (samples, top-k, iterations, initial std, stopping) are the problem's own
    fields, shared by the whole family; this type has no options of its own.
    """

    def population(self, samples: int, topk: int, iteration: int) -> int:
        """Samples to draw in ``iteration`` (0-based) of a problem asking for ``samples``."""
        return samples

    @property
    def refit_std(self) -> bool:
        """Whether the elites refit the std (CEM) or it stays at its initial value (MPPI's default)."""
        return True

    def elite_weights(self, costs: Tensor) -> Tensor | None:
        """Weights (K,) of the elites (in sample-index order, with these costs) in the refit; None: equal."""
        return None

    def noise(self, samples: int, horizon: int, width: int, generator: torch.Generator) -> Tensor:
        """(S, T, A) unit-variance noise drawn on the CPU from ``generator``."""
        return torch.randn(samples, horizon, width, generator=generator)

    def kept_elites(self, topk: int) -> int:
        """How many of the previous iteration's elites join this iteration's candidates."""
        return 0


@dataclass(frozen=True)
class ICEMOptions(CEMOptions):
    """iCEM's three changes to CEM; the defaults are the paper's."""

    noise_beta: float = 2.0
    """beta: exponent of the noise's power spectrum 1/f^beta over the horizon (0: white, as CEM)."""
    population_decay: float = 1.25
    """gamma: iteration i draws max(samples / gamma^i, 2 * topk) samples (1: no decay)."""
    keep_elites: float = 0.3
    """xi: fraction of the previous iteration's elites that join the next iteration's candidates."""

    def __post_init__(self) -> None:
        checks = (
            ("noise_beta", 0.0 <= self.noise_beta <= 4.0, "in [0, 4]"),
            ("population_decay", 1.0 <= self.population_decay <= 10.0, "in [1, 10]"),
            ("keep_elites", 0.0 <= self.keep_elites <= 1.0, "in [0, 1]"),
        )
        for name, ok, wanted in checks:
            value = getattr(self, name)
            if not (math.isfinite(value) and ok):
                raise OptionError(name, f"must be {wanted}, got {value!r}")

    def population(self, samples: int, topk: int, iteration: int) -> int:
        shrunk = int(samples / self.population_decay**iteration)
        return min(samples, max(shrunk, 2 * topk))

    def noise(self, samples: int, horizon: int, width: int, generator: torch.Generator) -> Tensor:
        return colored_noise(samples, horizon, width, self.noise_beta, generator)

    def kept_elites(self, topk: int) -> int:
        return int(self.keep_elites * topk)


@dataclass(frozen=True)
class MPPIOptions(CEMOptions):
    """MPPI (Williams et al., 2017): the mean is the average of the ``topk`` best samples
    weighted by exp(-cost / lambda); set topk = samples for the classic all-sample average.

    The temperature is relative to each iteration's spread of elite costs (lambda =
    ``temperature`` x (max - min)), so one setting suits models whose costs differ in scale.
    """

    temperature: float = 0.1
    """lambda as a fraction of the elites' cost range: small -> the best sample, large -> the plain mean."""
    adapt_std: int = 0
    """1: the weighted elites also refit the std (as CEM); 0: the noise keeps its initial std (classic MPPI)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.temperature) and 1e-4 <= self.temperature <= 100.0):
            raise OptionError("temperature", f"must be in [1e-4, 100], got {self.temperature!r}")
        if self.adapt_std not in (0, 1):
            raise OptionError("adapt_std", f"must be 0 or 1, got {self.adapt_std!r}")

    @property
    def refit_std(self) -> bool:
        return bool(self.adapt_std)

    def elite_weights(self, costs: Tensor) -> Tensor:
        finite = torch.isfinite(costs)
        if not bool(finite.any()):
            return torch.full_like(costs, 1.0 / costs.numel())
        low = costs[finite].min()
        spread = (costs[finite].max() - low).clamp_min(1e-12)
        scaled = torch.where(finite, (costs - low) / (self.temperature * spread), torch.full_like(costs, math.inf))
        return torch.softmax(-scaled, dim=0)  # a diverged (non-finite) elite gets weight 0


def colored_noise(samples: int, horizon: int, width: int, beta: float, generator: torch.Generator) -> Tensor:
    """(S, T, A) Gaussian noise with power spectrum ~ 1/f^beta along T and unit variance per element.

    White noise is shaped in the frequency domain; the zero frequency takes the weight of the
    lowest non-zero one, so that beta > 0 does not put unbounded power into a constant offset.
    A horizon of 3 or less has one non-zero frequency, so its noise is white whatever beta.
    """
    white = torch.randn(samples, width, horizon, generator=generator)
    if beta == 0 or horizon == 1:
        return white.transpose(1, 2).contiguous()
    freqs = torch.fft.rfftfreq(horizon)
    freqs[0] = freqs[1]
    scale = freqs ** (-beta / 2.0)
    # Parseval: the variance of irfft(scale * rfft(white)) is sum over the full spectrum of
    # scale^2 / T; the zero and (for even T) Nyquist bins appear once, the others twice.
    weight = torch.full_like(scale, 2.0)
    weight[0] = 1.0
    if horizon % 2 == 0:
        weight[-1] = 1.0
    variance = float((weight * scale.square()).sum()) / horizon
    shaped = torch.fft.irfft(torch.fft.rfft(white, dim=-1) * scale, n=horizon, dim=-1) / math.sqrt(variance)
    return shaped.transpose(1, 2).contiguous()
