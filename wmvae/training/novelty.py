"""The novelty report: does the VAE score flag what the world model was not trained on?

The paper's premise is that the VAE reconstruction error L_r (eq. 3) is low on latents like
the training data and high elsewhere, so that adding ``w * sum L_r`` to the planning cost
(eq. 4) keeps plans in distribution. The report scores four groups of latents:

    validation      encoded frames of the held-out episodes (in distribution, never trained on)
    predicted_id    one-step predictions from validation frames under their recorded actions
    predicted_ood   one-step predictions from the same frames under out-of-distribution actions:
                    each normalised action dimension +-U(low, high) (default 5 to 10 training
                    standard deviations), far outside the training action range
    other_scene     encoded frames of another scene: a given data set (``--novelty-other-data``,
                    e.g. a few episodes of ``wmvae collect --scene rope``), or else synthetic images made from the validation frames (a third each:
                    colour-inverted, shuffled on the encoder's patch grid, and uniform noise)

and reports AUROC(validation vs predicted_ood) and AUROC(validation vs other_scene): the
probability that a random latent of the second group scores higher than one of the first
(1.0 = perfectly separated, 0.5 = chance). AUROC(validation vs predicted_id) is the
false-alarm side: near 0.5 means in-distribution predictions are not flagged.

Predicted latents are smoother than encoded ones (an MSE-trained predictor regresses to the
mean), so they may score lower than any encoded frame; AUROC(predicted_id vs predicted_ood)
compares predictions with predictions, which is what the planner's cost ranks. The groups
``rollout_id`` / ``rollout_ood`` do the same for the last step of horizon-K open-loop
rollouts (every step's action out of distribution), as the planner sums L_r over a horizon.

    RUN_DIR/novelty_report.json
    RUN_DIR/novelty_hist.png
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from scipy.stats import rankdata

from wmvae.training.data import open_training_data
from wmvae.training.report import _pyplot, _savefig, finite_or_none
from wmvae.training.windows import EVAL_CHUNK, EpisodeSplit, batched, gather_rollouts, max_rollout_steps, subsample, window_starts

if TYPE_CHECKING:
    from wmvae.training.config import TrainConfig
    from wmvae.training.data import TrainingData
    from wmvae.world_model import WorldModel

REPORT_FILE = "novelty_report.json"
HIST_FILE = "novelty_hist.png"

GROUPS = ("validation", "predicted_id", "predicted_ood", "other_scene", "rollout_id", "rollout_ood")


def auroc(negatives: np.ndarray, positives: np.ndarray) -> float:
    """Area under the ROC curve of scores where ``positives`` should be higher.

    Equals the Mann-Whitney U statistic / (n_neg * n_pos): P(pos > neg) + P(pos == neg) / 2,
    computed from mid-ranks so that ties count half.
    """
    neg = np.asarray(negatives, dtype=np.float64).ravel()
    pos = np.asarray(positives, dtype=np.float64).ravel()
    if neg.size == 0 or pos.size == 0:
        return float("nan")
    ranks = rankdata(np.concatenate([neg, pos]))
    rank_sum_pos = ranks[neg.size :].sum()
    u = rank_sum_pos - pos.size * (pos.size + 1) / 2.0
    return float(u / (neg.size * pos.size))


def synthetic_other_scene(images: np.ndarray, grid: int, seed: int) -> tuple[np.ndarray, list[str]]:
    """Images unlike any training frame, made from ``images`` (B, H, W, 3) uint8.

    A third each (in order): colour-inverted (255 - x: same layout, other colours), shuffled
    on a grid x grid block grid (same colours, scrambled layout; ``grid`` is the encoder's
    patch grid so each token sees foreign neighbours) and uniform noise. Returns the images
    (B, H, W, 3) and one kind name per image.
    """
    rng = np.random.default_rng(seed)
    b, h, w, _ = images.shape
    out = np.empty_like(images)
    kinds: list[str] = []
    for i in range(b):
        kind = ("inverted", "patch_shuffled", "noise")[i % 3]
        if kind == "inverted":
            out[i] = 255 - images[i]
        elif kind == "patch_shuffled":
            bh, bw = max(h // grid, 1), max(w // grid, 1)
            gh, gw = h // bh, w // bw
            crop = images[i, : gh * bh, : gw * bw]
            blocks = crop.reshape(gh, bh, gw, bw, 3).transpose(0, 2, 1, 3, 4).reshape(gh * gw, bh, bw, 3)
            blocks = blocks[rng.permutation(gh * gw)]
            shuffled = blocks.reshape(gh, gw, bh, bw, 3).transpose(0, 2, 1, 3, 4).reshape(gh * bh, gw * bw, 3)
            out[i] = images[i]
            out[i, : gh * bh, : gw * bw] = shuffled
        else:
            out[i] = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
        kinds.append(kind)
    return out, kinds


def ood_actions(shape: tuple[int, ...], low: float, high: float, rng: np.random.Generator) -> np.ndarray:
    """Normalised actions with every entry +-U(low, high): far outside the training range."""
    magnitude = rng.uniform(low, high, size=shape)
    sign = rng.choice(np.array([-1.0, 1.0]), size=shape)
    return (magnitude * sign).astype(np.float32)


def summarize(scores: np.ndarray) -> dict[str, Any]:
    s = np.asarray(scores, dtype=np.float64).ravel()
    if s.size == 0:
        return {"n": 0}
    q = np.percentile(s, [5, 50, 95])
    return {
        "n": int(s.size),
        "mean": finite_or_none(s.mean()),
        "std": finite_or_none(s.std()),
        "p05": finite_or_none(q[0]),
        "median": finite_or_none(q[1]),
        "p95": finite_or_none(q[2]),
    }


def plot_histogram(groups: dict[str, np.ndarray], path: str | Path, *, title: str = "") -> Path:
    """Overlaid histograms of log10 novelty scores of every group."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4), layout="constrained")
    values = {k: np.log10(np.clip(np.asarray(v, dtype=np.float64), 1e-12, None)) for k, v in groups.items() if len(v)}
    if values:
        lo = min(v.min() for v in values.values())
        hi = max(v.max() for v in values.values())
        bins = np.linspace(lo, hi if hi > lo else lo + 1.0, 40)
        for name, v in values.items():
            ax.hist(v, bins=bins, alpha=0.45, label=f"{name} (n={v.size})", density=True)
        ax.legend(fontsize=8)
    ax.set_xlabel("log10 VAE novelty score L_r")
    ax.set_ylabel("density")
    if title:
        ax.set_title(title, fontsize=9)
    path = Path(path)
    _savefig(fig, path)
    plt.close(fig)
    return path


