"""A second process finds the MJX programs the first one compiled in the persistent cache (QPA_JAX_CACHE)."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# counts JAX's own cache events while a walker batch resets and steps twice
SCRIPT = """
import json, numpy as np, jax
counts = {}
jax.monitoring.register_event_listener(lambda name, **kw: counts.__setitem__(name, counts.get(name, 0) + 1))
from jax_env.batch import BatchEnv
env = BatchEnv("walker_walk", [0, 1], backend="mjx")
env.reset()
a = np.zeros((2, env.act_dim), np.float32)
env.step(a); env.step(a)
print(json.dumps({k.rsplit("/", 1)[-1]: v for k, v in counts.items() if "compilation_cache" in k}))
"""


def run(cache: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(QPA_JAX_CACHE=cache, PYTHONPATH=f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}")
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_second_process_loads_the_compiled_env_from_the_cache(tmp_path):
    cache = tmp_path / "jax"
    first = run(str(cache))
    assert first.get("cache_misses", 0) > 0 and first.get("cache_hits", 0) == 0, first
    assert any(cache.iterdir()), "the first process wrote its programs"
    second = run(str(cache))
    assert second.get("cache_hits", 0) >= first["cache_misses"] and second.get("cache_misses", 0) == 0, (first, second)
