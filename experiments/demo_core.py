"""The README's API tour of the pure core (GP layer, Kalman filter, objective).

Run: ``python -m experiments.demo_core``. ``tests/test_readme.py`` checks this file is the
README's example, so the two cannot drift apart.
"""

import jax
import jax.numpy as jnp

from hlps_jax import gp, kalman, objective

key_s, key_f = jax.random.split(jax.random.PRNGKey(0))
states = jax.random.normal(key_s, (8, 3, 29))  # B = 8 windows of T = 3 states (29-d ant obs)
f = jax.random.normal(key_f, (8, 3, 2))  # encoder outputs f(s), 2-d

# Latent GP layer: z = posterior mean of Eq. (batch), through one Cholesky per window.
params = gp.GPParams.create(amplitude=1.0, lengthscale=5.0, noise=0.05)
amplitude, lengthscale, noise = params.positive()
z, z_var = gp.batch_posterior(states, f, amplitude, lengthscale, noise)  # [8, 3, 2], [8, 3]


# HLPS objective (Eq. objective) on triplets (s_t, s_t+1, s_t+k) = window slots 0, 1, 2,
# differentiated w.r.t. the GP hyper-parameters.
def loss(params):
    z, _ = gp.batch_posterior(states, f, *params.positive())
    return objective.hlps_loss(f[:, 0], f[:, 1], f[:, 2], z[:, 0], z[:, 1], z[:, 2])


value, grads = jax.value_and_grad(loss)(params)

# Online inference along a trajectory: Δ_t = D(s_t, s_t−1), constant memory per state.
trajectory = jnp.cumsum(0.3 * jax.random.normal(key_s, (50, 29)), axis=0)
deltas = jnp.linalg.norm(jnp.diff(trajectory, axis=0, prepend=trajectory[:1]), axis=-1)
f_traj = jnp.tanh(trajectory[:, :2])
z_online, _ = kalman.filter(deltas, f_traj, amplitude, lengthscale, noise)  # [50, 2]

# The same, one step at a time, as a rollout carries it (delta = 0 at episode start).
state = kalman.init(2, amplitude, lengthscale)
for t in range(3):
    state = kalman.update(state, deltas[t] * (t > 0), f_traj[t], amplitude, lengthscale, noise)
print(f"loss {float(value):.4f}  z_online[2] {z_online[2]}  online {state.z_mean}")
