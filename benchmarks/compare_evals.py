"""Paired comparison of two world models' `wmvae eval` reports on the same held-out episodes:
the open-loop skill of each per horizon, B - A with a 95 % interval from resampling the
episodes jointly, and the share of resamples in which B is not better.

    python benchmarks/compare_evals.py runs/granular/eval-granular-heldout runs/granular-d4/eval-granular-heldout

Each argument is an eval folder (holding eval.json) or the eval.json itself. Reports of other
data (content hash), other episodes or windows are refused, as are reports written before
eval.json kept each episode's errors (re-run `wmvae eval`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from wmvae.evaluation import EVAL_JSON, paired_skill_difference  # noqa: E402


def _load(path: str) -> dict:
    p = Path(path)
    p = p / EVAL_JSON if p.is_dir() else p
    if not p.is_file():
        raise SystemExit(f"error: {path}: no {EVAL_JSON} there; give the folder `wmvae eval` wrote")
    return json.loads(p.read_text())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="eval folder (or eval.json) of model A")
    ap.add_argument("b", help="eval folder (or eval.json) of model B")
    ap.add_argument("--draws", type=int, default=10000, help="bootstrap resamples of the episodes")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    args = ap.parse_args(argv)
    if args.draws < 100:
        ap.error(f"--draws must be >= 100, got {args.draws}")
    a, b = _load(args.a), _load(args.b)
    try:
        r = paired_skill_difference(a, b, draws=args.draws)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"A = {a['run_dir']}, B = {b['run_dir']}; {r['episodes']} held-out episodes (data sha256 {a['data_sha256'][:12]})")
    print("| k | skill A | skill B | B - A [95% CI] | share of resamples B <= A |")
    print("|---|---|---|---|---|")
    for k, (sa, sb, d, (lo, hi), p) in enumerate(zip(r["skill_a"], r["skill_b"], r["difference"], r["ci"], r["share_b_not_better"]), 1):
        print(f"| {k} | {sa:.3f} | {sb:.3f} | {d:+.3f} [{lo:+.3f}, {hi:+.3f}] | {p:.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
