"""``wmvae eval`` on a tiny trained run: the report's numbers are consistent and its files exist."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from wmvae import cli
from wmvae.config import tiny_config
from wmvae.evaluation import EvalConfig, evaluate, paired_skill_difference
from wmvae.evaluation.heldout import _bootstrap_skill
from wmvae.models.inference import InferencePredictor
from wmvae.training import TrainConfig, train

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def trained(tmp_path_factory, make_dataset):
    """A tiny run with the per-patch action encoder and delta prediction, and a held-out set."""
    root = tmp_path_factory.mktemp("eval")
    data = make_dataset(root / "train.h5", episodes=4, frames=6)
    heldout = make_dataset(root / "heldout.h5", episodes=3, frames=6, seed=5)
    cfg = tiny_config()
    cfg.predictor.action_encoding = "patch"
    cfg.predictor.predict_delta = True
    tc = TrainConfig(epochs=2, batch_size=8, rollout_horizon=3, novelty_samples=16, val_rollouts=8, progress=False,
                     cache_dir=str(root / "latents"), lr_schedule="cosine", warmup_steps=2, threads=1)
    train(data, root / "run", cfg, tc)
    return root / "run", data, heldout, root / "latents"


def test_cli_writes_the_report_and_prints_the_summary(trained, tmp_path, capsys):
    run_dir, _, heldout, cache = trained
    out = tmp_path / "report"
    argv = ["eval", str(run_dir), "--data", str(heldout), "--out", str(out), "--horizon", "3", "--candidates", "8",
            "--transitions", "6", "--cache-dir", str(cache)]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "open-loop skill" in printed and "candidates" in printed
    report = json.loads((out / "eval.json").read_text())
    assert report["horizon"] == 3 and len(report["skill"]) == 3 and report["episodes"] == 3
    for k in range(3):  # skill is 1 - model / copy, and its interval brackets it
        assert report["skill"][k] == pytest.approx(1 - report["mse_model"][k] / report["mse_copy"][k], rel=1e-6)
        lo, hi = report["skill_ci"][k]
        assert lo <= hi
    assert 1 <= report["rank_median"] <= 8 and report["rank_transitions"] == 6
    assert report["top10_chance"] == pytest.approx(1 / 8)
    # The share splits into the transitions that moved the scene most and the others: a weighted mean of the two.
    halves = report["top10_share_moving_half"], report["top10_share_still_half"]
    assert min(halves) <= report["top10_share"] <= max(halves) and "changed most:" in printed
    assert not report["same_data_as_training"]
    assert report["targets"]["skill_5"]["measured"] is None and "n/a" in printed  # 3 steps cannot judge a 5-step target
    for name in ("eval.md", "skill.png", "strip_ep000.png"):
        assert (out / name).is_file()
    # Each episode's summed errors are kept, and add up to the report's means.
    per = report["per_episode"]
    assert per["episode"] == [0, 1, 2] and sum(per["windows"]) == report["windows"] and len(report["data_sha256"]) == 64
    for k in range(3):
        assert sum(row[k] for row in per["sum_mse_model"]) / report["windows"] == pytest.approx(report["mse_model"][k], rel=1e-9)
        assert sum(row[k] for row in per["sum_mse_copy"]) / report["windows"] == pytest.approx(report["mse_copy"][k], rel=1e-9)
    # A report compared with itself differs by exactly nothing; the script prints that table.
    same = paired_skill_difference(report, report, draws=200)
    assert same["difference"] == [0.0] * 3 and all(lo == hi == 0.0 for lo, hi in same["ci"])
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "compare_evals.py"
    table = subprocess.run([sys.executable, str(script), str(out), str(out / "eval.json"), "--draws", "200"],
                           capture_output=True, text=True, timeout=120)
    assert table.returncode == 0 and "| 1 |" in table.stdout and "+0.000 [+0.000, +0.000]" in table.stdout


def test_evaluating_on_the_training_data_is_flagged(trained, tmp_path):
    run_dir, data, _, cache = trained
    report = evaluate(run_dir, data, tmp_path, EvalConfig(horizon=2, candidates=4, transitions=4, strips=0, cache_dir=str(cache)))
    assert report.same_data_as_training


def test_untrained_delta_model_is_the_copy_baseline(tmp_path):
    """With predict_delta the change starts at zero: an untrained model copies the last latent."""
    from wmvae.models.predictor import TransitionModel

    cfg = tiny_config().predictor
    cfg.predict_delta = True
    model = TransitionModel((16, 32), 4, 1, cfg).eval()
    z = torch.randn(3, 1, 16, 32)
    assert torch.equal(model(z, torch.randn(3, 1, 4)), z)


@pytest.mark.parametrize("encoding", ["linear", "patch"])
def test_inference_copy_matches_the_module_for_both_action_encodings(encoding):
    from wmvae.models.predictor import TransitionModel

    cfg = tiny_config().predictor
    cfg.action_encoding = encoding
    cfg.predict_delta = True
    torch.manual_seed(0)
    model = TransitionModel((16, 32), 4, 2, cfg).eval()
    torch.nn.init.normal_(model.norm.weight)  # a trained (non-zero) output head
    z, a = torch.randn(2, 2, 16, 32), torch.randn(2, 2, 4)
    fast = InferencePredictor(model, torch.float32)
    torch.testing.assert_close(fast(z, a), model(z, a), rtol=1e-4, atol=1e-4)


def test_patch_action_encoding_differs_per_patch():
    from wmvae.models.predictor import PatchActionEncoder

    enc = PatchActionEncoder(16, 4, 6, 32)
    emb = enc(torch.randn(2, 3, 4))
    assert emb.shape == (2, 3, 16, 6)
    assert not torch.allclose(emb[:, :, 0], emb[:, :, 5])


def test_bootstrap_interval_covers_the_point_estimate():
    rng = np.random.default_rng(0)
    err_copy = rng.uniform(1, 2, (40, 2))
    err_model = err_copy * 0.5
    ci = _bootstrap_skill(err_model, err_copy, np.repeat(np.arange(10), 4), 200, 0)
    assert np.allclose(ci, 0.5)


def _report(sum_model, sum_copy, sha="a" * 64, windows=None):
    e = len(sum_model)
    return {"data_sha256": sha, "skill": [0.0] * len(sum_model[0]), "per_episode": {
        "episode": list(range(e)), "windows": windows or [4] * e, "sum_mse_model": sum_model, "sum_mse_copy": sum_copy}}


def test_paired_skill_difference_sees_a_small_consistent_gain_and_refuses_other_data():
    rng = np.random.default_rng(0)
    copy = rng.uniform(1, 3, (24, 2))
    a_err = copy * rng.uniform(0.5, 0.9, (24, 1))  # episodes differ a lot in how well A does ...
    b_err = a_err * 0.97  # ... and B is 3 % better on every one of them
    a, b = _report(a_err.tolist(), copy.tolist()), _report(b_err.tolist(), copy.tolist())
    r = paired_skill_difference(a, b, draws=2000)
    expected = (a_err.sum(0) - b_err.sum(0)) / copy.sum(0)
    np.testing.assert_allclose(r["difference"], expected)
    for (lo, hi), d in zip(r["ci"], r["difference"]):
        assert 0 < lo <= d <= hi  # paired: the interval excludes 0 although the unpaired ones overlap
    assert r["share_b_not_better"] == [0.0, 0.0]
    with pytest.raises(ValueError, match="different data"):
        paired_skill_difference(a, _report(b_err.tolist(), copy.tolist(), sha="b" * 64))
    with pytest.raises(ValueError, match="different episodes"):
        paired_skill_difference(a, _report(b_err.tolist(), copy.tolist(), windows=[3] * 24))
    with pytest.raises(ValueError, match="re-run `wmvae eval`"):
        paired_skill_difference({"skill": [0.1]}, b)


def test_bad_options_are_clear_errors():
    with pytest.raises(ValueError, match="candidates"):
        EvalConfig(candidates=1)
    with pytest.raises(ValueError, match="horizon"):
        EvalConfig(horizon=0)
    with pytest.raises(ValueError, match="dropout_samples"):
        EvalConfig(dropout_samples=1)


def test_the_report_measures_novelty_per_family_and_step(trained, tmp_path):
    run_dir, _, heldout, cache = trained
    report = evaluate(run_dir, heldout, tmp_path, EvalConfig(horizon=3, candidates=4, transitions=4, strips=0, cache_dir=str(cache), bootstrap=50))
    nov = report.novelty
    assert nov is not None and nov["steps"] == 3 and nov["windows"] == report.windows
    assert set(nov["families"]) == {"miss", "inside", "sweep", "beyond"}
    for fam in nov["families"].values():
        assert len(fam["auroc"]) == 3 and all(0.0 <= v <= 1.0 for v in fam["auroc"])
        assert all(lo <= hi for lo, hi in fam["auroc_ci"])
    assert nov["min_auroc"] == min(min(f["auroc"]) for f in nov["families"].values())
    assert nov["in_distribution"] == []  # every family is out of distribution for pushes
    assert report.targets["novelty_min_auroc"]["target"] == 0.9
    assert "Novelty AUROC" in (tmp_path / "eval.md").read_text()
    # Without a VAE the section is skipped, not an error.
    assert evaluate(run_dir, heldout, tmp_path / "off", EvalConfig(horizon=2, candidates=4, transitions=4, strips=0, cache_dir=str(cache), novelty=False)).novelty is None


def test_a_family_the_data_policy_draws_is_measured_but_not_in_the_target(trained, tmp_path, monkeypatch):
    # Cloth's policy grasps a node and carries it 5-20 cm: `inside` there is the data itself.
    from wmvae.evaluation import heldout

    run_dir, _, heldout_data, cache = trained
    monkeypatch.setitem(heldout.POLICY_FAMILIES, "test", ("inside",))  # the tiny run's scene
    report = evaluate(run_dir, heldout_data, tmp_path, EvalConfig(horizon=2, candidates=4, transitions=4, strips=0, cache_dir=str(cache), bootstrap=50))
    nov = report.novelty
    assert nov["in_distribution"] == ["inside"] and "inside" in nov["families"]
    assert nov["min_auroc"] == min(min(f["auroc"]) for name, f in nov["families"].items() if name != "inside")
    assert report.targets["novelty_min_auroc"]["measured"] == nov["min_auroc"]
    assert "not in the target" in "\n".join(heldout.summary_lines(report))
    assert "inside (in distribution here)" in (tmp_path / "eval.md").read_text()


def test_dropout_disagreement_is_a_seeded_variance_that_needs_dropout(trained, tmp_path):
    from wmvae.checkpoint import load_checkpoint
    from wmvae.evaluation.heldout import _chunked
    from wmvae.evaluation.novelty import dropout_scores

    run_dir, _, heldout, cache = trained
    report = evaluate(run_dir, heldout, tmp_path, EvalConfig(horizon=2, candidates=4, transitions=4, strips=0, cache_dir=str(cache),
                                                           bootstrap=20, novelty=False, dropout_samples=3))
    nov = report.dropout_novelty
    assert report.novelty is None and nov is not None and nov["score"].startswith("dropout disagreement over 3")
    assert set(nov["families"]) == {"miss", "inside", "sweep", "beyond"} and nov["steps"] == 2
    assert all(v > 0 for fam in nov["families"].values() for v in fam["mean_score"])
    assert "dropout disagreement" in (tmp_path / "eval.md").read_text()

    model = load_checkpoint(run_dir, parts=("transition",))
    n, d = model.latent_shape
    zh = torch.randn(5, model.history, n, d)
    past = torch.zeros(5, model.history - 1, model.config.action_dim)
    actions = torch.randn(5, 2, model.config.action_dim)
    with torch.no_grad():
        first = dropout_scores(model, zh, past, actions, _chunked, samples=4, seed=1)
        again = dropout_scores(model, zh, past, actions, _chunked, samples=4, seed=1)
        assert first.shape == (5, 2) and np.all(first > 0) and np.array_equal(first, again)
        assert not model.transition.training  # put back in eval mode
        for module in model.transition.modules():  # without dropout the samples agree exactly
            if isinstance(module, torch.nn.Dropout):
                module.p = 0.0
            if hasattr(module, "dropout") and isinstance(module.dropout, float):
                module.dropout = 0.0
        assert np.allclose(dropout_scores(model, zh, past, actions, _chunked, samples=3), 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="dropout samples"):
        dropout_scores(model, zh, past, actions, _chunked, samples=1)


def test_ood_families_are_what_they_say():
    from wmvae.evaluation.novelty import MISS_CLEARANCE_M, PUSH_LENGTH_M, _segment_distance, family_actions

    rng = np.random.default_rng(0)
    low, high = np.array([-0.3, -0.3, -0.3, -0.3]), np.array([0.3, 0.3, 0.3, 0.3])
    heap = rng.uniform(-0.1, 0.1, size=(200, 2))
    miss = family_actions("miss", heap, 32, low, high, rng)
    assert np.all(_segment_distance(miss[:, :2], miss[:, 2:], heap) >= MISS_CLEARANCE_M)
    inside = family_actions("inside", heap, 32, low, high, rng)
    assert np.all(np.min(np.linalg.norm(inside[:, None, :2] - heap[None], axis=-1), axis=1) < 1e-9)
    assert np.all(np.linalg.norm(inside[:, 2:] - inside[:, :2], axis=1) <= PUSH_LENGTH_M[1] + 1e-9)
    sweep = family_actions("sweep", heap, 32, low, high, rng)
    assert np.all(np.linalg.norm(sweep[:, 2:] - sweep[:, :2], axis=1) > 0.5)  # edge to edge, not a short push
    for acts in (miss, inside, sweep):
        assert np.all(acts >= low - 1e-9) and np.all(acts <= high + 1e-9)
    with pytest.raises(ValueError, match="unknown out-of-distribution family"):
        family_actions("teleport", heap, 1, low, high, rng)


def test_residual_stream_probe_reads_every_block_and_the_true_change(trained, tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    from residual_stream import stream_rows

    run_dir, _, heldout, cache = trained
    rows = stream_rows(str(run_dir), str(heldout), frames=1000, cache_dir=str(cache))
    depth = tiny_config().predictor.depth
    assert [name for name, *_ in rows] == ["input"] + [f"block {i}" for i in range(depth)] + [
        "final norm", "predicted change", "true change"]
    assert all(rms > 0 and 0 < varying for _, rms, varying in rows)
    # Over every held-out transition the true change is what copying the last latent gets wrong.
    report = evaluate(run_dir, heldout, tmp_path, EvalConfig(horizon=1, candidates=4, transitions=4, strips=0,
                                                            novelty=False, cache_dir=str(cache)))
    assert rows[-1][1] ** 2 == pytest.approx(report.mse_copy[0], rel=1e-4)
