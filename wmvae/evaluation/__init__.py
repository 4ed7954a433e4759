"""The world model's health check on held-out episodes (``wmvae eval``), run before planning.

A model plans only if its predictions depend on the action and beat doing nothing. On
episodes the model never saw (collected with another seed), this measures:

- **open-loop skill per horizon** k = 1..K: ``skill_k = 1 - MSE(pred_k, z_{t+k}) / MSE(z_t, z_{t+k})``,
  the latent MSE of the k-step open-loop rollout under the recorded actions against that of
  copying the last observed latent (skill 0: no better than doing nothing), with a 95 %
  bootstrap interval over episodes;
- **action identifiability**: for one-step transitions, the rank of the recorded action among
  ``candidates`` actions (the recorded one and actions of other held-out transitions) by the
  model's cost ``MSE(pred(z_t, a), z_{t+1})``, and the share ranked in the top 10 %, also on the
  half of the transitions that changed the scene most and on the other half (where an action
  barely moves the scene, other candidates that miss it too are as right);
- **novelty of predictions** (:mod:`wmvae.evaluation.novelty`): the AUROC, per step, between
  the VAE's scores of rollouts under the recorded actions and under out-of-distribution
  actions of four families (pushes that miss, pushes from inside the object, long sweeps,
  actions beyond the range), with 95 % bootstrap intervals over episodes;
- **decoded strips**: the frames, their decoded latents and the decoded open-loop predictions.

Outputs in OUT (default RUN_DIR/eval-<data stem>/): ``eval.json``, ``eval.md``,
``skill.png`` and ``strip_epNNN.png``. ``eval.json`` keeps each episode's summed errors, so two
models evaluated on the same data compare pairwise (:func:`paired_skill_difference`,
``benchmarks/compare_evals.py``).
"""

from wmvae.evaluation.heldout import (
    EVAL_JSON,
    EVAL_MD,
    NOVELTY_TARGET,
    SKILL_PNG,
    TARGETS,
    EvalConfig,
    EvalReport,
    evaluate,
    paired_skill_difference,
    summary_lines,
)

__all__ = [
    "EVAL_JSON",
    "EVAL_MD",
    "NOVELTY_TARGET",
    "SKILL_PNG",
    "TARGETS",
    "EvalConfig",
    "EvalReport",
    "evaluate",
    "paired_skill_difference",
    "summary_lines",
]
