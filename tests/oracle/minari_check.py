"""Reads a dataset the project wrote with the real `minari` package and prints what it saw;
then writes, beside it, the same episodes as a D4RL-style file and two broken variants.

Usage: minari_check.py DATASET_DIR OUT_DIR  -> prints JSON
"""

import json
import os
import sys

import h5py
import numpy as np
from minari import MinariDataset

src, out = sys.argv[1], sys.argv[2]
ds = MinariDataset(os.path.join(src, "data"))
eps = list(ds.iterate_episodes())
report = {
    "total_episodes": ds.total_episodes,
    "total_steps": int(ds.total_steps),
    "obs_shape": list(ds.observation_space.shape),
    "act_shape": list(ds.action_space.shape),
    "returns": [float(np.sum(e.rewards)) for e in eps],
    "first_obs": [float(v) for v in eps[0].observations[0]],
    "last_action": [float(v) for v in eps[-1].actions[-1]],
    "terminations": [int(np.sum(e.terminations)) for e in eps],
    "truncations": [int(np.sum(e.truncations)) for e in eps],
    "lengths": [int(len(e.rewards)) for e in eps],
}
os.makedirs(out, exist_ok=True)
obs = np.concatenate([e.observations[:-1] for e in eps])
nxt = np.concatenate([e.observations[1:] for e in eps])
with h5py.File(os.path.join(out, "d4rl.hdf5"), "w") as f:
    f["observations"] = obs
    f["next_observations"] = nxt
    f["actions"] = np.concatenate([e.actions for e in eps])
    f["rewards"] = np.concatenate([e.rewards for e in eps])
    f["terminals"] = np.concatenate([e.terminations for e in eps])
    f["timeouts"] = np.concatenate([e.truncations for e in eps])
with h5py.File(os.path.join(out, "nan.hdf5"), "w") as f:
    bad = obs.copy()
    bad[3, 1] = np.nan
    f["observations"] = bad
    f["actions"] = np.concatenate([e.actions for e in eps])
    f["rewards"] = np.concatenate([e.rewards for e in eps])
    f["terminals"] = np.concatenate([e.terminations for e in eps])
    f["timeouts"] = np.concatenate([e.truncations for e in eps])
# A timeouts field that is there but not flags: an error, not "no timeouts".
with h5py.File(os.path.join(out, "badtimeouts.hdf5"), "w") as f:
    f["observations"] = obs
    f["actions"] = np.concatenate([e.actions for e in eps])
    f["rewards"] = np.concatenate([e.rewards for e in eps])
    f["terminals"] = np.concatenate([e.terminations for e in eps])
    f["timeouts"] = np.array([b"yes"] * len(obs))
raw = open(os.path.join(src, "data", "main_data.hdf5"), "rb").read()
open(os.path.join(out, "truncated.hdf5"), "wb").write(raw[: len(raw) // 3])
print(json.dumps(report))
