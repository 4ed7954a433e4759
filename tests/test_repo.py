"""Repository invariants: the README's test command is what CI runs; the core imports no transport."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```bash\n(python3 -m venv .venv.*?)\n```", text)


def test_readme_has_exactly_two_setup_commands_and_ci_runs_the_test_one():
    commands = _readme_commands()
    assert len(commands) == 2, commands
    ci = (ROOT / ".ci" / "run").read_text()
    assert commands[1] in ci


def test_core_package_imports_neither_fastapi_nor_grpc():
    code = (
        "import sys, pkgutil, importlib, wmvae\n"
        "for m in pkgutil.walk_packages(wmvae.__path__, 'wmvae.'):\n"
        "    if m.name != 'wmvae.cli': importlib.import_module(m.name)\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('fastapi', 'grpc', 'uvicorn', 'starlette')]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_core_package_imports_no_other_project_package():
    """wmvae/ is the bottom layer: no import of sim_runner, server or client, lazy ones included."""
    import ast

    bad = []
    for path in sorted((ROOT / "wmvae").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            bad += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names if n.split(".")[0] in ("sim_runner", "server", "client")]
    assert not bad, bad


def test_image_check_script_passes_only_build_args_the_dockerfile_declares():
    """scripts/check_image.sh builds the image with pip's settings as build args (a documented
    command, not a CI step): each must be an ARG of the Dockerfile, and the script must parse."""
    script = ROOT / "scripts" / "check_image.sh"
    assert subprocess.run(["bash", "-n", str(script)]).returncode == 0
    dockerfile = (ROOT / "Dockerfile").read_text()
    declared = set(re.findall(r"^ARG (\w+)", dockerfile, re.M))
    text = script.read_text()
    passed = {"BASE_IMAGE", "TORCH_INDEX"} | {f"PIP_{n.upper().replace('-', '_')}" for n in re.search(r"for name in ([a-z -]+); do", text).group(1).split()}
    assert passed <= declared, f"passed but not declared in the Dockerfile: {sorted(passed - declared)}"


def test_client_and_the_sim_runners_episode_loop_import_no_torch():
    """The client and the sim runner's MPC loop (wmvae.planning.mpc) run where torch is absent."""
    code = (
        "import sys, client, sim_runner.episode, sim_runner.baselines, wmvae.planning.mpc\n"
        "assert 'torch' not in sys.modules, sorted(m for m in sys.modules if m.startswith('torch'))\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
