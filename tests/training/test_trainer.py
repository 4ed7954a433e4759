"""End-to-end training on tiny synthetic data: the CLI, resuming, the cache, loading, errors."""

import argparse
import json
import shutil

import numpy as np
import pytest
import torch

from wmvae import cli
from wmvae.checkpoint import load_checkpoint
from wmvae.config import tiny_config
from wmvae.encoders import DinoV2Encoder
from wmvae.training import TrainConfig, train, train_preset
from wmvae.training.cli import add_arguments, configs_from_args
from wmvae.training.novelty import GROUPS
from wmvae.training.losses import decoder_loss, rollout_loss, transition_loss
from wmvae.training.windows import gather_rollouts, gather_windows, window_starts
from wmvae.world_model import WorldModel

pytestmark = pytest.mark.unit

RUN_FILES = (
    "config.json",
    "transition.safetensors",
    "vae.safetensors",
    "decoder.safetensors",
    "metrics.jsonl",
    "curves.png",
    "val_rollout.png",
    "novelty_report.json",
    "novelty_hist.png",
    "train_summary.json",
    "training/run.json",
    "training/transition.pt",
)


def _records(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def first_run(tmp_path_factory, tiny_h5):
    """One epoch of every stage through ``wmvae train`` (the CLI smoke test)."""
    root = tmp_path_factory.mktemp("run")
    run_dir, cache = root / "run", root / "latents"
    argv = ["train", "--data", str(tiny_h5), "--out", str(run_dir), "--preset", "tiny", "--epochs", "1"]
    argv += ["--cache-dir", str(cache), "--progress", "false", "--threads", "1"]
    assert cli.main(argv) == 0
    return run_dir, cache


def test_cli_run_writes_a_complete_run_directory(first_run):
    run_dir, cache = first_run
    for name in RUN_FILES:
        assert (run_dir / name).is_file(), name
    assert len(list(cache.glob("*.safetensors"))) == 1
    config = json.loads((run_dir / "config.json").read_text())
    assert config["scene"] == "test" and len(config["data_sha256"]) == 64
    assert len(config["action_mean"]) == 4 and config["action_low"] == [-1.0] * 4
    assert config["novelty_train_mean"] > 0 and "random" in config["encoder_weights_source"]
    assert config["dropout_train_mean"] > 0  # the unit of scaled weights with the dropout source
    report = json.loads((run_dir / "novelty_report.json").read_text())
    assert set(report["groups"]) == set(GROUPS)
    # The VAE separates what it never saw (the seeded tiny run gives 1.0 and 0.81): a novelty
    # score that stopped depending on its input would sit at 0.5.
    assert report["auroc"]["validation_vs_predicted_ood"] > 0.9
    assert report["auroc"]["validation_vs_other_scene"] > 0.6
    assert set(report["auroc"]) >= {"validation_vs_predicted_ood", "validation_vs_other_scene", "rollout_id_vs_rollout_ood"}
    assert [(r["stage"], r["epoch"]) for r in _records(run_dir)] == [("transition", 1), ("vae", 1), ("decoder", 1)]
    transition = _records(run_dir)[0]
    assert len(transition["val_rollout_mse"]) == 3 and transition["val_one_step_mse"] > 0


def test_result_loads_through_the_facade(first_run):
    run_dir, _ = first_run
    model = load_checkpoint(run_dir)
    n, d = model.latent_shape
    z = torch.randn(2, 1, n, d)
    pred = model.rollout(z, torch.zeros(2, 3, model.step_action_dim))
    assert pred.shape == (2, 3, n, d) and model.novelty(pred).shape == (2, 3)
    assert model.decode(pred).shape[-1] == 3
    assert model.novelty_train_mean > 0


def test_rerun_resumes_after_the_last_epoch_and_reuses_the_cache(first_run, tmp_path, tiny_h5, monkeypatch):
    run_dir = tmp_path / "run"
    shutil.copytree(first_run[0], run_dir)

    def no_encoding(self, *args, **kwargs):
        raise AssertionError("a cached data set must not be encoded again")

    monkeypatch.setattr(DinoV2Encoder, "patch_tokens", no_encoding)
    argv = ["train", "--data", str(tiny_h5), "--out", str(run_dir), "--epochs", "2"]
    argv += ["--cache-dir", str(first_run[1]), "--progress", "false", "--threads", "1"]
    # Without --preset the run keeps its own settings; the novelty report's synthetic
    # other-scene images need the encoder, so that one call is let through.
    monkeypatch.setattr(WorldModel, "encode", lambda self, images: torch.zeros(len(images), *self.latent_shape))
    assert cli.main(argv) == 0
    records = _records(run_dir)
    assert [(r["stage"], r["epoch"]) for r in records] == [
        ("transition", 1), ("vae", 1), ("decoder", 1), ("transition", 2), ("vae", 2), ("decoder", 2)
    ]
    assert records[:3] == _records(first_run[0])  # the first epochs were not re-run
    summary = json.loads((run_dir / "train_summary.json").read_text())
    assert summary["epochs_run"] == {"transition": [2], "vae": [2], "decoder": [2]}
    assert summary["cache"]["hit"] is True
    assert [i["epochs_run"]["transition"] for i in summary["invocations"]] == [[1, 1], [2, 2]]


def test_a_few_steps_lower_the_losses(tiny_h5):
    torch.manual_seed(0)
    model = WorldModel.build(tiny_config())
    from wmvae.training.data import open_training_data

    with open_training_data(tiny_h5) as data:
        images = np.stack([data.images[e] for e in range(data.num_episodes)])
        actions = torch.as_tensor(data.actions)
    e, t = images.shape[:2]
    latents = model.encode(images.reshape(e * t, *images.shape[2:])).reshape(e, t, *model.latent_shape)
    idx = window_starts(np.arange(e), t, 1, 1)
    z, a, target = gather_windows(latents, actions, idx, 1, 1)
    targets_u8 = torch.as_tensor(images.reshape(e * t, *images.shape[2:])).permute(0, 3, 1, 2).contiguous()
    flat = latents.reshape(e * t, *model.latent_shape)
    model.vae.set_input_stats(flat)
    roll = gather_rollouts(latents, actions, window_starts(np.arange(e), t, 1, 1, extra_steps=1), 1, 1, 2)
    checks = [
        (model.transition, lambda: transition_loss(model.transition, z, a, target), 1e-3),
        (model.transition, lambda: rollout_loss(model.transition, *roll), 1e-3),
        (model.vae, lambda: model.vae.loss(flat)["loss"], 1e-2),
        (model.decoder, lambda: decoder_loss(model.decoder, flat, targets_u8), 3e-3),
    ]
    for module, loss_fn, lr in checks:
        module.train()
        opt = torch.optim.Adam(module.parameters(), lr=lr)
        losses = []
        for _ in range(15):
            loss = loss_fn()
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        assert losses[-1] < 0.9 * losses[0], (type(module).__name__, losses)


def _quick(tmp_path) -> TrainConfig:
    cfg = train_preset("tiny")
    cfg.progress = False
    cfg.cache_dir = str(tmp_path / "latents")
    return cfg


def test_the_one_step_rollout_loss_is_teacher_forcing(tiny_h5):
    torch.manual_seed(0)
    model = WorldModel.build(tiny_config()).eval()  # no dropout: the two passes must match
    assert model.config.history == 1
    latents = torch.randn(2, 4, *model.latent_shape)
    actions = torch.randn(2, 3, model.step_action_dim)
    idx = window_starts(np.arange(2), 4, 1, 1)
    torch.testing.assert_close(
        rollout_loss(model.transition, *gather_rollouts(latents, actions, idx, 1, 1, 1)),
        transition_loss(model.transition, *gather_windows(latents, actions, idx, 1, 1)),
    )


def test_a_multi_step_loss_trains_and_refuses_more_steps_than_the_episodes_hold(tmp_path, tiny_h5):
    cfg = _quick(tmp_path)
    cfg.epochs, cfg.vae_epochs, cfg.decoder_epochs, cfg.rollout_loss_steps = 1, 1, 1, 3
    result = train(tiny_h5, tmp_path / "k3", tiny_config(), cfg)
    assert np.isfinite(_records(result.run_dir)[0]["train_loss"])
    cfg.rollout_loss_steps = 4  # 4-frame episodes hold 3 model steps after one history frame
    with pytest.raises(ValueError, match="rollout_loss_steps=4"):
        train(tiny_h5, tmp_path / "k4", tiny_config(), cfg)


def test_missing_and_malformed_data_files_are_clear_errors(tmp_path, make_dataset):
    missing = tmp_path / "nope.h5"
    with pytest.raises(FileNotFoundError, match="nope.h5"):
        train(missing, tmp_path / "run", tiny_config(), _quick(tmp_path))
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"this is not HDF5")
    with pytest.raises(ValueError, match="garbage.h5"):
        train(garbage, tmp_path / "run", tiny_config(), _quick(tmp_path))
    one = make_dataset(tmp_path / "one.h5", episodes=1)
    with pytest.raises(ValueError, match="one.h5.*at least 2"):
        train(one, tmp_path / "run", tiny_config(), _quick(tmp_path))


