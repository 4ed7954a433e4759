"""Paper-size CEM plan on a GPU: seconds per plan and achieved TFLOP/s.

    python benchmarks/gpu_plan.py [--device cuda] [--configs float32,auto,auto+compile]
        [--iterations 30] [--samples 300] [--topk 30] [--horizon 5] [--problems 1] [--repeats 3]
    python benchmarks/gpu_plan.py --device cpu --configs float32,auto --iterations 1 --samples 8 --topk 2   # smoke run

DINO-WM's planner size: 196 patches of dim 384 (ViT-S/14 at 196 px), its predictor (depth 6,
16 heads x 64, MLP 2048, history 1, token dim 384 + 20 = 404 via ``action_emb_dim=20``),
300 samples, top-k 30, horizon 5, 30 iterations. Random weights: only speed is measured.
Each configuration (float32, the reduced-precision fast path, and the fast path with its predictor
under torch.compile) runs on its own copy of the model: a warm-up plan first (kernel selection,
allocator, compilation; its time is printed), then ``--repeats`` plans timed with CUDA events
after a synchronize; the figure is the median. A bf16 / fp32 matmul gives the device's
reference rate in the same run. TFLOP/s counts
``TransitionModel.flops_per_forward`` x horizon x samples x iterations (the matmuls). Target on
an H100: at most 1 s per plan.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

from wmvae.config import PredictorConfig
from wmvae.planning import CEMPlanner, PlanProblem
from wmvae.presets import world_model_preset
from wmvae.world_model import PRECISIONS, WorldModel


def build_model(device: torch.device) -> WorldModel:
    torch.manual_seed(0)
    config = world_model_preset("paper", encoder_weights="random")
    config.history = 1
    config.predictor = PredictorConfig(depth=6, heads=16, dim_head=64, mlp_dim=2048, action_emb_dim=20)
    return WorldModel.build(config, device=device).eval()


class Timer:
    """Wall time of a block: CUDA events on a GPU (after a synchronize), perf_counter elsewhere."""

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"
        self.seconds = 0.0

    def __enter__(self) -> "Timer":
        if self.cuda:
            torch.cuda.synchronize()
            self._start, self._end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            self._start.record()
        else:
            self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.cuda:
            self._end.record()
            torch.cuda.synchronize()
            self.seconds = self._start.elapsed_time(self._end) / 1e3
        else:
            self.seconds = time.perf_counter() - self._t0


def matmul_tflops(device: torch.device, dtype: torch.dtype, n: int = 8192, repeats: int = 5) -> float:
    """TFLOP/s of an n^3 matmul on ``device``: the reference rate of this run."""
    a, b = torch.randn(n, n, device=device, dtype=dtype), torch.randn(n, n, device=device, dtype=dtype)
    a @ b
    times = []
    for _ in range(repeats):
        with Timer(device) as timer:
            a @ b
        times.append(timer.seconds)
    return 2 * n**3 / statistics.median(times) / 1e12


def configured(model: WorldModel, config: str, chunk: int | None) -> tuple[WorldModel, torch.dtype]:
    """A copy of ``model`` in one configuration: a precision name, optionally '+compile'
    (the reduced-precision predictor's forward under torch.compile)."""
    precision, _, extra = config.partition("+")
    if precision not in PRECISIONS or extra not in ("", "compile"):
        raise SystemExit(f"--configs: unknown configuration {config!r} (use PRECISION or PRECISION+compile, "
                         f"PRECISION one of {', '.join(PRECISIONS)})")
    own = copy.deepcopy(model)
    # inductor cannot lower oneDNN's fused CPU op: compile the plain copy, and fuse its own way
    dtype = own.set_inference_dtype(precision, chunk=chunk, fused_linear=False if extra == "compile" else None)
    if extra == "compile":
        if dtype == torch.float32:
            raise SystemExit(f"--configs: {config!r}: +compile applies to the reduced-precision copy; it resolved to float32")
        predictor = own._fast_modules()[0]
        predictor.forward = torch.compile(predictor.forward, dynamic=False)
    return own, dtype


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--configs", default="float32,auto,auto+compile",
                        help="comma-separated configurations, each PRECISION or PRECISION+compile")
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--topk", type=int, default=30)
    parser.add_argument("--horizon", type=int, default=5)
    parser.add_argument("--problems", type=int, default=1, help="problems planned together")
    parser.add_argument("--chunk", type=int, default=0, help="trajectories per predictor call (0: all)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("no CUDA device: use --device cpu for the smoke run")
    model = build_model(device)
    n, d = model.latent_shape
    g = torch.Generator().manual_seed(0)
    problems = [
        PlanProblem(
            z_start=torch.randn(1, n, d, generator=g), z_goal=torch.randn(n, d, generator=g), horizon=args.horizon,
            samples=args.samples, topk=args.topk, iterations=args.iterations, seed=i,
        )
        for i in range(args.problems)
    ]
    flops = args.problems * args.samples * args.horizon * args.iterations * model.transition.flops_per_forward(1, 1)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(
        f"# {name}, torch {torch.__version__}; N={n}, D={d}, token dim {model.transition.token_dim}; "
        f"{args.problems} problem(s) x {args.samples} samples, top-k {args.topk}, horizon {args.horizon}, "
        f"{args.iterations} iterations; {flops / 1e12:.2f} TFLOP per run"
    )
    if device.type == "cuda":
        print(f"# matmul 8192^3: bf16 {matmul_tflops(device, torch.bfloat16):.0f} TFLOP/s, "
              f"fp32 {matmul_tflops(device, torch.float32):.0f} TFLOP/s (TF32 {'on' if torch.backends.cuda.matmul.allow_tf32 else 'off'})")
    for config in args.configs.split(","):
        own, dtype = configured(model, config.strip(), args.chunk or None)
        planner = CEMPlanner(own)
        with Timer(device) as warm:
            planner.plan(problems)  # warm-up: kernel selection, allocator, compilation
        times = []
        for _ in range(args.repeats):
            with Timer(device) as timer:
                planner.plan(problems)
            times.append(timer.seconds)
        t = statistics.median(times)
        print(
            f"{config.strip():<16} {str(dtype):<15} seconds per plan {t / args.problems:.3f} (run {t:.3f} s, median of "
            f"{args.repeats}; first run {warm.seconds:.1f} s); {flops / t / 1e12:.2f} TFLOP/s"
        )
        del own, planner
        if device.type == "cuda":
            torch.cuda.empty_cache()


if __name__ == "__main__":
    main()