def write_report(run_dir: str | Path, groups: dict[str, np.ndarray], info: dict[str, Any]) -> dict[str, Any]:
    """Write novelty_report.json and novelty_hist.png for score ``groups``; returns the report."""
    run_dir = Path(run_dir)
    info = dict(info)
    kinds = info.pop("other_scene_kinds", None)
    val = groups["validation"]
    report: dict[str, Any] = {
        "groups": {name: summarize(scores) for name, scores in groups.items()},
        "auroc": {
            "validation_vs_predicted_ood": finite_or_none(auroc(val, groups["predicted_ood"])),
            "validation_vs_other_scene": finite_or_none(auroc(val, groups["other_scene"])),
            "validation_vs_predicted_id": finite_or_none(auroc(val, groups["predicted_id"])),
            "predicted_id_vs_predicted_ood": finite_or_none(auroc(groups["predicted_id"], groups["predicted_ood"])),
        },
        **info,
    }
    if "rollout_id" in groups and "rollout_ood" in groups:
        report["auroc"]["rollout_id_vs_rollout_ood"] = finite_or_none(auroc(groups["rollout_id"], groups["rollout_ood"]))
    if kinds is not None:
        kinds = np.asarray(kinds)
        other = np.asarray(groups["other_scene"])
        report["auroc_other_scene_by_kind"] = {
            str(k): finite_or_none(auroc(val, other[kinds == k])) for k in sorted(set(kinds.tolist()))
        }
    tmp = run_dir / f"{REPORT_FILE}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(report, indent=2))
    os.replace(tmp, run_dir / REPORT_FILE)
    a = report["auroc"]
    title = (
        f"AUROC val vs OOD actions {a['validation_vs_predicted_ood'] or float('nan'):.3f}, "
        f"val vs other scene {a['validation_vs_other_scene'] or float('nan'):.3f}"
    )
    if info.get("encoder_is_random"):
        title += "\n(random-init encoder, not pretrained DINOv2)"
    plot_histogram(groups, run_dir / HIST_FILE, title=title)
    return report


