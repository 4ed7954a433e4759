"""One MPC episode against a planner server: observe, plan, execute the first k actions, repeat
(the schedule is :class:`wmvae.planning.mpc.RecedingHorizon`, the project's one MPC loop).

    reset(seed) -> sample_goal(seed') -> loop until the action budget is spent:
        plan = client.plan(observation, goal image, warm start = previous plan's remainder)
        execute plan.actions[:k] in the simulator, recording the Chamfer distance to the
        goal particles after every action

Everything that decides the start and the goal derives from (bench seed, scene, episode
index), never from w, so that every novelty weight is measured on the same start/goal
pairs. The CEM's sampling seed of each plan is derived the same way.

Where the start and goal come from is the spec's :class:`sim_runner.episode_spec.GoalSource`: ``teleport`` (the
default, DINO-WM's protocol: a random reset and the scene's ``sample_goal``, a teleported
and possibly unreachable state) or ``episode`` (frame 0 and frame K of episode ``e`` of a
held-out data set: the start is re-simulated from the episode's reset seed and checked
against the recording; the goal is reachable, since K recorded actions reached it).

:func:`sim_runner.baselines.run_baseline` measures the same start/goal pairs without a
planner: no action, the random data-collection policy, or (episode goals) a replay of the
recorded actions.

An episode's wall time is split into simulation (reset, goal, every step), planning (the
server's own time, from its timings) and transport (the client's round trip minus the
server's time: serialisation, HTTP/gRPC, PNG coding); figures are timed apart.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from client import PlannerClient
from client.results import PlanResult
from sim_runner.episode_files import save_episode_data, save_figures, write_json
from sim_runner.episode_spec import EpisodeSpec, start_goal_seeds
from wmvae.data import ACTION_DIM
from wmvae.planning.mpc import Turn, elites_for

if TYPE_CHECKING:
    from sim_runner.baselines import BaselineSpec

log = logging.getLogger(__name__)

@dataclass
class PlanRecord:
    """One call to ``plan`` within an episode."""

    step: int
    """Actions executed before this plan."""
    executed: int
    """Actions of this plan that were executed (k, or fewer at the end of the budget)."""
    seed: int
    total_cost: float
    goal_cost: float
    novelty_cost: float
    novelty: list[float]
    """(T,) predicted L_r of every step of the plan."""
    iterations: int
    round_trip_s: float
    server_s: float
    transport_s: float
    retry_wait_s: float
    attempts: int
    server_timings: dict[str, float]
    actions: list[list[float]]
    """(T, 4) the whole plan, metres."""


@dataclass
class EpisodeTimings:
    """Where an episode's time went, seconds. ``wall_s`` excludes figures (``figure_s``)."""

    wall_s: float = 0.0
    setup_s: float = 0.0
    """Reset and goal sampling (simulation, before the first plan)."""
    sim_s: float = 0.0
    """Executing actions (simulation and rendering)."""
    plan_round_trip_s: float = 0.0
    planning_s: float = 0.0
    """The server's time for the plans (its ``total_s``: queue, encode, CEM)."""
    transport_s: float = 0.0
    """Round trip minus server time."""
    retry_wait_s: float = 0.0
    other_s: float = 0.0
    """Chamfer distances, bookkeeping."""
    figure_s: float = 0.0

    @property
    def simulation_s(self) -> float:
        return self.setup_s + self.sim_s


