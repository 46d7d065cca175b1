"""Seeds and envs sharded over devices (``--devices``) and over processes (``--distributed``):
the same per-seed results as one device up to float tolerance, the state really spread over
the ``("seeds", "envs")`` mesh (2 seeds x 4 envs on 4 devices: 2 x 2, so both axes are
split), resume bit-identical on one host and working across processes, grouped evaluation
(``eval_group``) on the mesh as one at a time; bad device counts are refused. Everything runs
in fresh interpreters: on one host with
``--xla_force_host_platform_device_count=4`` (XLA's flag must be set before JAX starts), and
as two local processes with two CPU devices each, joined by ``jax.distributed`` (gloo)."""

import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
STEPS = 2000  # two evaluation intervals of 1000 env steps (point preset: 2 seeds x 4 envs)

SCRIPT = r"""
import json, sys
import jax, numpy as np
sys.path.insert(0, "tests")
from hlps_jax import train
from test_train import point_config

out = {}
for devices in ("1", "4"):
    fn = train.make_train(point_config(devices=devices, steps=2000, eval_every=1000))
    state, rows = fn(log=lambda *_: None)
    if devices == "4":  # stop mid-interval, resume on the mesh: bit-identical to no stop
        run = sys.argv[1] + "/run"
        fn(run_dir=run, steps=600, log=lambda *_: None)
        resumed, _ = fn(run_dir=run, log=lambda *_: None)
        pairs = zip(jax.tree.leaves(resumed), jax.tree.leaves(state))
        out["resume_identical"] = all(bool(np.array_equal(a, b)) for a, b in pairs)
        out["resumed_devices"] = sorted(d.id for d in resumed.seeds.rng.sharding.device_set)
        _, grouped = fn(log=lambda *_: None, eval_group=2)  # the snapshots' program on the mesh
        out["grouped_rows"] = [{k: float(v) for k, v in r.items() if isinstance(v, (int, float))}
                               for r in grouped]
    out[devices] = {
        "devices": sorted(d.id for d in state.seeds.rng.sharding.device_set),
        "step_devices": sorted(d.id for d in state.step.sharding.device_set),
        # one env-state leaf [S, N, ...] and one parameter leaf: their shard shapes
        "env_shard": list(jax.tree.leaves(state.seeds.env_state)[0].sharding.shard_shape(
            jax.tree.leaves(state.seeds.env_state)[0].shape)),
        "param_shard": list(jax.tree.leaves(state.seeds.agent)[0].sharding.shard_shape(
            jax.tree.leaves(state.seeds.agent)[0].shape)),
        "param_shape": list(jax.tree.leaves(state.seeds.agent)[0].shape),
        "rows": [{k: float(v) for k, v in r.items() if isinstance(v, (int, float))} for r in rows],
    }
try:
    train.make_train(point_config(devices="5", seeds=5))
except ValueError as err:
    out["too_many"] = str(err)
print("RESULT" + json.dumps(out))
"""

COMPARED = ("critic_loss", "actor_loss", "train_return", "updates")


