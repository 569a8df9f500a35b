"""Serves one gymnasium env to the Rust actor over this process's stdin and stdout.

The actor starts this script itself (`--env gym:ID`) and talks in length-prefixed binary
frames, little-endian: a request is op (1 byte), length (u32), payload; a reply is status
(b"o" or b"e"), length (u32), payload. Observations and actions travel as raw float64, so
nothing is rounded on the way. Anything the env prints goes to stderr: stdout carries only
frames.

Requests: b"r" reset (u8 has_seed, i64 seed) -> obs; b"s" step (float64 action) -> reward,
u8 terminated, u8 truncated, obs; b"p" set the MuJoCo state (u32 nq, qpos, u32 nv, qvel) ->
obs; b"q" quit. Where the env has a MuJoCo state, every obs is followed by that state in the
same layout, so the actor always holds the state without asking. The first frame, unasked,
is a JSON hello with the spaces and the time limit, or an error.
"""

import json
import os
import struct
import sys
import traceback

# Keep the protocol's pipe to ourselves before anything can print to it.
_out = os.fdopen(os.dup(1), "wb")
os.dup2(2, 1)
sys.stdout = sys.stderr
_in = os.fdopen(os.dup(0), "rb")


def send(status, payload):
    _out.write(status + struct.pack("<I", len(payload)) + payload)
    _out.flush()


def read_exact(n):
    buf = b""
    while len(buf) < n:
        chunk = _in.read(n - len(buf))
        if not chunk:
            sys.exit(0)  # the actor went away
        buf += chunk
    return buf


def main():
    import numpy as np

    args = json.loads(sys.argv[1])

    def finite(a):
        a = np.asarray(a, dtype=np.float64).ravel()
        return a.tolist() if np.isfinite(a).all() else None

    try:
        import gymnasium

        for module in args.get("modules", []):
            __import__(module)
        env = gymnasium.make(args["id"], **args.get("kwargs", {}))
        limit = env.spec.max_episode_steps if env.spec is not None else None
        # The time limit is kept on the Rust side, where set_state and checkpoints can see it.
        w = env
        while hasattr(w, "env"):
            if isinstance(w, gymnasium.wrappers.TimeLimit):
                w._max_episode_steps = sys.maxsize
            w = w.env
        obs_space, act_space = env.observation_space, env.action_space
        if not isinstance(act_space, gymnasium.spaces.Box):
            raise TypeError(f"the action space is {act_space}; only Box actions can be bridged")
        if not isinstance(obs_space, gymnasium.spaces.Box):
            raise TypeError(f"the observation space is {obs_space}; only Box observations can be bridged")
        base = env.unwrapped
        has_state = hasattr(base, "set_state") and hasattr(base, "data") and hasattr(base.data, "qpos")
        hello = {
            "obs_dim": int(np.prod(obs_space.shape)),
            # Bounds only where every one is finite (JSON has no infinity).
            "obs_low": finite(obs_space.low),
            "obs_high": finite(obs_space.high),
            "act_low": np.asarray(act_space.low, dtype=np.float64).ravel().tolist(),
            "act_high": np.asarray(act_space.high, dtype=np.float64).ravel().tolist(),
            "max_episode_steps": limit,
            "has_state": has_state,
        }
    except Exception:
        send(b"e", traceback.format_exc().encode())
        return
    send(b"o", json.dumps(hello, allow_nan=False).encode())

    act_shape = act_space.shape

    def obs_bytes(obs):
        return np.asarray(obs, dtype=np.float64).ravel().tobytes()

    def state_bytes():
        if not has_state:
            return b""
        q, v = np.asarray(base.data.qpos, np.float64), np.asarray(base.data.qvel, np.float64)
        return struct.pack("<I", q.size) + q.tobytes() + struct.pack("<I", v.size) + v.tobytes()

    was_reset = False
    while True:
        # One read for the header: each Python call here costs about as much as the pipe.
        head = read_exact(5)
        op, (n,) = head[:1], struct.unpack_from("<I", head, 1)
        payload = read_exact(n) if n else b""
        try:
            if op == b"s":
                action = np.frombuffer(payload, dtype="<f8").reshape(act_shape)
                obs, reward, terminated, truncated, _ = env.step(action)
                head = struct.pack("<dBB", float(reward), bool(terminated), bool(truncated))
                send(b"o", head + obs_bytes(obs) + state_bytes())
            elif op == b"r":
                has_seed, seed = struct.unpack("<Bq", payload)
                obs, _ = env.reset(seed=seed if has_seed else None)
                was_reset = True
                send(b"o", obs_bytes(obs) + state_bytes())
            elif op == b"p":
                if not has_state:
                    raise TypeError("this env has no MuJoCo state")
                if not was_reset:
                    # gymnasium's order check refuses a step before the first reset.
                    env.reset()
                    was_reset = True
                (nq,) = struct.unpack_from("<I", payload, 0)
                qpos = np.frombuffer(payload, "<f8", nq, 4)
                (nv,) = struct.unpack_from("<I", payload, 4 + 8 * nq)
                qvel = np.frombuffer(payload, "<f8", nv, 8 + 8 * nq)
                base.set_state(qpos, qvel)
                send(b"o", obs_bytes(base._get_obs()) + state_bytes())
            elif op == b"q":
                send(b"o", b"")
                return
            else:
                raise ValueError(f"unknown request {op!r}")
        except Exception:
            send(b"e", traceback.format_exc().encode())


if __name__ == "__main__":
    main()
