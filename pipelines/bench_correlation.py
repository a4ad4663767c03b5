"""Benchmark: S(q) by type-1 NUFFT (finufft) against the direct sum.

    python pipelines/bench_correlation.py [--n 4096] [--modes 128]
                                          [--out out/bench_correlation.json]

N grains at random positions in a periodic box, random Γ, S(q) on a modes×modes grid.
Prints both times, the speed-up and the largest relative difference; writes the same
numbers as JSON (atomically).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import pandas as pd

from photoforce import correlation
from photoforce.io import write_json


def _best(fn, repeat):
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return min(times), result


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=4096, help="grains")
    parser.add_argument("--modes", type=int, default=128, help="q grid is modes × modes")
    parser.add_argument("--repeat", type=int, default=5, help="NUFFT repeats (best kept)")
    parser.add_argument("--direct-repeat", type=int, default=1, help="direct-sum repeats")
    parser.add_argument("--eps", type=float, default=1e-10, help="NUFFT tolerance")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="out/bench_correlation.json")
    args = parser.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    side = np.sqrt(args.n)  # unit-diameter grains at about unit density
    grains = pd.DataFrame({"id": np.arange(args.n), "x": rng.uniform(0, side, args.n),
                           "y": rng.uniform(0, side, args.n), "r": 0.5,
                           "gamma": rng.exponential(1.0, args.n)})
    shape = (args.modes, args.modes)

    def run(method):
        return correlation.structure_factor(grains, box=(side, side), shape=shape,
                                            method=method, eps=args.eps)

    run("nufft")  # warm-up: import and first plan
    t_nufft, fast = _best(lambda: run("nufft"), args.repeat)
    t_direct, slow = _best(lambda: run("direct"), args.direct_repeat)
    ok = np.isfinite(slow.s)
    rel = float(np.max(np.abs(fast.s[ok] - slow.s[ok])) / np.max(np.abs(slow.s[ok])))
    result = {
        "n_grains": args.n, "modes": list(shape), "eps": args.eps,
        "nufft_s": t_nufft, "direct_s": t_direct, "speedup": t_direct / t_nufft,
        "max_relative_difference": rel,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "numpy": np.__version__},
    }
    print(f"S(q): N = {args.n} grains, {shape[0]}×{shape[1]} q grid")
    print(f"{'method':<10}{'time (s)':>12}")
    print(f"{'nufft':<10}{t_nufft:>12.4f}   (best of {args.repeat})")
    print(f"{'direct':<10}{t_direct:>12.4f}   (best of {args.direct_repeat})")
    print(f"speed-up {t_direct / t_nufft:.0f}×, max |ΔS|/max S = {rel:.2e}")
    write_json(args.out, result)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
