"""``wmvae report BENCH_DIR [--eval RUN_DIR ...]``: one static HTML page of a benchmark's results.

    wmvae report bench_out --eval runs/granular --out bench_out/report
    # then open bench_out/report/index.html (offline: every asset is a file beside it)

The page holds, from what ``wmvae bench`` wrote into BENCH_DIR: Tables I and III and the
timing (``table.md``); the paired statistics (each w > 0 against w = 0 on the same episodes,
and MPC against no action: the mean paired difference of final / start CD with its 95 %
t-interval and the Wilcoxon signed-rank p-value); the CD-against-w plots; every episode's
strip (Fig. 6) and, where the bench ran with ``--video`` (or ``--gif``), its video (true
frames, decoded predictions, goal). For each ``--eval RUN_DIR``: the training curves, the validation rollout,
the novelty histograms, and the ``wmvae eval`` reports found in the run (skill per horizon,
novelty AUROC, strips). The encoders' weights source heads the page, as it heads the tables.

Assets are copied into OUT/assets/; the page loads nothing from the network. A small inline
script marks, once the page has loaded, whether every image and video did
(``data-images-ok``), for the headless-browser test.
"""

from __future__ import annotations

import argparse
import html
import json
import math
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sim_runner.tables import mean_ci

PAGE = "index.html"
ASSETS = "assets"
RUN_FIGURES = ("curves.png", "val_rollout.png", "novelty_hist.png")


def markdown_to_html(text: str) -> str:
    """The subset of Markdown that ``table.md`` uses: headings, pipe tables, paragraphs, **bold**."""
    out: list[str] = []
    table: list[list[str]] = []
    para: list[str] = []

    def inline(s: str) -> str:
        return re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", html.escape(s.strip()))

    def flush() -> None:
        if para:
            out.append(f"<p>{inline(' '.join(para))}</p>")
            para.clear()
        if table:
            head, *body = table
            out.append("<table><thead><tr>" + "".join(f"<th>{inline(c)}</th>" for c in head) + "</tr></thead><tbody>")
            out.extend("<tr>" + "".join(f"<td>{inline(c)}</td>" for c in row) + "</tr>" for row in body)
            out.append("</tbody></table>")
            table.clear()

    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("|"):
            if para:
                flush()
            cells = [c for c in stripped.strip("|").split("|")]
            if not all(re.fullmatch(r"\s*:?-+:?\s*", c) for c in cells):  # the |---| row
                table.append(cells)
            continue
        if table:
            flush()
        match = re.match(r"(#{1,4})\s+(.*)", stripped)
        if match:
            flush()
            level = len(match.group(1)) + 1  # the page's own title is the h1
            out.append(f"<h{level}>{inline(match.group(2))}</h{level}>")
        elif not stripped:
            flush()
        else:
            para.append(stripped)
    flush()
    return "\n".join(out)


def paired_statistics(records: list[dict]) -> list[dict[str, Any]]:
    """Per scene: each w > 0 against w = 0, and each w against no action, on the episodes both have.

    ``records``: the rows of results.jsonl. The compared quantity is the final / start CD
    ratio of each episode; returns rows with n, the mean paired difference, its 95 %
    t-interval and the two-sided Wilcoxon signed-rank p-value (NaN below 2 pairs or when
    every difference is 0).
    """
    from scipy import stats

    mpc: dict[tuple[str, float], dict[int, float]] = {}
    none: dict[str, dict[int, float]] = {}
    for r in records:
        ratio = r["final_cd"] / r["initial_cd"] if r.get("initial_cd") else math.nan
        if r.get("kind") == "mpc":
            mpc.setdefault((r["scene"], float(r["novelty_weight"])), {})[int(r["episode"])] = ratio
        elif r.get("kind") == "baseline" and r.get("method") == "no action":
            none.setdefault(r["scene"], {})[int(r["episode"])] = ratio

    def compare(scene: str, label: str, a: dict[int, float], b: dict[int, float]) -> dict[str, Any]:
        common = sorted(set(a) & set(b))
        diff = np.array([a[e] - b[e] for e in common], dtype=np.float64)
        diff = diff[np.isfinite(diff)]
        _, mean, _, lo, hi = mean_ci(diff)
        p = math.nan
        if len(diff) >= 2 and np.any(diff != 0):
            p = float(stats.wilcoxon(diff).pvalue)
        return {"scene": scene, "comparison": label, "n": int(len(diff)), "mean_difference": mean, "ci_low": lo, "ci_high": hi, "wilcoxon_p": p}

    rows = []
    for scene, w in sorted(mpc):
        if w > 0 and (scene, 0.0) in mpc:
            rows.append(compare(scene, f"w = {w:g} - w = 0", mpc[(scene, w)], mpc[(scene, 0.0)]))
        if scene in none:
            rows.append(compare(scene, f"MPC w = {w:g} - no action", mpc[(scene, w)], none[scene]))
    return rows


def _fmt(v: float, digits: int = 3) -> str:
    return "n/a" if not isinstance(v, (int, float)) or not math.isfinite(v) else f"{v:.{digits}f}"