@dataclass
class EpisodeResult:
    """Everything recorded about one episode; :meth:`to_dict` is its JSON record."""

    key: str
    spec: EpisodeSpec
    reset_seed: int
    goal_seed: int | None
    """None for episode goals (the goal is a recorded frame)."""
    initial_cd: float
    """Chamfer distance (metres) between the start and goal particles."""
    final_cd: float
    """Chamfer distance (metres) after the last executed action: the metric."""
    cd_per_step: list[float]
    """(K,) Chamfer distance after each executed action (model step), metres."""
    predicted_novelty: list[float]
    """(K,) L_r the plan predicted for each executed action's resulting state."""
    actions: list[list[float]]
    """(K * F, 4) executed environment actions, metres, as clipped by the scene."""
    plans: list[PlanRecord]
    timings: EpisodeTimings
    model: str = ""
    encoder: str = ""
    """The served model's encoder label (names a random-init encoder as such)."""
    clipped_actions: int = 0
    files: dict[str, str] = field(default_factory=dict)
    finished_at: float = 0.0
    start_deviation: float | None = None
    """Episode goals: max |reset particle - recorded frame-0 particle|, metres."""

    @property
    def cd_ratio(self) -> float:
        return cd_ratio(self.final_cd, self.initial_cd)

    def to_dict(self) -> dict[str, Any]:
        d = {
            "key": self.key,
            "kind": "mpc",
            **self.spec.to_dict(),
            **outcome_fields(self),
            "predicted_novelty": self.predicted_novelty,
            "actions": self.actions,
            "clipped_actions": self.clipped_actions,
            "model": self.model,
            "encoder": self.encoder,
            "timings": {**asdict(self.timings), "simulation_s": self.timings.simulation_s},
            "plans": [asdict(p) for p in self.plans],
            "files": self.files,
            "finished_at": self.finished_at,
        }
        return d


def _plan_record(step: int, executed: int, seed: int, plan: PlanResult) -> PlanRecord:
    t = plan.timings
    return PlanRecord(
        step=step,
        executed=executed,
        seed=seed,
        total_cost=float(plan.total_cost),
        goal_cost=float(plan.goal_cost),
        novelty_cost=float(plan.novelty_cost),
        novelty=[float(v) for v in plan.novelty],
        iterations=int(plan.iterations),
        round_trip_s=t.round_trip_s,
        server_s=t.server_total_s,
        transport_s=t.transport_s,
        retry_wait_s=t.retry_wait_s,
        attempts=t.attempts,
        server_timings=dict(t.server),
        actions=plan.actions.astype(float).tolist(),
    )


OUTCOME_FIELDS = ("reset_seed", "goal_seed", "start_deviation", "initial_cd", "final_cd", "cd_ratio", "cd_per_step")
"""What every results.jsonl row says of its start, goal and outcome, MPC and baseline alike."""


def outcome_fields(result: Any) -> dict[str, Any]:
    """The :data:`OUTCOME_FIELDS` of an episode or baseline result, in that order."""
    return {name: getattr(result, name) for name in OUTCOME_FIELDS}


def cd_ratio(final_cd: float, initial_cd: float) -> float:
    """final / start Chamfer distance (NaN when the start already is the goal)."""
    return float(final_cd) / float(initial_cd) if initial_cd > 0 else float("nan")


def make_scene(spec: "EpisodeSpec | BaselineSpec"):
    """The simulator scene of ``spec`` (imported here: pybullet is only needed to simulate).

    Episode goals build it from the data set's recorded scene config (the overrides in
    ``scene_kwargs`` on top), so that a reset reproduces the recorded start.
    """
    from sim_runner.scenes import make_scene as _make

    if spec.goal.is_episode:
        from sim_runner.goals import recorded_scene_config
        from wmvae.data import open_dataset

        with open_dataset(spec.goal.data) as ds:
            config = recorded_scene_config(ds)
        return _make(spec.scene, config=config, **dict(spec.scene_kwargs))
    return _make(spec.scene, **dict(spec.scene_kwargs))


@dataclass
class StartAndGoal:
    """An episode's first observation, its particles and its goal."""

    observation: np.ndarray
    particles: np.ndarray
    goal: Any
    """A scene ``Goal`` (image, particles)."""
    reset_seed: int
    goal_seed: int | None
    start_deviation: float | None = None


