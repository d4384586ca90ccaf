"""Fill robosuite's numba cache once, at install time.

robosuite JIT-compiles its controller maths with numba and caches the machine code next to
its sources (CACHE_NUMBA). In a fresh environment the first env pays ~20 s for that, and every
rollout worker started before the cache exists pays it again; `make setup` runs this module
so no worker does.

    python -m sim_worker.warmup
"""

from __future__ import annotations

import time

import numpy as np


def main() -> None:
    from sim_worker.env import LiberoEnv, LiberoEnvConfig

    t0 = time.perf_counter()
    env = LiberoEnv(LiberoEnvConfig("libero_spatial", 0))
    env.reset()
    for _ in range(5):
        env.step(np.zeros(7))
    env.close()
    print(f"LIBERO warm-up: {time.perf_counter() - t0:.1f} s (numba cache filled)")


if __name__ == "__main__":
    main()
