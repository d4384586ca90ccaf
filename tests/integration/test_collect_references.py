"""`agentic-exec collect-references` through a real action server and real LIBERO episodes."""

import subprocess
import sys

import numpy as np
import pytest

from agentic_exec.method.references import ReferenceLibrary
from sim_worker.collect import CollectConfig, collect_references, read_unfilled, unfilled_record
from sim_worker.rollout import RolloutConfig

pytestmark = pytest.mark.slow


def test_successful_expert_episodes_become_a_loadable_library(tmp_path):
    rollout = RolloutConfig(
        tasks=[0], workers=0, backend="scripted", backend_options={"noise": 0.0}, run_dir=tmp_path / "run"
    )
    stale = unfilled_record(tmp_path / "refs", "scripted", "libero_spatial", 0)  # from an earlier, failed collection
    stale.parent.mkdir()
    stale.write_text('{"successes": 0, "attempted": 8, "needed": 2}')
    (row,) = collect_references(CollectConfig(rollout=rollout, successes=2, out_dir=tmp_path / "refs"), progress=False)
    assert row["successes"] >= 2 and row["library"]
    assert not stale.exists()  # the library is there now
    lib = ReferenceLibrary.find(tmp_path / "refs", "scripted", "libero_spatial", 0)
    assert len(lib.lengths) == 2 and lib.c > 0 and lib.alpha > 0
    assert lib.meta["policy_settings"]["noise"] in ("0.0", "0")
    assert np.isclose(np.exp(-lib.alpha * lib.median_distance), 0.8)


def test_the_library_is_the_same_with_one_worker_or_two(tmp_path):
    """The workers finish episodes in no fixed order; the library takes the first successes in
    the order the run planned them, so its every array is the same whatever the worker count."""
    libraries = []
    for workers in (0, 2):
        # noise 0: all four succeed in the first round, two per worker, finished interleaved
        rollout = RolloutConfig(
            tasks=[0],
            workers=workers,
            backend="scripted",
            backend_options={"noise": 0.0},
            run_dir=tmp_path / f"run{workers}",
        )
        out = tmp_path / f"refs{workers}"
        (row,) = collect_references(CollectConfig(rollout=rollout, successes=4, out_dir=out), progress=False)
        assert row["library"], row
        libraries.append(np.load(row["library"]))
    one, two = libraries
    arrays = [k for k in one.files if k != "metadata"]
    assert arrays and all(np.array_equal(one[k], two[k]) for k in arrays)


def test_a_policy_that_never_succeeds_writes_no_library(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "agentic_exec.cli", "collect-references", "--backend", "constant", "--tasks", "1",
         "--successes", "2", "--max-episodes", "2", "--max-steps", "5", "--workers", "0", "--no-progress",
         "--run-dir", str(tmp_path / "run"), "--out", str(tmp_path / "refs")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 1, result.stderr
    assert "too few successes" in result.stdout and "Traceback" not in result.stderr
    assert not list((tmp_path / "refs").glob("*.npz"))
    record = read_unfilled(tmp_path / "refs", "constant", "libero_spatial", 1)  # so that `train` does not retry it
    assert record is not None and (record["successes"], record["attempted"], record["needed"]) == (0, 2, 2)
    assert record["path"].endswith("constant__libero_spatial__task01.unfilled.json")


def test_bad_settings_are_refused(tmp_path):
    with pytest.raises(ValueError, match="successes must be >= 2"):
        CollectConfig(rollout=RolloutConfig(run_dir=tmp_path), successes=1)