def _paired_html(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "<p>No paired comparison: the benchmark has one weight and no baseline rows.</p>"
    out = [
        "<table><thead><tr><th>scene</th><th>comparison (final / start CD)</th><th>n</th><th>mean paired difference</th>"
        "<th>95% CI</th><th>Wilcoxon p</th></tr></thead><tbody>"
    ]
    for r in rows:
        out.append(
            f"<tr><td>{html.escape(r['scene'])}</td><td>{html.escape(r['comparison'])}</td><td>{r['n']}</td>"
            f"<td>{_fmt(r['mean_difference'])}</td><td>[{_fmt(r['ci_low'])}, {_fmt(r['ci_high'])}]</td><td>{_fmt(r['wilcoxon_p'])}</td></tr>"
        )
    out.append("</tbody></table><p>Negative: the first arm ends nearer the goal than the second on the same episodes.</p>")
    return "\n".join(out)


class _Assets:
    """Copies files into OUT/assets/ under unique, safe names; returns their relative paths."""

    def __init__(self, out: Path) -> None:
        self.dir = out / ASSETS
        self.dir.mkdir(parents=True, exist_ok=True)
        self.names: set[str] = set()

    def add(self, path: Path, prefix: str) -> str:
        base = re.sub(r"[^A-Za-z0-9._-]+", "_", f"{prefix}_{path.name}").strip("_")
        name, k = base, 1
        while name in self.names:
            name = f"{k}_{base}"
            k += 1
        self.names.add(name)
        shutil.copyfile(path, self.dir / name)
        return f"{ASSETS}/{name}"


def _figure(src: str, caption: str) -> str:
    return f'<figure><img src="{html.escape(src)}" alt="{html.escape(caption)}"><figcaption>{html.escape(caption)}</figcaption></figure>'


def _eval_html(eval_json: Path, assets: _Assets, prefix: str) -> str:
    r = json.loads(eval_json.read_text())
    skill = ", ".join(f"k={k}: {_fmt(s)}" for k, s in enumerate(r.get("skill", []), start=1))
    parts = [
        f"<h4>wmvae eval on {html.escape(Path(str(r.get('data', ''))).name)} ({r.get('episodes')} episodes)</h4>",
        f"<p>open-loop skill {html.escape(skill)}; recorded action median rank {_fmt(r.get('rank_median', math.nan), 1)} of "
        f"{r.get('rank_candidates')}, top 10 % in {_fmt(100 * r.get('top10_share', math.nan), 1)} %</p>",
    ]
    novelty = r.get("novelty")
    if novelty:
        steps = int(novelty["steps"])
        parts.append(
            "<table><thead><tr><th>novelty AUROC (family vs recorded)</th>"
            + "".join(f"<th>step {k}</th>" for k in range(1, steps + 1))
            + "<th>sum</th></tr></thead><tbody>"
        )
        for family, v in novelty["families"].items():
            parts.append(
                f"<tr><td>{html.escape(family)}</td>" + "".join(f"<td>{_fmt(x, 2)}</td>" for x in v["auroc"]) + f"<td>{_fmt(v['auroc_sum'], 2)}</td></tr>"
            )
        parts.append("</tbody></table>")
    for name in sorted(p.name for p in eval_json.parent.glob("*.png")):
        parts.append(_figure(assets.add(eval_json.parent / name, prefix), f"{eval_json.parent.name}: {name}"))
    return "\n".join(parts)


def _run_html(run_dir: Path, assets: _Assets, index: int) -> str:
    prefix = f"run{index}"
    parts = [f"<h3>Model {html.escape(run_dir.name)}</h3>"]
    config = run_dir / "config.json"
    if config.is_file():
        cfg = json.loads(config.read_text())
        parts.append(f"<p>scene {html.escape(str(cfg.get('scene')))}; encoder weights: {html.escape(str(cfg.get('encoder_weights_source')))}</p>")
    for name in RUN_FIGURES:
        if (run_dir / name).is_file():
            parts.append(_figure(assets.add(run_dir / name, prefix), f"{run_dir.name}: {name}"))
    for k, eval_json in enumerate(sorted(run_dir.glob("eval-*/eval.json"))):
        parts.append(_eval_html(eval_json, assets, f"{prefix}_eval{k}"))
    return "\n".join(parts)


def _episodes_html(bench: Path, assets: _Assets) -> str:
    strips = sorted((bench / "episodes").glob("*/*/ep*.png"))
    if not strips:
        return "<p>No episode figures (the benchmark ran with --no-figures).</p>"
    parts = []
    for png in strips:
        label = f"{png.parent.parent.name} {png.parent.name} {png.stem}"
        parts.append(_figure(assets.add(png, "episode"), label))
        gif, video = png.with_suffix(".gif"), png.with_suffix(".webm")
        if video.is_file():
            src = html.escape(assets.add(video, "episode"))
            parts.append(
                f'<figure><video src="{src}" controls muted loop preload="auto"></video>'
                f"<figcaption>{html.escape(label)}: video (true frames | decoded predictions | goal)</figcaption></figure>"
            )
        elif gif.is_file():
            parts.append(_figure(assets.add(gif, "episode"), f"{label}: animation (true frames | decoded predictions | goal)"))
    return "\n".join(parts)


STYLE = """
body { font-family: sans-serif; max-width: 72rem; margin: 1rem auto; padding: 0 1rem; color: #222; }
table { border-collapse: collapse; margin: 0.5rem 0 1rem; font-size: 0.9rem; }
th, td { border: 1px solid #bbb; padding: 0.2rem 0.5rem; text-align: left; }
figure { display: inline-block; margin: 0.4rem; vertical-align: top; }
figure img { max-width: 34rem; border: 1px solid #ddd; }
figcaption { font-size: 0.8rem; color: #555; }
.note { background: #fff4d6; padding: 0.5rem; border: 1px solid #e0c060; }
"""

# Marks on the <body> whether every image decoded, once the page has loaded (no network).
CHECK_SCRIPT = """
window.addEventListener("load", function () {
  var imgs = Array.prototype.slice.call(document.images);
  var vids = Array.prototype.slice.call(document.getElementsByTagName("video"));
  var tries = 0;
  function check() {
    var pending = vids.filter(function (v) { return v.readyState < 1 && !v.error; });
    if (pending.length && tries++ < 50) { setTimeout(check, 100); return; }
    var bad = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); }).map(function (i) { return i.getAttribute("src"); })
      .concat(vids.filter(function (v) { return v.readyState < 1 || v.error || !(v.duration > 0); }).map(function (v) { return v.getAttribute("src"); }));
    document.body.setAttribute("data-images", String(imgs.length));
    document.body.setAttribute("data-videos", String(vids.length));
    document.body.setAttribute("data-images-ok", bad.length === 0 ? "yes" : "no: " + bad.join(","));
  }
  check();
});
"""


def write_page(bench: str | Path, runs: list[str | Path] = (), out: str | Path | None = None) -> Path:
    """Write OUT/index.html (OUT default BENCH_DIR/report) and its assets; returns the page's path."""
    bench = Path(bench)
    summary_path, table_path = bench / "summary.json", bench / "table.md"
    if not summary_path.is_file() or not table_path.is_file():
        raise ValueError(f"{bench} is not a benchmark directory (no summary.json / table.md): run `wmvae bench --out {bench}` first")
    for run in runs:
        if not (Path(run) / "config.json").is_file():
            raise ValueError(f"--eval {run}: not a run directory (no config.json)")
    out = Path(out) if out is not None else bench / "report"
    if out.exists():
        shutil.rmtree(out / ASSETS, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    assets = _Assets(out)
    summary = json.loads(summary_path.read_text())
    records = []
    results = bench / "results.jsonl"
    if results.is_file():
        for line in results.read_text().splitlines():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a torn last line
    encoders = summary.get("encoders", {})
    random_init = [s for s, m in summary.get("models", {}).items() if m.get("random_init_encoder")]
    note = "; ".join(f"{html.escape(s)}: {html.escape(str(e))}" for s, e in encoders.items()) or "unknown"
    body = [
        f"<h1>WM-VAE benchmark: {html.escape(', '.join(summary.get('scenes', [])))}</h1>",
        f'<p class="note">Encoder weights: {note}.'
        + (f" <b>RANDOM-INIT encoder, not pretrained weights</b> ({html.escape(', '.join(random_init))})." if random_init else "")
        + "</p>",
        markdown_to_html(table_path.read_text()),
        "<h2>Paired statistics</h2>",
        _paired_html(paired_statistics(records)),
        "<h2>CD against the novelty weight (Fig. 5)</h2>",
    ]
    plots = sorted(bench.glob("cd_vs_w*.png"))
    body += [_figure(assets.add(p, "plot"), p.stem) for p in plots] or ["<p>No plot.</p>"]
    if runs:
        body.append("<h2>The models</h2>")
        body += [_run_html(Path(run), assets, i) for i, run in enumerate(runs)]
    body += ["<h2>Episodes (Fig. 6)</h2>", _episodes_html(bench, assets)]
    page = (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>WM-VAE benchmark {html.escape(bench.name)}</title><style>{STYLE}</style>"
        f"<script>{CHECK_SCRIPT}</script></head>\n<body>\n" + "\n".join(body) + "\n</body></html>\n"
    )
    path = out / PAGE
    tmp = path.with_suffix(".tmp")
    tmp.write_text(page)
    tmp.replace(path)
    return path


# ---------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bench_dir", help="a `wmvae bench --out` directory")
    parser.add_argument("--eval", action="append", default=[], metavar="RUN_DIR", help="a trained run to show (repeatable)")
    parser.add_argument("--out", default=None, help="where to write index.html and assets/ (default BENCH_DIR/report)")


def run(args: argparse.Namespace) -> int:
    try:
        path = write_page(args.bench_dir, args.eval, args.out)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"report: {path}")
    return 0