def test_cli_reports_a_missing_file(tmp_path, capsys):
    rc = cli.main(["train", "--data", str(tmp_path / "absent.h5"), "--out", str(tmp_path / "run"), "--preset", "tiny"])
    assert rc == 2 and "absent.h5" in capsys.readouterr().err


def test_resuming_on_another_data_set_is_refused(first_run, tmp_path, other_scene_h5, make_dataset):
    run_dir = tmp_path / "run"
    shutil.copytree(first_run[0], run_dir)
    with pytest.raises(ValueError, match=r"other.h5.*scene 'other'"):
        train(other_scene_h5, run_dir, tiny_config(), _quick(tmp_path))
    same_scene = make_dataset(tmp_path / "changed.h5", seed=5)
    with pytest.raises(ValueError, match=r"changed.h5.*differs"):
        train(same_scene, run_dir, tiny_config(), _quick(tmp_path))


def test_finished_run_only_rewrites_reports_with_another_other_scene(first_run, tmp_path, tiny_h5, other_scene_h5):
    run_dir = tmp_path / "run"
    shutil.copytree(first_run[0], run_dir)
    cfg = _quick(tmp_path)
    cfg.cache_dir = str(first_run[1])
    cfg.epochs = 1
    cfg.novelty_other_data = str(other_scene_h5)
    result = train(tiny_h5, run_dir, tiny_config(), cfg)
    assert result.epochs_run == {"transition": [], "vae": [], "decoder": []}
    report = json.loads((run_dir / "novelty_report.json").read_text())
    assert report["other_scene_name"] == "other" and "other.h5" in report["other_scene_source"]


