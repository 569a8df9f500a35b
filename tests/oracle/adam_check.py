"""Adam by an implementation that is not ours: optax.adam (same update as torch.optim.Adam:
bias-corrected moments, eps added to the square root of the corrected second moment), in
float32 on the CPU.

Reads JSON {"lr", "beta1", "beta2", "eps", "params": [...], "grads": [[...] per step]} on
stdin; prints the parameters after each step as JSON [[...] per step].
"""

import json
import sys

import jax

jax.config.update("jax_platforms", "cpu")
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

case = json.load(sys.stdin)
opt = optax.adam(case["lr"], b1=case["beta1"], b2=case["beta2"], eps=case["eps"])
params = jnp.asarray(case["params"], dtype=jnp.float32)
state = opt.init(params)
out = []
for g in case["grads"]:
    updates, state = opt.update(jnp.asarray(g, dtype=jnp.float32), state, params)
    params = optax.apply_updates(params, updates)
    out.append([float(x) for x in params])
json.dump(out, sys.stdout)
