"""Paired comparison of two `wmvae bench` runs on the same episodes (another model, planner or
setting): per scene and w, the final / start CD ratio of each, and B - A per episode with its 95 %
t-interval and the two-sided Wilcoxon signed-rank p.

    python benchmarks/compare_benches.py bench_fixed bench_shrink
    python benchmarks/compare_benches.py bench_w0 bench_calibrated --weights 0:0.5   # w = 0 in A against w = 0.5 in B

Episodes pair by (scene, w, episode index), or with ``--weights WA:WB`` A's rows at w = WA with
B's at w = WB (A and B may be the same folder); a pair whose start CDs differ is refused, since
the two runs then did not start from the same scene (other goals, seeds or goal data).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_runner.tables import mean_ci  # noqa: E402


def mpc_ratios(bench_dir: Path) -> dict[tuple[str, float, int], tuple[float, float]]:
    """(scene, w, episode) -> (start CD, final / start CD) of the MPC rows of ``bench_dir``."""
    path = bench_dir / "results.jsonl"
    if not path.is_file():
        raise SystemExit(f"error: {path} not found: give the --out folder of a `wmvae bench` run")
    out = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if r.get("kind", "mpc") == "mpc" and r.get("initial_cd"):
            out[(r["scene"], float(r["novelty_weight"]), int(r["episode"]))] = (r["initial_cd"], r["final_cd"] / r["initial_cd"])
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("a", type=Path, help="the first bench folder (the reference)")
    parser.add_argument("b", type=Path, help="the second bench folder")
    parser.add_argument("--weights", default="", metavar="WA:WB", help="pair A's episodes at w = WA with B's at w = WB")
    args = parser.parse_args(argv)
    from scipy import stats

    a, b = mpc_ratios(args.a), mpc_ratios(args.b)
    if args.weights:
        try:
            wa, wb = (float(v) for v in args.weights.split(":"))
        except ValueError:
            print(f"error: --weights must be WA:WB, two numbers, got {args.weights!r}", file=sys.stderr)
            return 2
        # Both sides keyed by A's w, so that the table's w column reads "WA" and the pairs line up.
        a = {k: v for k, v in a.items() if k[1] == wa}
        b = {(s, wa, e): v for (s, w, e), v in b.items() if w == wb}
    common = sorted(set(a) & set(b))
    if not common:
        print(f"error: {args.a} and {args.b} have no MPC episode in common", file=sys.stderr)
        return 1
    moved = [k for k in common if not math.isclose(a[k][0], b[k][0], rel_tol=1e-6)]
    if moved:
        print(f"error: start CDs differ for {len(moved)} pairs (first {moved[0]}): not the same episodes", file=sys.stderr)
        return 1
    what = f" (A at w = {wa:g}, B at w = {wb:g})" if args.weights else ""
    print(f"A = {args.a}, B = {args.b}{what}; final / start CD, mean [95% CI]; B - A paired")
    print("\n| scene | w | n | A | B | B - A [95% CI] | Wilcoxon p | B nearer the goal |")
    print("|---|---|---|---|---|---|---|---|")
    for scene, w in sorted({(s, w) for s, w, _ in common}):
        keys = [k for k in common if k[:2] == (scene, w)]
        ra = np.array([a[k][1] for k in keys])
        rb = np.array([b[k][1] for k in keys])
        diff = rb - ra
        _, ma, _, la, ha = mean_ci(ra)
        _, mb, _, lb, hb = mean_ci(rb)
        _, md, _, ld, hd = mean_ci(diff)
        p = float(stats.wilcoxon(diff).pvalue) if len(diff) >= 2 and np.any(diff != 0) else math.nan
        print(
            f"| {scene} | {w:g} | {len(keys)} | {ma:.3f} [{la:.3f}, {ha:.3f}] | {mb:.3f} [{lb:.3f}, {hb:.3f}] | "
            f"{md:+.3f} [{ld:+.3f}, {hd:+.3f}] | {p:.3f} | {int((diff < 0).sum())} of {len(keys)} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
