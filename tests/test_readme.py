"""The README's API tour runs, agrees with itself, and is what experiments/demo_core.py runs."""

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    return re.search(r"```python\n(.*?)```", text, re.S).group(1)


def test_demo_script_is_the_readme_example():
    demo = (ROOT / "experiments" / "demo_core.py").read_text()
    assert demo.endswith(readme_example())


def test_readme_example_runs_and_is_consistent():
    namespace: dict = {}
    exec(compile(readme_example(), "README.md", "exec"), namespace)  # noqa: S102
    assert namespace["z"].shape == (8, 3, 2) and namespace["z_var"].shape == (8, 3)
    assert np.isfinite(float(namespace["value"]))
    grads = namespace["grads"]
    assert all(
        np.isfinite(float(g)) for g in (grads.log_amplitude, grads.log_lengthscale, grads.log_noise)
    )
    # The online loop reproduces the scanned filter.
    np.testing.assert_allclose(namespace["state"].z_mean, namespace["z_online"][2], atol=1e-5)


def test_readme_training_example_runs_and_learns():
    text = (ROOT / "README.md").read_text()
    block = next(b for b in re.findall(r"```python\n(.*?)```", text, re.S) if "make_train" in b)
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102
    rows = namespace["rows"]
    assert [(r["env_steps"], r["seed"]) for r in rows] == [
        (2000, 0),
        (2000, 1),
        (4000, 0),
        (4000, 1),
    ]
    assert all(r["success_random_goal"] >= 0.8 for r in rows[2:]), rows
    assert namespace["buffer"].capacity == 1000 and namespace["learner"].steps == 0