def _env(XLA_FLAGS="", **extra):  # noqa: N803 (the variable's name)
    """This process's environment on the CPU, with ``XLA_FLAGS`` added to its own (the
    suite's compile level, conftest.py)."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} {XLA_FLAGS}".strip()
    return {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": flags, **extra}


def _close(one, two, rtol):
    assert [(r["env_steps"], r["seed"]) for r in one] == [(r["env_steps"], r["seed"]) for r in two]
    for a, b in zip(one, two, strict=True):
        for key in COMPARED:
            assert abs(a[key] - b[key]) <= rtol * (1.0 + abs(a[key])), (key, a[key], b[key])


@pytest.fixture(scope="module")
def one_host(tmp_path_factory):
    """The point trainer on one device and on two forced CPU devices (one interpreter)."""
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tmp_path_factory.mktemp("devices"))],
        cwd=ROOT,
        env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT"))
    return json.loads(line[len("RESULT") :])


def test_seeds_and_envs_sharded_over_four_devices_match_one_device_and_resume(one_host):
    out = one_host
    assert out["1"]["devices"] == [0] and out["4"]["devices"] == [0, 1, 2, 3]
    assert out["4"]["step_devices"] == [0, 1, 2, 3]  # the step counter is replicated
    env_shard = out["4"]["env_shard"]
    assert env_shard[:2] == [1, 2], env_shard  # [S 2, N 4, ...] split 2 x 2: one seed, 2 envs
    param = out["4"]["param_shape"]
    assert out["4"]["param_shard"] == [1] + param[1:]  # split over seeds, whole per device
    _close(out["1"]["rows"], out["4"]["rows"], rtol=1e-3)
    assert "only 4 cpu device(s); allowed: 'all' or 1..4" in out["too_many"]
    assert out["resume_identical"] and out["resumed_devices"] == [0, 1, 2, 3]


def test_eval_group_on_the_mesh_gives_the_rows_of_one_at_a_time(one_host):
    """eval_group 2 on the 2 x 2 mesh: the agents' copies keep their shardings and the
    batched evaluation gives each interval's rows as G = 1 on the mesh did, bit for bit."""
    timing = ("wall_s", "env_steps_per_s")
    alone, grouped = (
        [{k: v for k, v in r.items() if k not in timing} for r in rows]
        for rows in (one_host["4"]["rows"], one_host["grouped_rows"])
    )
    order = [(r["env_steps"], r["seed"]) for r in grouped]
    assert order == [(1000, 0), (1000, 1), (2000, 0), (2000, 1)]
    assert "success_eval_goal" in grouped[0] and len(grouped[0]) > 10
    np.testing.assert_equal(grouped, alone)  # NaNs (no update yet) count as equal


def _two_processes(run_dir: Path, steps: int) -> list[str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = [
        sys.executable, "-m", "hlps_jax.train", "--task", "point", "--seeds", "2",
        "--steps", str(steps), "--eval-every", "1000", "--devices", "all", "--distributed", "true",
        "--run", run_dir.name, "--runs-dir", str(run_dir.parent), "--quiet",
    ]  # fmt: skip
    procs = [
        subprocess.Popen(
            args,
            cwd=ROOT,
            env=_env(
                XLA_FLAGS="--xla_force_host_platform_device_count=2",
                JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                JAX_NUM_PROCESSES="2",
                JAX_PROCESS_ID=str(i),
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    logs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(x[-2000:] for x in logs)
    return logs


def test_two_processes_with_jax_distributed_match_one_device_and_resume(one_host, tmp_path):
    run = tmp_path / "mp"
    first = _two_processes(run, STEPS // 2)
    assert "done:" in first[0] and "done:" not in first[1]  # process 0 alone reports
    resumed = _two_processes(run, STEPS)
    assert f"resumed {run} from env step 1000" in resumed[0]
    with open(run / "metrics.csv") as f:
        rows = [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]
    _close(one_host["1"]["rows"], rows, rtol=1e-3)  # one device, float tolerance
    _close(one_host["4"]["rows"], rows, rtol=1e-6)  # the same 2 x 2 mesh in one process
    assert sorted(p.name for p in (run / "checkpoints").iterdir() if p.name.isdigit()) == [
        "250",
        "500",
    ]


def test_cli_refuses_bad_device_setups_before_writing(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "hlps_jax.train", "--task", "point", "--seeds", "3",
         "--num-envs", "3", "--devices", "2", "--runs-dir", str(tmp_path)],
        cwd=ROOT, env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"),
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "3 seeds x 3 envs do not split over 2 devices" in proc.stderr
    assert "allowed: num_envs a multiple of 2, or devices dividing seeds" in proc.stderr
    assert not any(tmp_path.iterdir())  # nothing written
    env = {k: v for k, v in _env().items() if not k.startswith("JAX_COORDINATOR")}
    proc = subprocess.run(
        [sys.executable, "-m", "hlps_jax.train", "--task", "point", "--distributed", "true",
         "--runs-dir", str(tmp_path)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 2 and "allowed: JAX_COORDINATOR_ADDRESS" in proc.stderr
    assert not any(tmp_path.iterdir())