@torch.no_grad()
def novelty_report(
    model: "WorldModel", tc: "TrainConfig", data: "TrainingData", run_dir: Path,
    latents: torch.Tensor, acts: torch.Tensor, split: EpisodeSplit,
) -> dict[str, Any]:
    """Score the six groups (validation latents, one-step predictions under recorded and OOD
    actions, another scene, and the last step of open-loop rollouts under recorded and OOD
    actions) with the trained VAE and write the report (:func:`write_report`).

    latents: (E, T, N, D) of the whole data set; acts: (E, T-1, a) normalised actions."""
    cfg = model.config
    h, f = cfg.history, cfg.frameskip
    n, d = model.latent_shape
    k = tc.novelty_samples
    rng = np.random.default_rng(tc.seed + 17)
    frames = latents.shape[1]

    def score(z: torch.Tensor) -> np.ndarray:
        return batched(lambda s: model.novelty(z[s]).float(), len(z)).cpu().numpy()

    val_z = latents[torch.as_tensor(split.val, device=latents.device)].reshape(-1, n, d)
    val_sel = subsample(len(val_z), k)
    windows = window_starts(split.val, frames, h, f)
    windows = windows[subsample(len(windows), k)]
    zh, past, a, _ = gather_rollouts(latents, acts, windows, h, f, 1)
    pred_id = batched(lambda s: model.rollout(zh[s], a[s], past[s])[:, 0], len(windows))
    ood = torch.as_tensor(ood_actions(tuple(a.shape), tc.novelty_ood_low, tc.novelty_ood_high, rng), device=a.device)
    pred_ood = batched(lambda s: model.rollout(zh[s], ood[s], past[s])[:, 0], len(windows))
    # The planner scores every step of a horizon-K rollout: compare the last step of open-loop
    # rollouts under the recorded and under out-of-distribution actions too.
    horizon = min(tc.rollout_horizon, max_rollout_steps(frames, h, f))
    long = window_starts(split.val, frames, h, f, extra_steps=horizon - 1)
    long = long[subsample(len(long), k)]
    zh_k, past_k, a_k, _ = gather_rollouts(latents, acts, long, h, f, horizon)
    ood_k = torch.as_tensor(ood_actions(tuple(a_k.shape), tc.novelty_ood_low, tc.novelty_ood_high, rng), device=a_k.device)
    roll_id = batched(lambda s: model.rollout(zh_k[s], a_k[s], past_k[s])[:, -1], len(long))
    roll_ood = batched(lambda s: model.rollout(zh_k[s], ood_k[s], past_k[s])[:, -1], len(long))

    imgs, kinds, other_info = _other_scene_images(model, tc, data, split.val[val_sel // frames], val_sel % frames)
    other_z = torch.cat([model.encode(imgs[i : i + EVAL_CHUNK]) for i in range(0, len(imgs), EVAL_CHUNK)])
    groups = {
        "validation": score(val_z[torch.as_tensor(val_sel, device=val_z.device)]),
        "predicted_id": score(pred_id),
        "predicted_ood": score(pred_ood),
        "other_scene": score(other_z.to(latents.device)),
        "rollout_id": score(roll_id),
        "rollout_ood": score(roll_ood),
    }
    info = _report_info(model, tc, ood, horizon, other_info)
    if kinds is not None:
        info["other_scene_kinds"] = kinds
    return write_report(run_dir, groups, info)


def _other_scene_images(
    model: "WorldModel", tc: "TrainConfig", data: "TrainingData", episodes: np.ndarray, times: np.ndarray
) -> tuple[np.ndarray, list[str] | None, dict[str, Any]]:
    """The images of the ``other_scene`` group (B, H, W, 3) uint8, the kind of each synthetic
    one (None for a given data set) and the report's fields naming their source.

    A given data set (``tc.novelty_other_data``) gives its first frames; else the validation
    frames (``episodes``, ``times``) are made into images unlike any training frame."""
    k = tc.novelty_samples
    if tc.novelty_other_data:
        with open_training_data(tc.novelty_other_data) as other:
            per_episode = max(1, math.ceil(k / other.num_episodes))
            imgs = np.concatenate([np.asarray(other.images[e])[:per_episode] for e in range(other.num_episodes)])[:k]
            other_info = {"other_scene_source": f"data set {other.path} (scene {other.scene!r})", "other_scene_name": other.scene}
        return imgs, None, other_info
    # No second scene given: images no training frame looks like, made from validation frames.
    raw = np.stack([data.frame(int(e), int(t)) for e, t in zip(episodes, times)])
    imgs, kinds = synthetic_other_scene(raw, model.encoder.grid, tc.seed)
    other_info = {
        "other_scene_source": "synthetic: validation frames colour-inverted, shuffled on the patch grid, and uniform noise (a third each)",
        "other_scene_name": "synthetic",
    }
    return imgs, kinds, other_info


def _report_info(model: "WorldModel", tc: "TrainConfig", ood: torch.Tensor, horizon: int, other_info: dict[str, Any]) -> dict[str, Any]:
    """What the report says besides the scores: the model, the out-of-distribution actions
    ``ood`` (B, 1, A) normalised, and what each group holds."""
    cfg = model.config
    ood_scene = model.denormalize_actions(ood).reshape(-1, cfg.frameskip, cfg.action_dim)
    return {
        "scene": cfg.scene,
        "novelty_train_mean": cfg.novelty_train_mean,
        "encoder": str(getattr(model.encoder, "readout_name", cfg.encoder.name)),
        "encoder_weights_source": cfg.encoder_weights_source,
        "encoder_is_random": model.encoder_random_init,
        "ood_normalised_magnitude": [tc.novelty_ood_low, tc.novelty_ood_high],
        "ood_actions_scene_units": {
            "min": [round(float(v), 4) for v in ood_scene.amin(dim=(0, 1))],
            "max": [round(float(v), 4) for v in ood_scene.amax(dim=(0, 1))],
        },
        "action_low": cfg.action_low,
        "action_high": cfg.action_high,
        "groups_described": {
            "validation": "encoded frames of the validation episodes",
            "predicted_id": "one-step predictions from validation frames under their recorded actions",
            "predicted_ood": "one-step predictions from the same frames under actions of normalised magnitude "
            f"{tc.novelty_ood_low:g} to {tc.novelty_ood_high:g} per dimension",
            "other_scene": other_info["other_scene_source"],
            "rollout_id": f"last step of {horizon}-step open-loop rollouts from validation frames under their recorded actions",
            "rollout_ood": "last step of the same rollouts under out-of-distribution actions at every step",
        },
        "rollout_steps": horizon,
        **other_info,
    }
