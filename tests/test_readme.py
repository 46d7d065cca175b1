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
