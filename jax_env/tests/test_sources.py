"""Every Python file the project ships or runs on the GPU box parses, and the bench entry points start.

A merge once left conflict markers in jax_env/bench.py; nothing imported it in the tests, so CI passed and
the breakage surfaced only on the GPU box, costing a device call."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def tracked_python_files():
    out = subprocess.run(["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True, check=True)
    return [ROOT / p for p in out.stdout.split()]


def test_every_tracked_python_file_compiles_and_has_no_conflict_markers():
    files = tracked_python_files()
    assert any(p.name == "bench.py" for p in files)
    bad = []
    for p in files:
        text = p.read_text()
        try:
            compile(text, str(p), "exec")
        except SyntaxError as e:
            bad.append(f"{p.relative_to(ROOT)}:{e.lineno}: {e.msg}")
        for n, line in enumerate(text.splitlines(), 1):
            if line.startswith(("<<<<<<< ", ">>>>>>> ")) or line == "=======":
                bad.append(f"{p.relative_to(ROOT)}:{n}: conflict marker")
    assert not bad, "\n".join(bad)


def test_the_env_bench_imports_and_parses_its_arguments():
    # bench/torch_sac.py needs PyTorch, which only the GPU box has: the compile check above covers it.
    r = subprocess.run([sys.executable, "-m", "jax_env.bench", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "--backends" in r.stdout and "--cpu-threads" in r.stdout


def test_importing_jax_env_without_mujoco_warp_prints_nothing():
    # (the GPU box has no MuJoCo Warp: MJX's own "Failed to import warp" line came from every env worker)
    hide = "import sys; sys.modules['warp'] = None; "
    raw = subprocess.run([sys.executable, "-c", hide + "from mujoco import mjx"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert raw.returncode == 0, raw.stderr[-2000:]
    if "Failed to import" not in raw.stdout:
        import pytest

        pytest.skip("this MJX prints nothing when Warp is missing")
    ours = subprocess.run(
        [sys.executable, "-c", hide + "import jax_env.walker, jax_env.cpu_pool; from jax_env import make_task"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert ours.returncode == 0, ours.stderr[-2000:]
    assert ours.stdout == "", ours.stdout
