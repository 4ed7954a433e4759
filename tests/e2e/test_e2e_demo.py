"""The demo's server lifecycle, and (opt-in, ~2 min) the whole demo job on --quick sizes."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from sim_runner.demo import serving
from wmvae.cli import main

pytestmark = pytest.mark.e2e


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie (exited, not yet reaped) counts as gone.
    try:
        return Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def test_server_is_stopped_when_the_job_fails(live_server, tmp_path: Path):
    with pytest.raises(RuntimeError, match="benchmark blew up"):
        with serving([Path(live_server["checkpoint"])], timeout_s=120, log_path=tmp_path / "server.log", extra_args=["--threads", "1"]) as urls:
            pid = urls.pid
            assert _alive(pid)
            raise RuntimeError("benchmark blew up")
    assert not _alive(pid)


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("WMVAE_E2E_DEMO"), reason="set WMVAE_E2E_DEMO=1 to run the whole demo job (~2 min)")
def test_demo_quick_end_to_end_and_rerun_reuses(tmp_path: Path, capfd):
    args = ["demo", "--quick", "--out", str(tmp_path / "demo")]
    assert main(args) == 0
    out = capfd.readouterr().out
    assert "RANDOM-INIT" in out and "cd_vs_w.png" in out
    assert "open-loop skill" in out  # the evaluation's summary
    assert "no action" in out and "doing nothing" in out  # the baselines' rows and the verdict
    assert main(args) == 0
    out = capfd.readouterr().out
    assert "collect_granular 0, collect_heldout_granular 0, train_granular 0" in out and "0 episodes run, 4 reused" in out