def test_a_step_budget_decides_the_transition_epochs(tmp_path, tiny_h5):
    tc = TrainConfig(epochs=20, steps=100)
    assert tc.transition_epochs(54) == 2 and tc.transition_epochs(12) == 9
    assert TrainConfig(epochs=20).transition_epochs(12) == 20
    with pytest.raises(ValueError, match="steps must be >= 0"):
        TrainConfig(steps=-1)
    run_dir = tmp_path / "run"
    argv = ["train", "--data", str(tiny_h5), "--out", str(run_dir), "--preset", "tiny", "--steps", "3", "--vae-epochs", "1",
            "--decoder-epochs", "1", "--cache-dir", str(tmp_path / "latents"), "--progress", "false", "--threads", "1"]
    assert cli.main(argv) == 0
    transition = [r for r in _records(run_dir) if r["stage"] == "transition"]
    per_epoch = transition[0]["steps"]
    assert len(transition) == -(-3 // per_epoch) and transition[-1]["steps"] >= 3


def test_epochs_given_alone_override_the_presets_step_budget(tmp_path):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = str(tmp_path / "new")
    _, _, tc = configs_from_args(parser.parse_args(["--data", "d.h5", "--out", out, "--preset", "cpu"]))
    assert tc.steps == 1080
    _, _, tc = configs_from_args(parser.parse_args(["--data", "d.h5", "--out", out, "--preset", "cpu", "--epochs", "5"]))
    assert tc.steps == 0 and tc.epochs == 5
    _, _, tc = configs_from_args(parser.parse_args(["--data", "d.h5", "--out", out, "--epochs", "5", "--steps", "50"]))
    assert tc.steps == 50
    _, _, tc = configs_from_args(parser.parse_args(["--data", "d.h5", "--out", out, "--preset", "cpu"]))
    assert (tc.vae_max_steps, tc.decoder_max_steps) == (4500, 3400)
    _, _, tc = configs_from_args(parser.parse_args(["--data", "d.h5", "--out", out, "--preset", "cpu", "--vae-epochs", "40"]))
    assert tc.vae_epochs == 40 and tc.vae_max_steps == 0 and tc.decoder_max_steps == 3400


def test_the_preset_schedule_follows_the_data_sets_scene(tmp_path, make_dataset):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    rope = str(make_dataset(tmp_path / "rope.h5", scene="rope"))
    other = str(make_dataset(tmp_path / "other.h5", scene="granular"))
    out = str(tmp_path / "new")
    _, _, tc = configs_from_args(parser.parse_args(["--data", rope, "--out", out, "--preset", "cpu"]))
    assert tc.lr == 1e-3 and tc.steps == 1080  # only what was measured for Rope changes
    _, _, tc = configs_from_args(parser.parse_args(["--data", other, "--out", out, "--preset", "cpu"]))
    assert tc.lr == 2e-3
    _, _, tc = configs_from_args(parser.parse_args(["--data", rope, "--out", out, "--preset", "cpu", "--lr", "3e-3"]))
    assert tc.lr == 3e-3  # an option given still wins
    _, _, tc = configs_from_args(parser.parse_args(["--data", str(tmp_path / "missing.h5"), "--out", out, "--preset", "cpu"]))
    assert tc.lr == 2e-3  # the trainer, not the preset lookup, reports the missing file
    assert train_preset("cpu", scene="rope").lr == 1e-3 and train_preset("paper", scene="rope").lr == TrainConfig().lr
    assert train_preset("cpu-resnet", scene="rope").lr == 1e-3 and train_preset("cpu-resnet", scene="cloth").lr == 2e-3


def test_the_vae_can_also_learn_the_models_own_predictions(tmp_path, tiny_h5, monkeypatch):
    from wmvae.training import stages as stages_mod

    with pytest.raises(ValueError, match="vae_targets must be one of"):
        TrainConfig(vae_targets="predicted-only")
    seen = {}
    real = stages_mod.predicted_latents

    def spy(model, latents, acts, episodes, count, horizon, seed):
        out = real(model, latents, acts, episodes, count, horizon, seed)
        seen.update(count=count, shape=tuple(out.shape), episodes=set(episodes.tolist()))
        return out

    monkeypatch.setattr(stages_mod, "predicted_latents", spy)
    tc = TrainConfig(epochs=1, batch_size=8, rollout_horizon=2, novelty_samples=8, val_rollouts=4, progress=False,
                     cache_dir=str(tmp_path / "latents"), threads=1, vae_targets="encoded+predicted")
    result = train(tiny_h5, tmp_path / "run", tiny_config(), tc)
    info = json.loads((tmp_path / "run" / "training" / "run.json").read_text())
    train_eps = info["split"]["train"]
    assert seen["count"] == len(train_eps) * 4  # as many predictions as encoded training frames (4 frames each)
    assert seen["shape"][0] == seen["count"] and seen["episodes"] == set(train_eps)  # from training windows only
    assert result.config.novelty_train_mean > 0
    vae = [r for r in _records(tmp_path / "run") if r["stage"] == "vae"]
    assert vae and vae[0]["samples_per_second"] > 0


def test_init_from_starts_from_the_source_run_and_keeps_its_action_normalisation(first_run, tmp_path, make_dataset):
    from wmvae.training.finetune import init_from_run

    source = load_checkpoint(first_run[0])
    fresh = WorldModel.build(tiny_config(source.config.scene), encoder=source.encoder)
    init_from_run(fresh, first_run[0])
    for part in ("transition", "vae", "decoder"):
        for name, tensor in getattr(source, part).state_dict().items():
            torch.testing.assert_close(getattr(fresh, part).state_dict()[name], tensor, msg=f"{part}.{name}")
    torch.testing.assert_close(fresh.action_std, source.action_std)

    # A fine-tuning run on new data keeps the source's action statistics (new ones would move
    # every action the action encoder learned) and records where it started.
    new_data = make_dataset(tmp_path / "more.h5", seed=5)
    cfg = _quick(tmp_path)
    cfg.epochs = cfg.vae_epochs = cfg.decoder_epochs = 1
    cfg.init_from = str(first_run[0])
    result = train(new_data, tmp_path / "tuned", tiny_config(), cfg)
    tuned = load_checkpoint(result.run_dir)
    torch.testing.assert_close(tuned.action_mean, source.action_mean)
    info = json.loads((result.run_dir / "training" / "run.json").read_text())
    assert info["train"]["init_from"] == str(first_run[0])

    # Resuming it from another run is refused.
    cfg.init_from = str(tmp_path / "tuned")
    with pytest.raises(ValueError, match="init_from was"):
        train(new_data, tmp_path / "tuned", tiny_config(), cfg)


def test_init_from_a_run_that_does_not_fit_is_a_clear_error(first_run, tmp_path, other_scene_h5, tiny_h5):
    cfg = _quick(tmp_path)
    cfg.epochs = cfg.vae_epochs = cfg.decoder_epochs = 1
    cfg.init_from = str(first_run[0])
    deeper = tiny_config()
    deeper.predictor.depth = 3
    with pytest.raises(ValueError, match=r"--init-from .*predictor.depth: 2 -> 3"):
        train(tiny_h5, tmp_path / "deeper", deeper, cfg)
    with pytest.raises(ValueError, match=r"--init-from .* is a 'test' model; this data set is 'other'"):
        train(other_scene_h5, tmp_path / "other", tiny_config(), cfg)
    cfg.init_from = str(tmp_path / "absent")
    with pytest.raises(ValueError, match=r"--init-from .*absent.*does not exist"):
        train(tiny_h5, tmp_path / "absent-run", tiny_config(), cfg)


def test_normalised_latents_come_from_the_training_episodes_and_fine_tuning_keeps_them(tmp_path, tiny_h5, make_dataset):
    from safetensors.torch import load_file

    config = tiny_config()
    config.predictor.normalize_latents = True
    cfg = _quick(tmp_path)
    cfg.epochs = cfg.vae_epochs = cfg.decoder_epochs = 1
    result = train(tiny_h5, tmp_path / "run", config, cfg)
    model = load_checkpoint(result.run_dir)
    (entry,) = (tmp_path / "latents").glob("*.safetensors")
    latents = load_file(entry)["latents"]  # (E, T, N, D), every episode of the data set
    train_episodes = json.loads((result.run_dir / "training" / "run.json").read_text())["split"]["train"]
    expected = latents[train_episodes].flatten(0, 1)
    torch.testing.assert_close(model.transition.latent_center, expected.mean(0))
    torch.testing.assert_close(model.transition.latent_scale, (expected - expected.mean(0)).pow(2).mean().sqrt())

    # Fine-tuning on other data keeps the statistics the weights were trained with.
    cfg.init_from = str(result.run_dir)
    tuned = train(make_dataset(tmp_path / "more.h5", seed=5), tmp_path / "tuned", config, cfg)
    torch.testing.assert_close(load_checkpoint(tuned.run_dir).transition.latent_center, model.transition.latent_center)


def test_a_predictor_no_better_than_copying_is_reported(tmp_path, tiny_h5, caplog):
    cfg = _quick(tmp_path)
    cfg.epochs = cfg.vae_epochs = cfg.decoder_epochs = 1
    cfg.lr = 1e-12  # the predictor stays at its initialisation
    with caplog.at_level("WARNING", logger="wmvae.training.stages"):
        train(tiny_h5, tmp_path / "run", tiny_config(), cfg)
    assert "no better than copying the last latent" in caplog.text
    assert "not learning the change" not in caplog.text  # one epoch of a few steps: inside the warm-up
    record = _records(tmp_path / "run")[0]
    assert record["val_one_step_mse"] >= 0.99 * record["val_copy_mse"] > 0


def test_a_stalled_predictor_is_told_while_it_trains(tmp_path, tiny_h5, caplog, monkeypatch):
    from wmvae.training import stages as stages_mod

    monkeypatch.setattr(stages_mod, "STALL_STEPS", 1)  # the tiny data's epochs are a step or two
    cfg = _quick(tmp_path)
    cfg.epochs, cfg.vae_epochs, cfg.decoder_epochs = 2, 1, 1
    cfg.lr = 1e-12
    assert cfg.lr_schedule == "constant"
    with caplog.at_level("WARNING", logger="wmvae.training.stages"):
        train(tiny_h5, tmp_path / "run", tiny_config(), cfg)
    assert caplog.text.count("not learning the change") == 1  # told once, not every epoch


def test_collapse_is_told_from_not_having_learnt_yet():
    from wmvae.training.stages import collapsed_to_copying

    assert collapsed_to_copying([0.87, 1.0])  # the preset's Rope run: 0.0122, then 0.0140 of copying's 0.0140
    assert not collapsed_to_copying([1.0, 1.0])  # not yet learnt (the final check reports this)
    assert not collapsed_to_copying([0.87, 0.9])
    assert not collapsed_to_copying([1.0])


def test_a_predictor_stuck_at_copying_after_warm_up_is_told():
    from wmvae.training.stages import stalled_at_copying

    # Rope at 2e-3, seed 2: 0.986, 1.000, 0.999 of copying's after 107, 214, 321 steps (warm-up 100).
    assert stalled_at_copying([(107, 0.986), (214, 1.0), (321, 0.999)], warmup_steps=100)
    assert not stalled_at_copying([(107, 0.986), (214, 1.0)], warmup_steps=100)  # 114 steps: too soon to say
    # Rope at 1e-3: 0.906, 0.831 ...; Cloth (12 steps an epoch) is at 0.98-1.0 only inside its warm-up.
    assert not stalled_at_copying([(107, 0.906), (214, 0.831), (321, 0.809)], warmup_steps=100)
    cloth = [(12 * e, r) for e, r in enumerate([0.998, 0.992, 0.980, 0.966, 0.950, 0.935, 0.914, 0.907, 0.882, 0.863], 1)]
    assert not stalled_at_copying(cloth + [(12 * e, 0.85) for e in range(11, 30)], warmup_steps=100)


def test_the_vae_and_decoder_step_caps_shorten_large_data_sets_only(tmp_path, tiny_h5):
    cfg = TrainConfig(vae_epochs=40, decoder_epochs=30, vae_max_steps=4500, decoder_max_steps=3400, batch_size=32)
    assert cfg.capped_epochs("vae", 40, 3600) == 40  # Rope 200 x 20: 113 steps an epoch, the caps' own size
    assert cfg.capped_epochs("decoder", 30, 3600) == 30
    assert cfg.capped_epochs("vae", 40, 18000) == 8  # Rope 1,000 x 20: 563 steps an epoch
    assert cfg.capped_epochs("decoder", 30, 18000) == 7
    assert TrainConfig(vae_max_steps=0).capped_epochs("vae", 40, 10**6) == 40  # no cap
    with pytest.raises(ValueError, match="vae_max_steps"):
        TrainConfig(vae_max_steps=-1)

    quick = _quick(tmp_path)
    quick.epochs, quick.vae_epochs, quick.decoder_epochs = 1, 3, 3
    quick.vae_max_steps = quick.decoder_max_steps = 1  # the tiny data's epoch is more than a step
    train(tiny_h5, tmp_path / "run", tiny_config(), quick)
    stages = [r["stage"] for r in _records(tmp_path / "run")]
    assert stages.count("vae") == 1 and stages.count("decoder") == 1
