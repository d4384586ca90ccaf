import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from agentic_exec.method.quality import QualityConfig, motion_effectiveness
from agentic_exec.method.references import (
    FORMAT_VERSION,
    LibraryFormatError,
    LibraryMismatchError,
    ReferenceLibrary,
    Trajectory,
    as_trajectory,
    library_filename,
    loo_knn_distances,
    trajectory_windows,
)


def random_walk(length: int, seed: int) -> Trajectory:
    """Commanded steps with 80 % tracking and some noise; enough variety for distances."""
    rng = np.random.default_rng(seed)
    actions = np.clip(rng.normal(0.2, 0.3, (length, 7)), -1, 1)
    proprio = np.zeros((length + 1, 16))
    proprio[0, :3] = [0.0, 0.0, 1.0]
    proprio[:, 3] = 1.0
    proprio[:, 7], proprio[:, 8] = 0.04, -0.04
    for t in range(length):
        proprio[t + 1, :3] = proprio[t, :3] + 0.8 * 0.05 * actions[t, :3] + rng.normal(0, 1e-3, 3)
    return Trajectory(proprio, actions, True)


@pytest.fixture(scope="module")
def small_library() -> ReferenceLibrary:
    return ReferenceLibrary.build(
        [random_walk(40, s) for s in range(3)], policy="pi0", policy_version="v3", suite="libero_10", task_index=4
    )


def test_features_are_filed_under_their_progress_bin():
    lib = ReferenceLibrary.build([random_walk(100, 0), random_walk(200, 1)], policy="p", suite="s", task_index=0)
    short, long = lib.trajectory == 0, lib.trajectory == 1
    # full windows only: steps W-1 .. T-1
    np.testing.assert_array_equal(lib.steps[short], np.arange(9, 100))
    np.testing.assert_array_equal(lib.bins[short], np.arange(9, 100) // 10)  # floor(10 t / 100)
    np.testing.assert_array_equal(lib.bins[long], np.arange(9, 200) // 20)  # floor(10 t / 200)
    assert lib.mean_length == 150.0
    # run time: progress = t / 150 clipped to the last bin
    assert [lib.progress_bin(t) for t in (0, 14, 15, 149, 150, 10_000)] == [0, 0, 1, 9, 9, 9]


def test_an_empty_bin_borrows_the_nearest_filled_one():
    lib = ReferenceLibrary.build([random_walk(50, 0), random_walk(50, 1)], policy="p", suite="s", task_index=0)
    # T = 50: bin 0 holds t < 5, but the first full window ends at t = 9
    assert lib.bin_sizes()[0] == 0 and lib.bin_sizes()[1] == 2
    z = lib.features[0]
    assert lib.nearest_distance(z, 0) == lib.nearest_distance(z, 1)


def test_c_is_the_median_reference_effectiveness(small_library):
    cfg = small_library.config
    es = []
    for seed in range(3):
        traj = random_walk(40, seed)
        for t in range(cfg.window - 1, 40):
            window = slice(t - cfg.window + 1, t + 1)
            pos = traj.proprio[1:][window, :3]
            es.append(float(motion_effectiveness(pos, traj.actions[window], cfg.action_scale, cfg.eps)))
    assert small_library.c == pytest.approx(float(np.median(es)))


def test_alpha_scores_the_median_leave_one_trajectory_out_distance_at_0_8(small_library):
    lib = small_library
    normed = (lib.features - lib.z_mean) / lib.z_std
    distances = []
    for i in range(len(normed)):  # brute force: k nearest among other trajectories of the same bin
        others = (lib.bins == lib.bins[i]) & (lib.trajectory != lib.trajectory[i])
        d = np.sort(np.linalg.norm(normed[others] - normed[i], axis=1))[: lib.config.k_nn]
        if len(d):
            distances.append(d.mean())
    assert lib.median_distance == pytest.approx(float(np.median(distances)))
    assert math.exp(-lib.alpha * lib.median_distance) == pytest.approx(0.8)


def test_loo_distances_skip_a_points_own_group():
    points = np.array([[0.0], [0.1], [3.0], [5.0]])
    groups = np.array([0, 0, 1, 2])
    d = loo_knn_distances(points, groups, k=2, block=3)  # block < n exercises the chunking
    np.testing.assert_allclose(d, [(3.0 + 5.0) / 2, (2.9 + 4.9) / 2, (2.0 + 2.9) / 2, (2.0 + 4.9) / 2])
    assert np.isnan(loo_knn_distances(points[:2], groups[:2], k=2)).all()


def test_nearest_distance_is_the_mean_over_k_neighbours(small_library):
    lib = small_library
    z = lib.features[5] + 0.01
    b = lib.progress_bin(20)
    points = ((lib.features - lib.z_mean) / lib.z_std)[lib.bins == b]
    expected = np.sort(np.linalg.norm(points - (z - lib.z_mean) / lib.z_std, axis=1))[:5].mean()
    assert lib.nearest_distance(z, b) == pytest.approx(expected)


def test_z_scoring_floors_constant_features(small_library):
    # the quaternion never moves in these references
    assert np.all(small_library.z_std[3:7] == small_library.config.std_floor)


def test_save_load_round_trip(tmp_path, small_library):
    path = small_library.save(tmp_path)
    assert path.name == "pi0__libero_10__task04.npz"
    loaded = ReferenceLibrary.load(path, policy="pi0", suite="libero_10", task_index=4)
    np.testing.assert_array_equal(loaded.features, small_library.features)
    np.testing.assert_array_equal(loaded.bins, small_library.bins)
    assert (loaded.c, loaded.alpha, loaded.mean_length) == (small_library.c, small_library.alpha, 40.0)
    assert loaded.config == small_library.config
    assert loaded.policy_version == "v3" and loaded.meta["n_trajectories"] == 3
    assert loaded.meta["format_version"] == FORMAT_VERSION and loaded.meta["created"]
    z = small_library.features[7] * 1.01
    assert loaded.nearest_distance(z, 3) == small_library.nearest_distance(z, 3)
    assert ReferenceLibrary.find(tmp_path, "pi0", "libero_10", 4).c == small_library.c


def _rewrite_metadata(path, **changes):
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays["metadata"][()]))
    meta.update(changes)
    arrays["metadata"] = np.array(json.dumps(meta))
    np.savez_compressed(path, **arrays)


