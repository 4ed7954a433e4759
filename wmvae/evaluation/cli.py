"""``wmvae eval RUN_DIR --data HELDOUT.h5``: the world model's health check (see :mod:`wmvae.evaluation`).

    wmvae collect --scene granular --episodes 24 --frames 20 --seed 1 --out data/granular-heldout.h5
    wmvae eval runs/granular --data data/granular-heldout.h5

Collect the held-out episodes with another ``--seed`` than the training data. Prints the
summary and writes eval.json, eval.md and PNGs into ``--out`` (default RUN_DIR/eval-<data>).
"""

from __future__ import annotations

import argparse

from wmvae.config import PRECISIONS
from wmvae.evaluation import EvalConfig, evaluate, summary_lines


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="a trained run directory (wmvae train --out)")
    parser.add_argument("--data", required=True, help="HDF5 data set of held-out episodes (collected with another seed)")
    parser.add_argument("--out", default=None, help="where to write the report (default RUN_DIR/eval-<data stem>)")
    d = EvalConfig()
    parser.add_argument("--horizon", type=int, default=d.horizon, help=f"open-loop steps K (default {d.horizon})")
    parser.add_argument("--candidates", type=int, default=d.candidates, help=f"actions ranked per transition (default {d.candidates})")
    parser.add_argument("--transitions", type=int, default=d.transitions, help=f"transitions ranked at most (default {d.transitions})")
    parser.add_argument("--strips", type=int, default=d.strips, help=f"episodes drawn as decoded strips (default {d.strips})")
    parser.add_argument("--precision", choices=PRECISIONS, default=d.precision, help="predictor precision (default float32)")
    parser.add_argument("--seed", type=int, default=d.seed, help="seed of the candidate actions and the bootstrap")
    parser.add_argument("--cache-dir", default="", help="latent cache directory (default: as wmvae train)")
    parser.add_argument("--no-novelty", action="store_true", help="skip the novelty AUROC of rollouts")
    parser.add_argument(
        "--dropout-samples", type=int, default=d.dropout_samples, metavar="S",
        help="also measure the AUROCs of the predictor's own disagreement under dropout, over S >= 2 rollouts "
        "(no VAE needed; costs S rollouts per family; default 0: off)",
    )


def run(args: argparse.Namespace) -> int:
    cfg = EvalConfig(
        horizon=args.horizon, candidates=args.candidates, transitions=args.transitions, strips=args.strips,
        seed=args.seed, precision=args.precision, cache_dir=args.cache_dir, novelty=not args.no_novelty,
        dropout_samples=args.dropout_samples,
    )
    report = evaluate(args.run_dir, args.data, args.out, cfg)
    print("\n".join(summary_lines(report)))
    print(f"  report: {report.out_dir}/{report.files['markdown']}")
    return 0
