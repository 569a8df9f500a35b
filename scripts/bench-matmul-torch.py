"""torch's f32 matmul throughput on the matmuls of one SAC update pair (critic + policy step),
the reference for `learner bench-update`'s `update_gflops` (issue 16).

Usage: python scripts/bench-matmul-torch.py OBS_DIM ACT_DIM BATCH HIDDEN... [--threads T]
Prints JSON: GFLOP/s over the update's matmul list and for one 1024^3 matmul.
"""
import argparse
import json
import time

import torch


def update_matmuls(obs, act, batch, hidden):
    """(m, k, n, count) as bench.rs counts the FLOPs: forward, plus dW and dX per layer where a
    backward runs."""
    q = [obs + act, *hidden, 1]
    p = [obs, *hidden]
    fwd_q = [(batch, i, o) for i, o in zip(q, q[1:])]
    fwd_p = [(batch, i, o) for i, o in zip(p, p[1:])] + [(batch, hidden[-1], act)] * 2
    back = lambda layers: [(o, m, i) for m, i, o in layers] + [(m, o, i) for m, i, o in layers]
    # Critic: policy forward, 2 target Qs forward, 2 Qs forward + backward.
    critic = fwd_p + 2 * fwd_q + 2 * (fwd_q + back(fwd_q))
    # Policy: policy forward + backward, 2 Qs forward + input-gradient backward.
    actor = fwd_p + back(fwd_p) + 2 * (fwd_q + [(m, o, i) for m, i, o in fwd_q])
    return critic + actor


def time_list(shapes, repeats):
    mats = [(torch.randn(m, k), torch.randn(k, n)) for m, k, n in shapes]
    for a, b in mats:
        a @ b
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for a, b in mats:
            torch.mm(a, b)
        best = min(best, time.perf_counter() - t)
    flops = sum(2 * m * k * n for m, k, n in shapes)
    return flops / best / 1e9


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("obs", type=int)
    ap.add_argument("act", type=int)
    ap.add_argument("batch", type=int)
    ap.add_argument("hidden", type=int, nargs="+")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=50)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    with torch.no_grad():
        update = time_list(update_matmuls(a.obs, a.act, a.batch, a.hidden), a.repeats)
        peak = time_list([(1024, 1024, 1024)] * 4, max(3, a.repeats // 10))
    print(json.dumps({"torch": torch.__version__, "threads": torch.get_num_threads(),
                      "update_matmul_gflops": update, "matmul_1024_gflops": peak}))


if __name__ == "__main__":
    main()
