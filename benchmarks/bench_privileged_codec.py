"""The privileged state on the wire, for a real LIBERO scene's privileged state (~90 entries):
one tensor per entry (the map form), one packed tensor gathered from a name -> array dict at
every call, and the vector the worker's env builds packed (`agentic_exec.privileged`, what
workers send).

Times observation_to_proto -> SerializeToString -> FromString -> observation_from_proto and a
read of every entry per observation, the forms alternating so machine noise hits all alike, and
the message size. Prints figures only; asserts nothing.

    python benchmarks/bench_privileged_codec.py --n 2000
"""

from __future__ import annotations

import argparse
import dataclasses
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


def dict_form(obs) -> observation_pb2.Observation:
    """Packed, but gathered from a plain dict at every call (how senders packed before the env
    built the vector)."""
    return observation_to_proto(dataclasses.replace(obs, privileged=dict(obs.privileged)))


def time_form(obs, encode, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        wire = observation_pb2.Observation.FromString(encode(obs).SerializeToString())
        for _value in observation_from_proto(wire).privileged.values():
            pass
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
    forms = {
        "map (one tensor per entry)": map_form,
        "packed from a dict": dict_form,
        "packed by the env": observation_to_proto,
    }
    times: dict[str, list[float]] = {name: [] for name in forms}
    for _ in range(args.rounds):
        for name, encode in forms.items():
            times[name].append(time_form(obs, encode, args.n))
    print(f"\nprivileged state of {args.suite} task {args.task}: {len(obs.privileged)} entries")
    print(f"{'form':<30}{'bytes':>8}{'us/obs (median)':>18}{'ratio':>8}")
    base = statistics.median(times["packed by the env"])
    for name, encode in forms.items():
        median = statistics.median(times[name])
        print(f"{name:<30}{encode(obs).ByteSize():>8}{median:>18.1f}{median / base:>8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
