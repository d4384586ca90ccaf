"""The privileged state on the wire: one packed tensor (what senders use) against one tensor per
entry (the map form), for a real LIBERO scene's privileged state (~70 entries).

Times observation_to_proto -> SerializeToString -> FromString -> observation_from_proto per
observation, both forms alternating so machine noise hits both alike, and the message size.
Prints figures only; asserts nothing.

    python benchmarks/bench_privileged_codec.py --n 2000
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time

import numpy as np

from agentic_exec.observation import observation_from_proto, observation_to_proto
from agentic_exec.tensor import encode_tensor
from agentic_exec.v1 import observation_pb2


def map_form(obs) -> observation_pb2.Observation:
    """The map form: one Tensor per entry (how every observation travelled before packing)."""
    message = observation_to_proto(obs)
    message.ClearField("privileged_packed")
    message.ClearField("privileged_layout")
    for k, v in obs.privileged.items():
        message.privileged[k].CopyFrom(encode_tensor(np.asarray(v, np.float32)))
    return message


def time_form(obs, encode, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        wire = observation_pb2.Observation.FromString(encode(obs).SerializeToString())
        observation_from_proto(wire)
    return (time.perf_counter() - t0) / n * 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="libero_spatial")
    parser.add_argument("--task", type=int, default=0)
    parser.add_argument("--n", type=int, default=2000, help="observations per form and round")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from sim_worker.env import LiberoEnv, LiberoEnvConfig

    env = LiberoEnv(LiberoEnvConfig(args.suite, args.task, privileged=True))
    obs, _ = env.reset(seed=0, options={"init_state": 0, "episode_id": "bench"})
    env.close()
    forms = {"map (one tensor per entry)": map_form, "packed (one tensor)": observation_to_proto}
    times: dict[str, list[float]] = {name: [] for name in forms}
    for _ in range(args.rounds):
        for name, encode in forms.items():
            times[name].append(time_form(obs, encode, args.n))
    print(f"\nprivileged state of {args.suite} task {args.task}: {len(obs.privileged)} entries")
    print(f"{'form':<30}{'bytes':>8}{'us/obs (median)':>18}")
    for name, encode in forms.items():
        print(f"{name:<30}{encode(obs).ByteSize():>8}{statistics.median(times[name]):>18.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
