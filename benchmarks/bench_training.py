"""Training speed: the latent cache against encoding on the fly, and time per epoch of each preset.

    python benchmarks/bench_training.py [--presets tiny,cpu,paper] [--steps 8] [--repeats 3]
                                        [--precision float32,bfloat16] [--json OUT.json]
                                        [--loss-data DATA.h5 [--loss-steps 40]]

1. Transition-model training samples per second with latents read from the cache (what
   ``wmvae train`` does) and with every batch's frames encoded on the fly by the frozen
   encoder (what a trainer without the cache would do), at the ``cpu`` preset's sizes; the
   ratio is the cache's speed-up.
2. Seconds per training step of each stage (transition, VAE, decoder) of each preset and
   precision, and the time per epoch they imply on the paper's Granular size (100 episodes
   x 20 frames, 90/10 split, batch size of the preset): an epoch is ``ceil(samples / batch)``
   steps, so time per epoch = steps x median seconds per step. Validation is not included.
   The ``paper`` preset is far too slow for whole epochs on a CPU: a few steps are timed and
   extrapolated the same way (the printout says so).

3. With ``--loss-data``: the loss of each stage after ``--loss-steps`` steps in float32 and in
   bfloat16 autocast from the same initial weights and batches, on that data set's cached
   latents: bfloat16 is only worth its speed if the loss goes down as far.

Weights are random and, for 1 and 2, the data is synthetic (random frames): only speed is measured.
Medians over ``--repeats`` runs of ``--steps`` steps each, after one warm-up step.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time
from typing import Any, Callable

import numpy as np
import torch

from wmvae.presets import world_model_preset
from wmvae.training.cache import autocast_context, cpu_has_bf16
from wmvae.training.config import train_preset
from wmvae.training.losses import decoder_loss, transition_loss
from wmvae.world_model import WorldModel

# The paper's Granular data set: 100 trajectories x 20 frames, 90 of them for training.
EPISODES, FRAMES, TRAIN_EPISODES = 100, 20, 90
RAW_IMAGE = 224  # collected frames, resized to the encoder's size


# CPU seconds of this process per timed run, next to wall seconds: on a shared machine the
# ratio shows how much of the wall time was spent waiting for a core.
CPU_SECONDS: list[float] = []


def median_step_seconds(step: Callable[[], None], steps: int, repeats: int) -> float:
    """Median wall seconds per step over ``repeats`` runs of ``steps`` steps (after a warm-up step)."""
    step()  # warm-up: first-call allocations and kernel selection
    runs, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(steps):
            step()
        runs.append((time.perf_counter() - t0) / steps)
        cpu.append((time.process_time() - c0) / steps)
    CPU_SECONDS.append(statistics.median(cpu))
    return statistics.median(runs)


def optimiser_step(module: torch.nn.Module, optimizer: torch.optim.Optimizer, loss_fn: Callable[[], torch.Tensor], precision: str) -> Callable[[], None]:
    def step() -> None:
        with autocast_context(precision):
            loss = loss_fn()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    module.train()
    return step


def stage_steps(model: WorldModel, batch: int, precision: str) -> dict[str, Callable[[], None]]:
    """One optimisation step of each stage on random latents / frames of the model's sizes."""
    n, d = model.latent_shape
    s = model.config.encoder.image_size
    h, a = model.history, model.step_action_dim
    z = torch.randn(batch, h, n, d)
    acts = torch.randn(batch, h, a)
    target = torch.randn(batch, h, n, d)
    flat = torch.randn(batch, n, d)
    frames = torch.randint(0, 256, (batch, 3, s, s), dtype=torch.uint8)
    model.vae.set_input_stats(flat)
    return {
        "transition": optimiser_step(
            model.transition,
            torch.optim.AdamW(model.transition.parameters(), lr=5e-4),
            lambda: transition_loss(model.transition, z, acts, target),
            precision,
        ),
        "vae": optimiser_step(model.vae, torch.optim.Adam(model.vae.parameters(), lr=1e-3), lambda: model.vae.loss(flat)["loss"], precision),
        "decoder": optimiser_step(
            model.decoder, torch.optim.Adam(model.decoder.parameters(), lr=3e-4), lambda: decoder_loss(model.decoder, flat, frames), precision
        ),
    }