def start_and_goal(spec: "EpisodeSpec | BaselineSpec", scene: Any) -> StartAndGoal:
    """Reset ``scene`` to the start of ``spec`` and make its goal (see :class:`GoalSource`)."""
    if spec.goal.is_episode:
        from sim_runner.goals import episode_start, goal_from_episode
        from wmvae.data import open_dataset

        with open_dataset(spec.goal.data) as ds:
            obs, info, deviation = episode_start(scene, ds, spec.episode)
            goal = goal_from_episode(ds, spec.episode, spec.goal.steps)
            reset_seed = int(ds.seeds[spec.episode])
        return StartAndGoal(obs, np.asarray(info["particles"]), goal, reset_seed, None, deviation)
    reset_seed, goal_seed, _ = start_goal_seeds(spec.seed, spec.episode, spec.scene)
    obs, info = scene.reset(reset_seed)
    goal = scene.sample_goal(goal_seed)
    return StartAndGoal(obs, np.asarray(info["particles"]), goal, reset_seed, goal_seed)


def run_episode(
    planner: PlannerClient,
    spec: EpisodeSpec,
    *,
    out_dir: Path | None = None,
    figures: bool = True,
    gif: bool = False,
    video: bool = False,
    encoder_label: str = "",
    scene: Any = None,
    record_data: bool = False,
) -> EpisodeResult:
    """Run one MPC episode of ``spec`` against ``planner``; save its record and figures in ``out_dir``.

    ``scene`` may be an already built scene of ``spec.scene`` (it is reset, not closed).
    Figures need one extra ``rollout`` call per plan (decoded predictions of the executed
    actions from the observation that plan started from). ``record_data`` also saves the
    episode as training data, ``episodes/SCENE/wW/epNNN.npz`` (see :mod:`sim_runner.bench_record`); what an episode leaves
    in ``out_dir`` is :mod:`sim_runner.episode_files`'.
    """
    timings = EpisodeTimings()
    t_start = time.perf_counter()
    own_scene = scene is None
    scene = make_scene(spec) if own_scene else scene
    try:
        t0 = time.perf_counter()
        start = start_and_goal(spec, scene)
        timings.setup_s = time.perf_counter() - t0
        trace = _Trace(
            frames=[start.observation], goal_image=start.goal.image, goal_particles=np.asarray(start.goal.particles),
            env_frames=[start.observation], env_particles=[np.asarray(start.particles, dtype=np.float32)],
        )
        schedule = spec.settings.schedule()
        while not schedule.done:
            turn = schedule.turn()
            plan = _plan_turn(planner, spec, turn, trace, timings)
            _execute(scene, plan, turn.execute, trace, timings)
            schedule.advance(plan.actions, turn.execute, plan.elites if spec.settings.elite_memory else None)
        timings.wall_s = time.perf_counter() - t_start
        timings.other_s = max(0.0, timings.wall_s - timings.setup_s - timings.sim_s - timings.plan_round_trip_s - timings.retry_wait_s)
        result = _result(spec, start, trace, timings, encoder_label)
        if out_dir is not None and record_data:
            result.files["data"] = save_episode_data(
                Path(out_dir), spec, trace.env_frames, trace.executed, trace.env_particles, start.reset_seed,
            )
        if out_dir is not None:
            t2 = time.perf_counter()
            save_figures(planner, result, trace.frames, trace.plan_starts, start.goal.image, Path(out_dir), figures=figures, gif=gif, video=video)
            timings.figure_s = time.perf_counter() - t2
        result.finished_at = time.time()
        if out_dir is not None:
            write_json(Path(out_dir) / result.files["json"], result.to_dict())
        return result
    finally:
        if own_scene:
            scene.close()


def _result(spec: EpisodeSpec, start: StartAndGoal, trace: "_Trace", timings: EpisodeTimings, encoder_label: str) -> EpisodeResult:
    """The record of a finished episode (its files are added by the caller)."""
    return EpisodeResult(
        key=spec.key,
        spec=spec,
        reset_seed=start.reset_seed,
        goal_seed=start.goal_seed,
        start_deviation=start.start_deviation,
        initial_cd=float(_chamfer(start.particles, trace.goal_particles)),
        final_cd=float(trace.cds[-1]),
        cd_per_step=[float(v) for v in trace.cds],
        predicted_novelty=trace.novelty,
        actions=[a.astype(float).tolist() for a in trace.executed],
        plans=trace.plans,
        timings=timings,
        model=spec.model or spec.scene,
        encoder=encoder_label,
        clipped_actions=trace.clipped,
    )


