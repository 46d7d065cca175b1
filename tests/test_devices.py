"""Seeds sharded over devices (``--devices``): the same per-seed results as one device, up to
float tolerance, with the state really spread over the mesh; bad device counts are refused.
Runs in a fresh interpreter with ``--xla_force_host_platform_device_count=2`` (XLA's flag
must be set before JAX starts)."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

SCRIPT = r"""
import json, sys
import jax, numpy as np
sys.path.insert(0, "tests")
from hlps_jax import train
from test_train import point_config

out = {}
for devices in ("1", "2"):
    fn = train.make_train(point_config(devices=devices, steps=2000))
    state, rows = fn(log=lambda *_: None)
    if devices == "2":  # stop mid-interval, resume on the mesh: bit-identical to no stop
        run = sys.argv[1] + "/run"
        fn(run_dir=run, steps=1000, log=lambda *_: None)
        resumed, _ = fn(run_dir=run, log=lambda *_: None)
        pairs = zip(jax.tree.leaves(resumed), jax.tree.leaves(state))
        out["resume_identical"] = all(bool(np.array_equal(a, b)) for a, b in pairs)
        out["resumed_devices"] = sorted(d.id for d in resumed.seeds.rng.sharding.device_set)
    out[devices] = {
        "devices": sorted(d.id for d in state.seeds.rng.sharding.device_set),
        "step_devices": sorted(d.id for d in state.step.sharding.device_set),
        "rows": [{k: float(v) for k, v in r.items() if isinstance(v, (int, float))} for r in rows],
    }
try:
    train.make_train(point_config(devices="3", seeds=3))
except ValueError as err:
    out["too_many"] = str(err)
print("RESULT" + json.dumps(out))
"""


def _run(code: str, *args: str) -> subprocess.CompletedProcess:
    """``python -c code args…`` (or ``python args…`` without code) on two CPU devices."""
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
    }
    return subprocess.run(
        [sys.executable, *args] if not code else [sys.executable, "-c", code, *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_seeds_sharded_over_two_devices_match_one_device_and_resume(tmp_path):
    proc = _run(SCRIPT, str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))
    out = json.loads(line[len("RESULT") :])
    assert out["1"]["devices"] == [0] and out["2"]["devices"] == [0, 1]
    assert out["2"]["step_devices"] == [0, 1]  # the step counter is replicated
    one, two = out["1"]["rows"], out["2"]["rows"]
    assert [(r["env_steps"], r["seed"]) for r in one] == [(r["env_steps"], r["seed"]) for r in two]
    for a, b in zip(one, two, strict=True):
        for key in ("critic_loss", "actor_loss", "train_return", "updates"):
            assert abs(a[key] - b[key]) <= 1e-3 * (1.0 + abs(a[key])), (key, a[key], b[key])
    assert "only 2 local cpu device(s); allowed: 'all' or 1..2" in out["too_many"]
    assert out["resume_identical"] and out["resumed_devices"] == [0, 1]


def test_cli_refuses_seeds_that_do_not_split_over_the_devices(tmp_path):
    proc = _run(
        "",
        "-m",
        "hlps_jax.train",
        "--task",
        "point",
        "--seeds",
        "3",
        "--devices",
        "2",
        "--runs-dir",
        str(tmp_path),
    )
    assert proc.returncode == 2
    assert "seeds 3 do not split over 2 devices; allowed: seeds a multiple of devices" in (
        proc.stderr
    )
    assert not any(tmp_path.iterdir())  # nothing written