def test_wrong_format_version_is_a_clear_error(tmp_path, small_library):
    path = small_library.save(tmp_path)
    _rewrite_metadata(path, format_version=FORMAT_VERSION + 1)
    with pytest.raises(LibraryFormatError, match="version"):
        ReferenceLibrary.load(path)


def test_a_library_for_another_task_is_refused(tmp_path, small_library):
    path = small_library.save(tmp_path)
    with pytest.raises(LibraryMismatchError, match="task_index is 4, wanted 5"):
        ReferenceLibrary.load(path, task_index=5)
    with pytest.raises(LibraryMismatchError, match="policy"):
        ReferenceLibrary.load(path, policy="openvla")
    renamed = path.rename(tmp_path / library_filename("pi0", "libero_10", 5))
    with pytest.raises(LibraryMismatchError):
        ReferenceLibrary.find(tmp_path, "pi0", "libero_10", 5)
    assert renamed.exists()
    with pytest.raises(FileNotFoundError):
        ReferenceLibrary.find(tmp_path, "pi0", "libero_10", 6)


def test_foreign_files_are_a_format_error(tmp_path):
    episode = tmp_path / "episode.npz"
    np.savez(episode, proprio=np.zeros((3, 16)), actions=np.zeros((2, 7)), success=np.bool_(True))
    with pytest.raises(LibraryFormatError, match="lacks"):
        ReferenceLibrary.load(episode)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file")
    with pytest.raises(LibraryFormatError):
        ReferenceLibrary.load(garbage)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, **{k: np.zeros(1) for k in ("features", "bins", "trajectory", "steps", "lengths", "z_mean",
             "z_std")}, metadata=np.array([{"x": 1}], dtype=object))  # fmt: skip
    with pytest.raises(LibraryFormatError):
        ReferenceLibrary.load(pickled)  # object arrays need pickle, which load never allows


def test_trajectories_come_from_records_pairs_and_episode_files(tmp_path):
    traj = random_walk(30, 0)
    record = SimpleNamespace(proprio=traj.proprio.astype(np.float32), actions=traj.actions, success=True)
    path = tmp_path / "ep.npz"
    np.savez(path, proprio=traj.proprio, actions=traj.actions, contact=np.zeros(30, bool), success=np.bool_(True))
    for item in (record, (traj.proprio, traj.actions), path, str(path)):
        np.testing.assert_allclose(as_trajectory(item).actions, traj.actions)
    assert as_trajectory(path).success is True
    failed = SimpleNamespace(proprio=traj.proprio, actions=traj.actions, success=False)
    with pytest.raises(ValueError, match="not successful"):
        ReferenceLibrary.build([traj, failed], policy="p", suite="s", task_index=0)
    with pytest.raises(ValueError, match=">= 2"):
        ReferenceLibrary.build([traj], policy="p", suite="s", task_index=0)
    with pytest.raises(ValueError, match="proprio"):
        Trajectory(traj.proprio[:-1], traj.actions)


def test_short_trajectories_give_no_windows():
    feats, es, steps = trajectory_windows(random_walk(5, 0), QualityConfig())
    assert feats.shape == (0, 17) and es.shape == (0,) and steps.shape == (0,)


def test_library_filename_convention():
    assert library_filename("pi0", "libero_spatial", 3) == "pi0__libero_spatial__task03.npz"
    assert library_filename("openvla/openvla-7b", "libero_10", 12) == "openvla-openvla-7b__libero_10__task12.npz"
    assert library_filename("a__b", "s", 0) == "a_b__s__task00.npz"  # '__' stays a separator