def epoch_samples(model: WorldModel) -> dict[str, int]:
    """Samples per epoch of each stage on the Granular size."""
    h, f = model.history, model.config.frameskip
    windows = TRAIN_EPISODES * (FRAMES - h * f)
    return {"transition": windows, "vae": TRAIN_EPISODES * FRAMES, "decoder": TRAIN_EPISODES * FRAMES}


def bench_cache_ratio(steps: int, repeats: int, precision: str) -> dict[str, Any]:
    """Transition samples/s from cached latents vs encoding each batch's frames (cpu preset)."""
    torch.manual_seed(0)
    config = world_model_preset("cpu", encoder_weights="random")
    model = WorldModel.build(config)
    batch = train_preset("cpu").batch_size
    n, d = model.latent_shape
    h, a = model.history, model.step_action_dim
    rng = np.random.default_rng(0)
    # One batch of raw frames: H + 1 frames per window (the inputs and the targets).
    raw = rng.integers(0, 256, (batch * (h + 1), RAW_IMAGE, RAW_IMAGE, 3), dtype=np.uint8)
    latents = torch.randn(batch, h + 1, n, d)
    acts = torch.randn(batch, h, a)
    optimizer = torch.optim.AdamW(model.transition.parameters(), lr=5e-4)

    def cached() -> torch.Tensor:
        return transition_loss(model.transition, latents[:, :h], acts, latents[:, 1:])

    def on_the_fly() -> torch.Tensor:
        with torch.no_grad():
            z = model.encoder.encode_images(raw).float().reshape(batch, h + 1, n, d)
        return transition_loss(model.transition, z[:, :h], acts, z[:, 1:])

    out: dict[str, Any] = {"preset": "cpu", "batch": batch, "precision": precision, "frames_encoded_per_step": batch * (h + 1)}
    for name, fn in (("cached", cached), ("on_the_fly", on_the_fly)):
        seconds = median_step_seconds(optimiser_step(model.transition, optimizer, fn, precision), steps, repeats)
        out[f"{name}_samples_per_s"] = round(batch / seconds, 2)
        out[f"{name}_step_cpu_s"] = round(CPU_SECONDS[-1], 4)
    out["ratio"] = round(out["cached_samples_per_s"] / out["on_the_fly_samples_per_s"], 2)
    return out


