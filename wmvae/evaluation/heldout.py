"""The held-out evaluation itself (:func:`evaluate`) and its report: eval.json, eval.md, skill.png
and the decoded strips. :mod:`wmvae.evaluation` says what is measured and why.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from wmvae.checkpoint import load_checkpoint
from wmvae.evaluation.novelty import POLICY_FAMILIES, rollout_novelty
from wmvae.training.cache import cached_latents
from wmvae.training.data import open_training_data
from wmvae.training.report import _pyplot, _savefig, finite_or_none, save_strip
from wmvae.training.windows import gather_rollouts, max_rollout_steps, step_actions, window_starts

if TYPE_CHECKING:
    from wmvae.config import WorldModelConfig
    from wmvae.training.data import TrainingData
    from wmvae.world_model import WorldModel

log = logging.getLogger(__name__)

EVAL_JSON = "eval.json"
EVAL_MD = "eval.md"
SKILL_PNG = "skill.png"
CHUNK = 256
# What a model that plans should reach (the targets of the project's world-model work).
TARGETS = {"skill_1": 0.5, "skill_5": 0.3, "top10_share": 0.95}
NOVELTY_TARGET = 0.9
"""The smallest AUROC, over families and steps, of a novelty score that keeps plans in distribution."""


@dataclass
class EvalConfig:
    """Options of one evaluation."""

    horizon: int = 5
    """K: steps of the open-loop rollouts (cut to what the episodes allow)."""
    candidates: int = 64
    """Actions ranked per transition (the recorded one included)."""
    transitions: int = 256
    """At most this many held-out one-step transitions are ranked (evenly spaced)."""
    strips: int = 2
    """Episodes drawn as decoded strips."""
    seed: int = 0
    bootstrap: int = 1000
    """Resamples of episodes for the confidence intervals."""
    precision: str = "float32"
    """Inference precision of the predictor (float32, bfloat16 or auto)."""
    cache_dir: str = ""
    novelty: bool = True
    """Measure the novelty AUROC of rollouts (needs the run's VAE)."""
    dropout_samples: int = 0
    """With S >= 2, also the AUROCs of the predictor's dropout disagreement over S rollouts (0: off)."""

    def __post_init__(self) -> None:
        for name in ("horizon", "candidates", "transitions", "bootstrap"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.candidates < 2:
            raise ValueError(f"candidates must be >= 2 (the recorded action and at least one other), got {self.candidates}")
        if self.strips < 0:
            raise ValueError(f"strips must be >= 0, got {self.strips}")
        if self.dropout_samples < 0 or self.dropout_samples == 1:
            raise ValueError(f"dropout_samples must be 0 (off) or >= 2 (a variance over samples), got {self.dropout_samples}")


@dataclass
class EvalReport:
    """What :func:`evaluate` measured; ``to_dict`` is eval.json."""

    run_dir: str
    data: str
    out_dir: str
    scene: str
    encoder: str
    encoder_random_init: bool
    episodes: int
    windows: int
    horizon: int
    mse_model: list[float]
    mse_copy: list[float]
    skill: list[float]
    skill_ci: list[list[float]]
    skill_1_moving_half: float
    rank_candidates: int
    rank_transitions: int
    rank_median: float
    rank_mean: float
    top10_share: float
    top10_chance: float
    same_data_as_training: bool
    data_sha256: str = ""
    """Content hash of the held-out data: two reports compare pairwise only on the same data."""
    per_episode: dict[str, Any] = field(default_factory=dict)
    """Per held-out episode (E entries): ``episode`` its index, ``windows`` its rollout windows,
    ``sum_mse_model`` / ``sum_mse_copy`` (E, K) the sums of its windows' MSEs, from which any
    subset's skill follows (:func:`paired_skill_difference`)."""
    files: dict[str, str] = field(default_factory=dict)
    targets: dict[str, dict[str, Any]] = field(default_factory=dict)
    novelty: dict[str, Any] | None = None
    """:func:`wmvae.evaluation.novelty.rollout_novelty`'s report; None without a VAE."""
    dropout_novelty: dict[str, Any] | None = None
    """The same report for the predictor's dropout disagreement; None unless asked for."""
    top10_share_moving_half: float | None = None
    """``top10_share`` over the ranked transitions whose recorded action changed the latent most
    (at or above the median MSE of copying); ``top10_share_still_half`` over the others. Where an
    action barely moves the scene, other candidates that also miss it are as right, so a low
    share there may say the candidates are alike rather than that the model is wrong."""
    top10_share_still_half: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _episode_sums(err_model: np.ndarray, err_copy: np.ndarray, episode_of: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per episode: (E,) its index, (E,) its window count, (E, K) the sums of its windows' MSEs
    of the model and of copying. err_model, err_copy: (W, K); episode_of: (W,)."""
    episodes, inverse, counts = np.unique(episode_of, return_inverse=True, return_counts=True)
    sum_m = np.zeros((len(episodes), err_model.shape[1]))
    sum_c = np.zeros_like(sum_m)
    np.add.at(sum_m, inverse, err_model)
    np.add.at(sum_c, inverse, err_copy)
    return episodes, counts, sum_m, sum_c


def _bootstrap_skill(err_model: np.ndarray, err_copy: np.ndarray, episode_of: np.ndarray, draws: int, seed: int) -> np.ndarray:
    """(K, 2) 95 % interval of the skill per horizon, resampling whole episodes.

    err_model, err_copy: (W, K) per-window MSEs; episode_of: (W,) episode of each window.
    """
    _, _, sum_m, sum_c = _episode_sums(err_model, err_copy, episode_of)
    e = len(sum_m)
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, e, size=(draws, e))
    skills = 1.0 - sum_m[picks].sum(1) / np.maximum(sum_c[picks].sum(1), 1e-30)  # (draws, K)
    return np.stack([np.quantile(skills, 0.025, axis=0), np.quantile(skills, 0.975, axis=0)], axis=1)


def _chunked(fn, n: int, chunk: int = CHUNK) -> torch.Tensor:
    return torch.cat([fn(slice(i, min(i + chunk, n))) for i in range(0, n, chunk)])


@torch.no_grad()
def evaluate(run_dir: str | Path, data_path: str | Path, out: str | Path | None = None, cfg: EvalConfig | None = None) -> EvalReport:
    """Evaluate the checkpoint in ``run_dir`` on the episodes of ``data_path``; write the report into ``out``."""
    cfg = cfg or EvalConfig()
    run_dir = Path(run_dir)
    # The decoder only draws the strips: a run without one (stopped early) is still evaluated.
    decoder_ok = (run_dir / "decoder.safetensors").is_file()
    vae_ok = cfg.novelty and (run_dir / "vae.safetensors").is_file()
    parts = ("transition",) + (("vae",) if vae_ok else ()) + (("decoder",) if decoder_ok else ())
    model = load_checkpoint(run_dir, parts=parts)
    model.set_inference_dtype(cfg.precision)
    mcfg = model.config
    h, f = mcfg.history, mcfg.frameskip
    out = Path(out) if out is not None else run_dir / f"eval-{Path(data_path).stem}"
    out.mkdir(parents=True, exist_ok=True)

    with open_training_data(data_path) as data:
        horizon, same_data = _check_data(data, mcfg, run_dir, cfg.horizon)
        frames = data.num_frames
        latents, _ = cached_latents(
            model.encoder, data.images, data_sha256=data.sha256, cache_dir=cfg.cache_dir or None, precision="auto", progress=False
        )
        acts = model.normalize_actions(torch.as_tensor(step_actions(data.actions, f), dtype=torch.float32))
        episodes = np.arange(data.num_episodes)
        index = window_starts(episodes, frames, h, f, extra_steps=horizon - 1)
        zh, past, a, target = gather_rollouts(latents, acts, index, h, f, horizon)
        skill = _skill(model, zh, past, a, target, index[:, 0], cfg)
        ranks = _action_ranks(model, latents, acts, window_starts(episodes, frames, h, f), cfg)
        novelty = dropout_novelty = None
        if vae_ok or cfg.dropout_samples:
            particles = np.asarray(data.dataset.particles)
            start_particles = particles[index[:, 0], index[:, 1] + (h - 1) * f]  # (W, P, 3) at the last history frame
            probe = functools.partial(
                rollout_novelty, model, zh, past, a, start_particles, index[:, 0], seed=cfg.seed, bootstrap=cfg.bootstrap,
                chunked=_chunked, in_distribution=POLICY_FAMILIES.get(mcfg.scene, ()),
            )
            novelty = probe() if vae_ok else None
            dropout_novelty = probe(dropout_samples=cfg.dropout_samples) if cfg.dropout_samples else None
        data_sha256 = data.sha256
        files = {"json": EVAL_JSON, "markdown": EVAL_MD, "skill": SKILL_PNG}
        if decoder_ok:
            files.update(_save_strips(model, data, latents, acts, episodes[: cfg.strips], horizon, out))

    report = EvalReport(
        run_dir=str(run_dir), data=str(data_path), out_dir=str(out), scene=mcfg.scene,
        encoder=f"{getattr(model.encoder, 'readout_name', mcfg.encoder.name)} ({mcfg.encoder_weights_source})",
        encoder_random_init=model.encoder_random_init, episodes=int(len(episodes)), windows=int(len(index)),
        horizon=int(horizon), **skill, **ranks, same_data_as_training=same_data, data_sha256=data_sha256, files=files, novelty=novelty,
        dropout_novelty=dropout_novelty,
    )
    report.targets = _targets(report)
    _write(report, out)
    _plot_skill(report, out / SKILL_PNG)
    return report


def _check_data(data: "TrainingData", mcfg: "WorldModelConfig", run_dir: Path, horizon: int) -> tuple[int, bool]:
    """Refuse a data set the model cannot be evaluated on; the rollout steps its episodes allow
    (``horizon`` at most) and whether it is the model's training data."""
    h, f = mcfg.history, mcfg.frameskip
    if data.scene != mcfg.scene:
        raise ValueError(f"data set {data.path} is from scene {data.scene!r}, but the model in {run_dir} was trained on {mcfg.scene!r}")
    if int(data.actions.shape[-1]) != mcfg.action_dim:
        raise ValueError(f"data set {data.path} has {data.actions.shape[-1]} numbers per action, the model {mcfg.action_dim}")
    same_data = bool(mcfg.data_sha256) and data.sha256 == mcfg.data_sha256
    if same_data:
        log.warning("%s is the data set the model was trained on: these figures are not held-out", data.path)
    frames = data.num_frames
    horizon = min(horizon, max_rollout_steps(frames, h, f))
    if horizon < 1:
        raise ValueError(f"data set {data.path}: episodes of {frames} frames allow no rollout with history {h}, frameskip {f}")
    return horizon, same_data


def _skill(
    model: "WorldModel", zh: torch.Tensor, past: torch.Tensor, a: torch.Tensor, target: torch.Tensor,
    episode_of: np.ndarray, cfg: EvalConfig,
) -> dict[str, Any]:
    """The open-loop skill fields of :class:`EvalReport`: the K-step rollouts of the windows
    against copying the last latent, with the bootstrap interval over episodes.

    zh: (W, H, N, D) histories, past: (W, H-1, A) their actions, a: (W, K, A) the recorded
    actions, target: (W, K, N, D) the latents they led to; episode_of: (W,) episode of each window.
    """
    pred = _chunked(lambda s: model.rollout(zh[s], a[s], past[s]).float(), len(zh))
    err_model = (pred - target).pow(2).mean(dim=(2, 3)).numpy().astype(np.float64)  # (W, K)
    err_copy = (zh[:, -1:] - target).pow(2).mean(dim=(2, 3)).numpy().astype(np.float64)
    mse_model, mse_copy = err_model.mean(0), err_copy.mean(0)
    skill = 1.0 - mse_model / np.maximum(mse_copy, 1e-30)
    ci = _bootstrap_skill(err_model, err_copy, episode_of, cfg.bootstrap, cfg.seed)
    moving = _moving_half(err_copy[:, 0])
    skill_moving = 1.0 - err_model[moving, 0].mean() / max(err_copy[moving, 0].mean(), 1e-30)
    ids, counts, sum_m, sum_c = _episode_sums(err_model, err_copy, episode_of)
    return {
        "mse_model": [float(v) for v in mse_model], "mse_copy": [float(v) for v in mse_copy],
        "skill": [float(v) for v in skill], "skill_ci": [[float(lo), float(hi)] for lo, hi in ci],
        "skill_1_moving_half": float(skill_moving),
        "per_episode": {
            "episode": [int(v) for v in ids], "windows": [int(v) for v in counts],
            "sum_mse_model": sum_m.tolist(), "sum_mse_copy": sum_c.tolist(),
        },
    }


def _moving_half(copy_mse: np.ndarray) -> np.ndarray:
    """(W,) bool: the half of the transitions that changed the scene most, by their (W,) one-step
    MSE of copying the last latent (at or above its median)."""
    return copy_mse >= np.median(copy_mse)


def paired_skill_difference(a: dict[str, Any], b: dict[str, Any], draws: int = 10000, seed: int = 0) -> dict[str, Any]:
    """Skill of report ``b`` minus that of report ``a`` (eval.json dicts) per horizon, with a 95 %
    interval from resampling the held-out episodes jointly (both models scored on each draw's
    episodes), and the share of draws where b is not better.

    Both reports must hold ``per_episode`` sums over the same data (``data_sha256``) and
    episodes; older reports without them are refused with the command that remakes them.
    """
    for name, r in (("A", a), ("B", b)):
        if not r.get("per_episode") or not r.get("data_sha256"):
            raise ValueError(f"report {name} ({r.get('out_dir', '?')}) has no per-episode errors: re-run `wmvae eval` on it")
    if a["data_sha256"] != b["data_sha256"]:
        raise ValueError(f"the reports score different data (sha256 {a['data_sha256'][:12]} against {b['data_sha256'][:12]})")
    pa, pb = a["per_episode"], b["per_episode"]
    if pa["episode"] != pb["episode"] or pa["windows"] != pb["windows"]:
        raise ValueError("the reports score different episodes or windows of the same data (another horizon or history?)")
    k = min(len(a["skill"]), len(b["skill"]))
    ma, ca = np.asarray(pa["sum_mse_model"])[:, :k], np.asarray(pa["sum_mse_copy"])[:, :k]
    mb, cb = np.asarray(pb["sum_mse_model"])[:, :k], np.asarray(pb["sum_mse_copy"])[:, :k]
    e = len(ma)
    picks = np.random.default_rng(seed).integers(0, e, size=(draws, e))

    def skill(m: np.ndarray, c: np.ndarray, rows) -> np.ndarray:
        return 1.0 - m[rows].sum(-2) / np.maximum(c[rows].sum(-2), 1e-30)

    everything = np.arange(e)
    diff = skill(mb, cb, everything) - skill(ma, ca, everything)  # (K,)
    draws_diff = skill(mb, cb, picks) - skill(ma, ca, picks)  # (draws, K)
    return {
        "episodes": e,
        "skill_a": skill(ma, ca, everything).tolist(),
        "skill_b": skill(mb, cb, everything).tolist(),
        "difference": diff.tolist(),
        "ci": np.stack([np.quantile(draws_diff, 0.025, axis=0), np.quantile(draws_diff, 0.975, axis=0)], axis=1).tolist(),
        "share_b_not_better": (draws_diff <= 0).mean(axis=0).tolist(),
    }


def _action_ranks(model: "WorldModel", latents: torch.Tensor, acts: torch.Tensor, one: np.ndarray, cfg: EvalConfig) -> dict[str, Any]:
    """The action-identifiability fields of :class:`EvalReport`: the rank of the recorded action
    among ``cfg.candidates`` by the model's one-step cost, for at most ``cfg.transitions`` windows.

    latents: (E, T, N, D); acts: (E, T-F, A) normalised model-step actions; one: (M, 2) the
    (episode, start) of every one-step window.
    """
    h, f = model.config.history, model.config.frameskip
    pick = np.unique(np.linspace(0, len(one) - 1, min(cfg.transitions, len(one))).round().astype(np.int64))
    zt, pt, at, nxt = gather_rollouts(latents, acts, one[pick], h, f, 1)
    pool = acts[one[:, 0], one[:, 1] + h - 1]  # (M, A): the action each one-step window takes
    rng = np.random.default_rng(cfg.seed)
    m, c = len(pick), min(cfg.candidates, len(one))
    ranks = np.empty(m, dtype=np.int64)
    moving = _moving_half((nxt[:, 0].float() - zt[:, -1].float()).pow(2).mean(dim=(1, 2)).numpy())
    for i in range(m):
        others = rng.choice(np.delete(np.arange(len(one)), pick[i]), size=c - 1, replace=len(one) - 1 < c - 1)
        cand = torch.cat([at[i, :1], pool[torch.as_tensor(others)]])[:, None]  # (C, 1, A); 0 is the recorded one
        z_c = zt[i : i + 1].expand(c, -1, -1, -1)
        past_c = pt[i : i + 1].expand(c, -1, -1)
        costs = (model.rollout(z_c, cand, past_c)[:, 0].float() - nxt[i, 0]).pow(2).mean(dim=(1, 2))
        ranks[i] = 1 + int((costs[1:] < costs[0]).sum())
    top = max(1, int(math.floor(0.1 * c)))
    return {
        "rank_candidates": int(c), "rank_transitions": int(m), "rank_median": float(np.median(ranks)),
        "rank_mean": float(ranks.mean()), "top10_share": float((ranks <= top).mean()), "top10_chance": top / c,
        "top10_share_moving_half": float((ranks[moving] <= top).mean()),
        "top10_share_still_half": float((ranks[~moving] <= top).mean()) if (~moving).any() else None,
    }


def _save_strips(
    model: "WorldModel", data: "TrainingData", latents: torch.Tensor, acts: torch.Tensor, episodes: np.ndarray, horizon: int, out: Path
) -> dict[str, str]:
    """Draw each of ``episodes`` as a decoded strip (frames, decoded latents, decoded open-loop
    prediction) into ``out``; returns the report's ``files`` entries of the strips."""
    h, f = model.config.history, model.config.frameskip
    files: dict[str, str] = {}
    for e in episodes:
        sel = np.array([[int(e), 0]])
        zs, ps, as_, _ = gather_rollouts(latents, acts, sel, h, f, horizon)
        p = model.rollout(zs, as_, ps)[0]
        t = torch.as_tensor(np.arange(h + horizon) * f)
        true_frames = np.stack([data.frame(int(e), int(k)) for k in t])
        x = model.encoder.preprocess(true_frames).float()
        shown = ((x * 0.5 + 0.5) * 255).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
        name = f"strip_ep{int(e):03d}.png"
        save_strip(
            shown, model.decode(latents[int(e), t]).numpy(), model.decode(p).numpy(), out / name, history=h,
            title=f"held-out episode {int(e)}: open-loop rollout of {horizon} steps under the recorded actions",
        )
        files[f"strip_{int(e)}"] = name
    return files


def _targets(r: EvalReport) -> dict[str, dict[str, Any]]:
    """Each target against what was measured; the 5-step one only where the episodes allow 5 steps."""
    measured = {"skill_1": r.skill[0], "skill_5": r.skill[4] if len(r.skill) >= 5 else None, "top10_share": r.top10_share}
    targets = dict(TARGETS)
    if r.novelty is not None:
        measured["novelty_min_auroc"] = r.novelty["min_auroc"]
        targets["novelty_min_auroc"] = NOVELTY_TARGET
    return {
        k: {"target": v, "measured": measured[k], "met": measured[k] is not None and bool(measured[k] >= v)}
        for k, v in targets.items()
    }


def summary_lines(r: EvalReport) -> list[str]:
    """The printed summary (also the top of eval.md)."""
    lines = [
        f"world model {r.run_dir} on {r.episodes} episodes of {r.data} (scene {r.scene}, encoder {r.encoder})",
        "  open-loop skill vs copying the last latent (1 - MSE_model / MSE_copy), 95% CI over episodes:",
    ]
    for k, (s, (lo, hi)) in enumerate(zip(r.skill, r.skill_ci), start=1):
        lines.append(f"    k={k}: {s:+.3f} [{lo:+.3f}, {hi:+.3f}]   MSE model {r.mse_model[k - 1]:.4g}, copy {r.mse_copy[k - 1]:.4g}")
    lines.append(f"    k=1 on the half of the transitions that changed most: {r.skill_1_moving_half:+.3f}")
    lines.append(
        f"  recorded action among {r.rank_candidates} candidates ({r.rank_transitions} transitions): median rank "
        f"{r.rank_median:g}, top 10 % in {100 * r.top10_share:.0f} % (chance {100 * r.top10_chance:.0f} %)"
    )
    if r.top10_share_moving_half is not None:
        still = "n/a" if r.top10_share_still_half is None else f"{100 * r.top10_share_still_half:.0f} %"
        lines.append(f"    top 10 % on the half of those transitions that changed most: {100 * r.top10_share_moving_half:.0f} %, "
                     f"on the other half: {still}")
    for nov in (r.novelty, r.dropout_novelty):
        if nov is None:
            continue
        lines.append(
            f"  novelty AUROC of the {nov['score']}, rollouts under out-of-distribution vs recorded actions, "
            f"steps 1..{nov['steps']} (sum: eq. 4's sum over the steps):"
        )
        for family, v in nov["families"].items():
            steps = " ".join(f"{x:.2f}" for x in v["auroc"])
            own = "   (the data policy's own actions on this scene: not in the target)" if family in nov.get("in_distribution", ()) else ""
            lines.append(f"    {family:<7} {steps}   sum {v['auroc_sum']:.2f} [{v['auroc_sum_ci'][0]:.2f}, {v['auroc_sum_ci'][1]:.2f}]{own}")
    met = ", ".join(
        f"{k} {v['measured']:.3f} {'>=' if v['met'] else '<'} {v['target']}" if v["measured"] is not None
        else f"{k} n/a (episodes allow {r.horizon} steps)"
        for k, v in r.targets.items()
    )
    lines.append(f"  targets: {met}")
    if r.encoder_random_init:
        lines.append(f"  NOTE: RANDOM-INIT encoder, not a pretrained {r.encoder.split(' ')[0]}")
    if r.same_data_as_training:
        lines.append("  WARNING: this is the training data set, not held-out episodes")
    return lines


def _write(r: EvalReport, out: Path) -> None:
    def atomic(path: Path, text: str) -> None:
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)

    atomic(out / EVAL_JSON, json.dumps(r.to_dict(), indent=2, default=finite_or_none))
    rows = ["| k | skill | 95% CI | MSE model | MSE copy-last |", "|---|---|---|---|---|"]
    for k, (s, (lo, hi)) in enumerate(zip(r.skill, r.skill_ci), start=1):
        rows.append(f"| {k} | {s:.3f} | [{lo:.3f}, {hi:.3f}] | {r.mse_model[k - 1]:.4g} | {r.mse_copy[k - 1]:.4g} |")
    body = ["# World-model evaluation", "", "```", *summary_lines(r), "```", "", *rows, ""]
    for nov in (r.novelty, r.dropout_novelty):
        if nov is None:
            continue
        steps = nov["steps"]
        body += [
            f"Novelty AUROC of the {nov['score']} (out-of-distribution family vs recorded actions; {nov['windows']} windows, "
            "95% CI over episodes):",
            "",
            "| family | " + " | ".join(f"step {k}" for k in range(1, steps + 1)) + " | sum |",
            "|---|" + "---|" * (steps + 1),
        ]
        for family, v in nov["families"].items():
            cells = [f"{x:.2f} [{lo:.2f}, {hi:.2f}]" for x, (lo, hi) in zip(v["auroc"], v["auroc_ci"])]
            name = f"{family} (in distribution here)" if family in nov.get("in_distribution", ()) else family
            body.append(f"| {name} | " + " | ".join(cells) + f" | {v['auroc_sum']:.2f} [{v['auroc_sum_ci'][0]:.2f}, {v['auroc_sum_ci'][1]:.2f}] |")
        body.append("")
    body += [f"![skill per horizon]({SKILL_PNG})", ""] + [f"![{k}]({v})" for k, v in r.files.items() if k.startswith("strip_")]
    atomic(out / EVAL_MD, "\n".join(body) + "\n")


def _plot_skill(r: EvalReport, path: Path) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.5, 3.2), layout="constrained")
    k = np.arange(1, len(r.skill) + 1)
    lo, hi = np.array(r.skill_ci).T
    ax.plot(k, r.skill, "o-", label="model")
    ax.fill_between(k, lo, hi, alpha=0.25)
    ax.axhline(0.0, color="grey", lw=1, ls="--", label="copy last latent")
    ax.set_xlabel("open-loop steps k")
    ax.set_ylabel("skill (1 - MSE / MSE copy)")
    ax.set_title(f"{r.scene}: {r.episodes} held-out episodes", fontsize=9)
    ax.legend(fontsize=8)
    _savefig(fig, path)
    plt.close(fig)
