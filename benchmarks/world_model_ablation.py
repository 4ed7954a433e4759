"""Which world-model changes make it plan: train named variants, evaluate each on held-out data.

    python benchmarks/world_model_ablation.py --data DATA.h5 --heldout HELDOUT.h5 --out OUT \\
        [--arms paper,delta,delta_l0,...] [--epochs 20] [--parallel 2] [--eval-only]

Every arm is the ``cpu-dinowm`` preset (the cpu sizes, DINO-WM's choices, constant learning rate) with the overrides in ARMS, trained by ``wmvae train`` into
OUT/ARM (resumable: a rerun continues or reuses finished runs) and checked by ``wmvae eval``
on the held-out episodes. Only the transition model matters here, so the VAE and the decoder
get one epoch each. ``--parallel`` trains that many arms at once, one torch thread each.
Writes OUT/ablation.md and OUT/ablation.json: skill per horizon, action rank, training steps
and seconds of every arm.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import subprocess
import sys
from pathlib import Path

# name -> (description, wmvae train options on top of the cpu preset)
ARMS: dict[str, tuple[str, list[str]]] = {
    "paper": ("DINO-WM / paper: full-depth encoder, linear action embedding, next latent, constant lr", []),
    "delta": ("+ predict the change of the latent", ["--predictor.predict-delta", "true"]),
    "delta_l0": ("+ encoder read after the patch embedding (layers 0)", ["--predictor.predict-delta", "true", "--encoder.layers", "0"]),
    "delta_l2": ("+ encoder read after 2 blocks", ["--predictor.predict-delta", "true", "--encoder.layers", "2"]),
    "delta_l0_patch": (
        "+ per-patch action encoding",
        ["--predictor.predict-delta", "true", "--encoder.layers", "0", "--predictor.action-encoding", "patch"],
    ),
    "delta_l0_patch_cos": (
        "+ cosine learning-rate schedule",
        ["--predictor.predict-delta", "true", "--encoder.layers", "0", "--predictor.action-encoding", "patch", "--lr-schedule", "cosine"],
    ),
    "delta_patch": ("delta + per-patch action encoding (full-depth encoder)", ["--predictor.predict-delta", "true", "--predictor.action-encoding", "patch"]),
    "delta_patch_cos2x": (
        "+ cosine schedule, twice the steps",
        ["--predictor.predict-delta", "true", "--predictor.action-encoding", "patch", "--lr-schedule", "cosine", "--epochs", "30"],
    ),
    "delta_cos_lr2e-3": (
        "delta, cosine schedule, 4x the learning rate (2e-3)",
        ["--predictor.predict-delta", "true", "--lr-schedule", "cosine", "--lr", "2e-3"],
    ),
    "patch": ("paper + per-patch action encoding only", ["--predictor.action-encoding", "patch"]),
    "l0": ("paper + encoder layers 0 only", ["--encoder.layers", "0"]),
}


def _wmvae(*args: str) -> list[str]:
    return [sys.executable, "-m", "wmvae.cli", *args]


def run_arm(name: str, args: argparse.Namespace) -> dict:
    desc, extra = ARMS[name]
    run_dir = Path(args.out) / name
    log = Path(args.out) / f"{name}.log"
    train = _wmvae(
        "train", "--data", args.data, "--out", str(run_dir), "--preset", "cpu-dinowm", "--epochs", str(args.epochs),
        "--vae-epochs", "1", "--decoder-epochs", str(args.decoder_epochs), "--threads", str(args.threads),
        "--progress", "false", "--encoder.weights", args.encoder_weights, *extra,
    )
    evaluate = _wmvae("eval", str(run_dir), "--data", args.heldout, "--out", str(run_dir / "eval"), "--precision", "float32")
    report_file = run_dir / "eval" / "eval.json"
    fresh = report_file.is_file() and report_file.stat().st_mtime > (run_dir / "transition.safetensors").stat().st_mtime
    todo = ([] if fresh else [evaluate]) if args.eval_only else [train, evaluate]
    with open(log, "a") as f:
        for cmd in todo:
            f.write("$ " + " ".join(cmd[2:]) + "\n")
            f.flush()
            if subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode != 0:
                return {"arm": name, "description": desc, "error": f"failed: {' '.join(cmd[2:])} (see {log})"}
    report = json.loads((run_dir / "eval" / "eval.json").read_text())
    # From the per-epoch log rather than train_summary.json, so a run stopped early still counts.
    epochs = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    epochs = [r for r in epochs if r.get("stage") == "transition"]
    seconds = sum(r.get("train_seconds", 0.0) for r in epochs)
    transition = epochs[-1] if epochs else {}
    return {
        "arm": name,
        "description": desc,
        "options": extra,
        "steps": transition.get("steps"),
        "transition_seconds": round(seconds, 1),
        "skill": report["skill"],
        "skill_ci": report["skill_ci"],
        "skill_1_moving_half": report["skill_1_moving_half"],
        "rank_median": report["rank_median"],
        "top10_share": report["top10_share"],
        "encoder": report["encoder"],
    }


def markdown(rows: list[dict]) -> str:
    out = [
        "| arm | what changes | steps | s | skill k=1 [95% CI] | skill k=5 | k=1, moving half | rank (median of 64) | top-10 % |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            out.append(f"| {r['arm']} | {r['description']} | | | {r['error']} | | | | |")
            continue
        lo, hi = r["skill_ci"][0]
        out.append(
            f"| {r['arm']} | {r['description']} | {r['steps']} | {r['transition_seconds']:.0f} | {r['skill'][0]:.3f} [{lo:.3f}, {hi:.3f}] "
            f"| {r['skill'][-1]:.3f} | {r['skill_1_moving_half']:.3f} | {r['rank_median']:g} | {100 * r['top10_share']:.0f} % |"
        )
    return "\n".join(out) + "\n"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--heldout", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--arms", default=",".join(ARMS))
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--decoder-epochs", type=int, default=1)
    p.add_argument("--parallel", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--encoder-weights", default="random")
    p.add_argument("--eval-only", action="store_true", help="evaluate the arms' checkpoints as they are (e.g. a run stopped early); an evaluation newer than its checkpoint is reused")
    args = p.parse_args()
    names = [a for a in args.arms.split(",") if a]
    unknown = [a for a in names if a not in ARMS]
    if unknown:
        p.error(f"unknown arms {unknown}; choose from {', '.join(ARMS)}")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    with concurrent.futures.ThreadPoolExecutor(args.parallel) as pool:
        rows = list(pool.map(lambda n: run_arm(n, args), names))
    (Path(args.out) / "ablation.json").write_text(json.dumps(rows, indent=2))
    table = markdown(rows)
    (Path(args.out) / "ablation.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