def bench_presets(presets: list[str], precisions: list[str], steps: int, repeats: int) -> list[dict[str, Any]]:
    rows = []
    for preset in presets:
        torch.manual_seed(0)
        config = world_model_preset(preset, encoder_weights="random")
        model = WorldModel.build(config)
        schedule = train_preset(preset)
        batch = schedule.batch_size
        samples = epoch_samples(model)
        epochs = schedule.stage_epochs
        # The paper preset's steps take seconds each on a CPU: time fewer of them.
        n_steps = max(2, steps // 4) if preset == "paper" else steps
        for precision in precisions:
            fns = stage_steps(model, batch, precision)
            row: dict[str, Any] = {"preset": preset, "precision": precision, "batch": batch, "steps_timed": n_steps}
            total = 0.0
            for stage, fn in fns.items():
                seconds = median_step_seconds(fn, n_steps, repeats)
                per_epoch = math.ceil(samples[stage] / batch) * seconds
                total += per_epoch * epochs[stage]
                row[stage] = {
                    "step_s": round(seconds, 4),
                    "step_cpu_s": round(CPU_SECONDS[-1], 4),
                    "samples_per_s": round(batch / seconds, 1),
                    "epoch_s": round(per_epoch, 2),
                    "epochs": epochs[stage],
                }
            row["schedule_s"] = round(total, 1)
            row["extrapolated"] = True
            rows.append(row)
    return rows


def bench_precision_loss(data_path: str, steps: int, cache_dir: str | None) -> dict[str, Any]:
    """Does bfloat16 autocast still train? Loss of every stage after ``steps`` steps in each precision.

    Same initial weights, same batches (seeded) in both precisions, on a real data set's cached
    latents (cpu preset); validation losses are computed in float32.
    """
    from wmvae.training.cache import cached_latents
    from wmvae.training.data import open_training_data
    from wmvae.training.windows import action_stats, gather_windows, split_episodes, step_actions, window_starts

    torch.manual_seed(0)
    model = WorldModel.build(world_model_preset("cpu", encoder_weights="random"))
    batch = train_preset("cpu").batch_size
    n, d = model.latent_shape
    with open_training_data(data_path) as data:
        latents, _ = cached_latents(model.encoder, data.images, data_sha256=data.sha256, cache_dir=cache_dir, batch_size=32)
        split = split_episodes(data.num_episodes, 0.1, 0)
        mean, std = action_stats(data.actions, split.train, 1)
        acts = (torch.as_tensor(step_actions(data.actions, 1)) - mean) / std.clamp_min(1e-6)
        with torch.no_grad():
            frames = {int(e): model.encoder.preprocess(data.images[e]) for e in np.concatenate([split.train, split.val])}
    t = latents.shape[1]
    train_w, val_w = window_starts(split.train, t, 1, 1), window_starts(split.val, t, 1, 1)
    train_z, val_z = latents[split.train].reshape(-1, n, d), latents[split.val].reshape(-1, n, d)
    to_u8 = lambda x: ((x * 0.5 + 0.5) * 255).round().clamp(0, 255).to(torch.uint8)  # noqa: E731
    train_x = to_u8(torch.cat([frames[int(e)] for e in split.train]))
    val_x = to_u8(torch.cat([frames[int(e)] for e in split.val]))
    model.vae.set_input_stats(train_z)
    init = {name: {k: v.clone() for k, v in getattr(model, name).state_dict().items()} for name in ("transition", "vae", "decoder")}

    def losses(name: str, idx: torch.Tensor, val: bool = False) -> torch.Tensor:
        if name == "transition":
            z, a, target = gather_windows(latents, acts, (val_w if val else train_w)[idx.numpy()], 1, 1)
            return transition_loss(model.transition, z, a, target)
        zs, xs = (val_z, val_x) if val else (train_z, train_x)
        if name == "vae":
            return model.vae.loss(zs[idx])["recon" if val else "loss"]
        return decoder_loss(model.decoder, zs[idx], xs[idx])

    sizes = {"transition": (len(train_w), len(val_w)), "vae": (len(train_z), len(val_z)), "decoder": (len(train_z), len(val_z))}
    out: dict[str, Any] = {"data": str(data_path), "steps": steps, "batch": batch}
    for name, (n_train, n_val) in sizes.items():
        module = getattr(model, name)
        for precision in ("float32", "bfloat16"):
            module.load_state_dict(init[name])
            optimizer = (torch.optim.AdamW if name == "transition" else torch.optim.Adam)(module.parameters(), lr={"transition": 5e-4, "vae": 1e-3, "decoder": 3e-4}[name])
            gen = torch.Generator().manual_seed(1)
            curve = []
            module.train()
            t0 = time.perf_counter()
            for _ in range(steps):
                idx = torch.randint(0, n_train, (batch,), generator=gen)
                with autocast_context(precision):
                    loss = losses(name, idx)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                curve.append(round(float(loss.detach()), 5))
            seconds = time.perf_counter() - t0
            module.eval()
            with torch.no_grad():
                val = float(losses(name, torch.arange(min(n_val, 256)), val=True))
            out[f"{name}_{precision}"] = {"first": curve[0], "last": curve[-1], "val_float32": round(val, 5), "seconds": round(seconds, 1)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", default="tiny,cpu,paper", help="comma-separated: tiny, cpu, paper")
    parser.add_argument("--precision", default="float32,bfloat16", help="comma-separated training precisions")
    parser.add_argument("--steps", type=int, default=8, help="steps per timed run (paper preset: a quarter, at least 2)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs; the median is reported")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--skip-cache", action="store_true", help="skip the cache vs on-the-fly comparison")
    parser.add_argument("--json", default="", help="also write the results to this JSON file")
    parser.add_argument("--loss-data", default="", help="data set for the bfloat16-vs-float32 loss check (skipped when empty)")
    parser.add_argument("--loss-steps", type=int, default=40, help="optimisation steps per stage and precision in the loss check")
    parser.add_argument("--cache-dir", default=None, help="latent cache for the loss check (default: $WMVAE_CACHE or ~/.cache)")
    parser.add_argument("--only-loss-check", action="store_true", help="run only the bfloat16-vs-float32 loss check")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    precisions = [p for p in args.precision.split(",") if p]
    if "bfloat16" in precisions and not cpu_has_bf16():
        print("# this CPU has no native bfloat16 (AMX / avx512_bf16): timing float32 only")
        precisions = [p for p in precisions if p != "bfloat16"] or ["float32"]
    header = (
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{args.threads} threads, kernel {torch.backends.cpu.get_cpu_capability()}, bf16 native: {cpu_has_bf16()}, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    print(header)
    results: dict[str, Any] = {"machine": header, "steps": args.steps, "repeats": args.repeats}
    if args.loss_data:
        check = bench_precision_loss(args.loss_data, args.loss_steps, args.cache_dir)
        results["loss_check"] = check
        print(f"loss after {check['steps']} steps of batch {check['batch']} on {check['data']} (cpu preset; same init and batches):")
        for key, value in check.items():
            if isinstance(value, dict):
                print(f"  {key:<22} first {value['first']:.5f}  last {value['last']:.5f}  val (fp32) {value['val_float32']:.5f}  {value['seconds']:.1f} s")
        if args.only_loss_check:
            if args.json:
                with open(args.json, "w") as handle:
                    json.dump(results, handle, indent=2)
            return
    if not args.skip_cache:
        results["cache"] = []
        for precision in precisions:
            ratio = bench_cache_ratio(args.steps, args.repeats, precision)
            results["cache"].append(ratio)
            print(
                f"transition training, cpu preset, batch {ratio['batch']} ({ratio['precision']}): "
                f"cached latents {ratio['cached_samples_per_s']} samples/s, encoding on the fly "
                f"{ratio['on_the_fly_samples_per_s']} samples/s ({ratio['frames_encoded_per_step']} frames per step) "
                f"-> cache x{ratio['ratio']}"
            )
    rows = bench_presets([p for p in args.presets.split(",") if p], precisions, args.steps, args.repeats)
    results["presets"] = rows
    if rows:
        print_presets(rows)
    print(f"# load average at the end {os.getloadavg()[0]:.1f} (a loaded machine inflates wall times; CPU seconds per step are in --json)")
    results["load_average_end"] = os.getloadavg()[0]
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(results, handle, indent=2)


def print_presets(rows: list[dict[str, Any]]) -> None:
    print("\nper-epoch time on Granular 100 x 20 (90 training episodes), from the median step time x steps per epoch:")
    print(f"{'preset':<7} {'precision':<9} {'batch':>5} | {'transition s/epoch':>18} {'vae s/epoch':>11} {'decoder s/epoch':>15} | {'schedule':>10}")
    for r in rows:
        sched = f"{r['schedule_s'] / 60:.1f} min" if r["schedule_s"] < 7200 else f"{r['schedule_s'] / 3600:.1f} h"
        print(
            f"{r['preset']:<7} {r['precision']:<9} {r['batch']:>5} | {r['transition']['epoch_s']:>18.1f} "
            f"{r['vae']['epoch_s']:>11.1f} {r['decoder']['epoch_s']:>15.1f} | {sched:>10}"
            + ("   (paper: extrapolated from a few steps)" if r["preset"] == "paper" else "")
        )
    print("schedule = the preset's epochs of every stage (" + ", ".join(
        f"{r['preset']}: {r['transition']['epochs']}/{r['vae']['epochs']}/{r['decoder']['epochs']}" for r in rows if r["precision"] == rows[0]["precision"]
    ) + " transition/vae/decoder epochs), without validation and the one-off latent encoding")


if __name__ == "__main__":
    main()
