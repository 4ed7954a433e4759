import json

import pytest

from wmvae.training.report import MetricsLog

pytestmark = pytest.mark.unit


def test_metrics_log_keeps_the_last_record_per_epoch_and_truncates_a_stage(tmp_path):
    log = MetricsLog(tmp_path)
    for stage, epoch, loss in [("transition", 1, 3.0), ("transition", 2, 2.0), ("vae", 1, 1.0), ("transition", 2, 1.5)]:
        log.append({"stage": stage, "epoch": epoch, "train_loss": loss})
    with log.path.open("a") as handle:
        handle.write('{"stage": "transition", "epo')  # a line cut short by a crash
    records = log.records()
    assert [(r["stage"], r["epoch"], r["train_loss"]) for r in records] == [("transition", 1, 3.0), ("transition", 2, 1.5), ("vae", 1, 1.0)]
    log.truncate("transition", 1)
    assert [(r["stage"], r["epoch"]) for r in log.records()] == [("transition", 1), ("vae", 1)]
    assert all(json.loads(line) for line in log.path.read_text().splitlines())
    log.truncate("vae", 0)
    assert [(r["stage"], r["epoch"]) for r in log.records()] == [("transition", 1)]