@dataclass
class _Trace:
    """What an episode recorded so far."""

    frames: list[np.ndarray]
    """The observation before the first action, then after every action (model step)."""
    goal_image: np.ndarray
    goal_particles: np.ndarray
    plan_starts: list[tuple[int, np.ndarray]] = field(default_factory=list)
    """(frame index, executed actions) per plan, for the figures."""
    executed: list[np.ndarray] = field(default_factory=list)
    cds: list[float] = field(default_factory=list)
    novelty: list[float] = field(default_factory=list)
    plans: list[PlanRecord] = field(default_factory=list)
    clipped: int = 0
    env_frames: list[np.ndarray] = field(default_factory=list)
    """The observation before the first action, then after every environment action."""
    env_particles: list[np.ndarray] = field(default_factory=list)
    """(P, 3) particles of every ``env_frames`` entry."""


def _plan_turn(planner: PlannerClient, spec: EpisodeSpec, turn: Turn, trace: _Trace, timings: EpisodeTimings) -> PlanResult:
    """Plan from the latest observation; the warm start is the previous plan's unexecuted
    remainder (scene units), which the server pads with its prior mean up to the horizon; the
    warm elites, the previous plan's kept elites shifted alike (iCEM's memory across steps)."""
    s = spec.settings
    plan_seed = (spec.seeds[2] + len(trace.plans)) % (2**31)
    plan = planner.plan(
        trace.frames[-1], trace.goal_image, model=spec.model or spec.scene, novelty_weight=spec.novelty_weight,
        horizon=turn.horizon, samples=s.samples, topk=s.topk, iterations=s.iterations, seed=plan_seed,
        warm_start=turn.warm_start, warm_elites=elites_for(turn.warm_elites, s.samples), planner=s.planner, planner_options=dict(s.planner_options) or None,
        novelty_scale=None if s.novelty_scale == "raw" else s.novelty_scale,
    )
    timings.plan_round_trip_s += plan.timings.round_trip_s
    timings.planning_s += plan.timings.server_total_s
    timings.transport_s += plan.timings.transport_s
    timings.retry_wait_s += plan.timings.retry_wait_s
    trace.plans.append(_plan_record(len(trace.cds), turn.execute, plan_seed, plan))
    trace.plan_starts.append((len(trace.frames) - 1, plan.actions[: turn.execute]))
    return plan


def _execute(scene: Any, plan: PlanResult, k: int, trace: _Trace, timings: EpisodeTimings) -> None:
    """Execute the first ``k`` actions of ``plan``, recording the Chamfer distance after each."""
    for i, row in enumerate(plan.actions[:k]):
        # One model step is frameskip environment actions of 4 numbers (the paper: 1). Executed
        # as stored (float32, as collection does; the wire is float32 already): a granular heap
        # amplifies even float rounding, so a recorded episode replays exactly only if that ran.
        for action in np.asarray(row, dtype=np.float32).reshape(-1, ACTION_DIM):
            t1 = time.perf_counter()
            obs, _, _, _, info = scene.step(action)
            timings.sim_s += time.perf_counter() - t1
            trace.clipped += int(bool(info.get("clipped", False)))
            trace.executed.append(np.asarray(info.get("action", action), dtype=np.float32))
            trace.env_frames.append(obs)
            trace.env_particles.append(np.asarray(info["particles"], dtype=np.float32))
        trace.cds.append(_chamfer(info["particles"], trace.goal_particles))
        trace.frames.append(obs)
        trace.novelty.append(float(plan.novelty[i]) if i < len(plan.novelty) else float("nan"))


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    from sim_runner.metrics import chamfer_distance  # scipy: only needed to simulate

    return float(chamfer_distance(a, b))
