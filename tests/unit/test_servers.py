"""The servers: versioned parameter blocks shared across processes, and the journaled data
server that moves every pending trajectory to its puller."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np
import pytest

from robot_app.errors import ShapeError
from robot_app.learning.servers import (DataCounts, LocalDataServer, ParamLayout, ServerError,
                                        SharedParamServer, Trajectory, TrajectoryJournal)

CTX = mp.get_context("spawn")


def params(value: float) -> dict[str, np.ndarray]:
    return {"weights": np.full((3, 4), value, np.float32), "theta": np.full(5, value, np.float64),
            "count": np.array([int(value)], np.int64)}


def trajectory(worker: int, seq: int, steps: int = 4, end: float = 0.0) -> Trajectory:
    rng = np.random.default_rng(seq)
    obs = rng.normal(size=(steps, 23)).astype(np.float32)
    return Trajectory(obs=obs, actions=rng.normal(size=(steps, 7)).astype(np.float32),
                      next_obs=obs + 0.1, rewards=np.ones(steps, np.float32), final_distance_m=0.05,
                      success=False, robot_time_s=steps * 0.1, policy_version=3, member=-1,
                      worker=worker, seq=seq, wall_start=end - 1.0, wall_end=end)


@pytest.fixture
def server(tmp_path):
    return SharedParamServer(CTX, ParamLayout.of(params(0.0)), tmp_path / "p.bin")


def test_a_new_param_server_is_empty_and_pull_returns_none(server):
    assert server.version == 0
    assert server.pull() is None


def test_pull_returns_the_latest_push_and_none_when_nothing_is_newer(server):
    server.push(1, params(1.0))
    server.push(2, params(2.0))
    version, got = server.pull(newer_than=0)
    assert version == 2
    assert got["weights"].dtype == np.float32 and np.all(got["weights"] == 2.0)
    assert got["theta"].dtype == np.float64 and got["count"][0] == 2
    assert server.pull(newer_than=2) is None


def test_pulled_arrays_are_copies_that_a_later_push_does_not_change(server):
    server.push(1, params(1.0))
    _, got = server.pull()
    server.push(2, params(7.0))
    assert np.all(got["weights"] == 1.0)


def test_a_push_with_an_old_version_is_refused_and_changes_nothing(server):
    server.push(5, params(5.0))
    with pytest.raises(ServerError, match="versions must increase"):
        server.push(5, params(9.0))
    assert np.all(server.pull()[1]["theta"] == 5.0)


def test_a_push_with_another_layout_is_refused(server):
    wrong = params(1.0)
    wrong["weights"] = np.zeros((4, 3), np.float32)
    with pytest.raises(ShapeError, match="weights"):
        server.push(1, wrong)
    with pytest.raises(ShapeError, match="missing"):
        server.push(1, {"theta": np.zeros(5)})


def _push_from_child(server: SharedParamServer, versions: list[int]) -> None:
    for v in versions:
        server.push(v, params(float(v)))


def test_a_child_process_pushes_and_the_parent_pulls_without_pickling_the_params(server):
    child = CTX.Process(target=_push_from_child, args=(server, [1, 2, 3]))
    child.start()
    child.join(60)
    assert child.exitcode == 0
    version, got = server.pull()
    assert version == 3 and np.all(got["weights"] == 3.0)


def _pull_many(server: SharedParamServer, out) -> None:
    seen, torn = 0, 0
    while seen < 200:
        got = server.pull(newer_than=seen)
        if got is None:
            continue
        seen, values = got
        # A torn read would mix two pushes: every array of one push holds the same value.
        torn += int(not (np.all(values["weights"] == values["theta"][0])
                         and values["count"][0] == int(values["theta"][0])))
    out.put(torn)


def test_concurrent_pushes_and_pulls_never_tear_a_parameter_set(server):
    out = CTX.Queue()
    puller = CTX.Process(target=_pull_many, args=(server, out))
    puller.start()
    for v in range(1, 201):
        server.push(v, params(float(v)))
    assert out.get(timeout=60) == 0
    puller.join(30)


def test_the_data_server_journals_every_push_and_moves_all_pending_to_the_puller(tmp_path):
    journal = TrajectoryJournal(tmp_path / "data")
    data = LocalDataServer(CTX, journal)
    for seq in range(3):
        data.push(trajectory(0, seq, steps=5, end=float(seq)))
    assert len(list((tmp_path / "data").glob("*.npz"))) == 3
    got = data.pull_all(wait_s=5.0)
    while len(got) < 3:  # the queue's feeder thread may deliver in two parts
        got += data.pull_all(wait_s=1.0)
    assert [t.seq for t in got] == [0, 1, 2]
    assert data.pull_all() == []
    assert data.counts() == DataCounts(pushed=3, pulled=3, transitions_pushed=15,
                                       transitions_pulled=15, robot_time_s=pytest.approx(1.5))
    data.close()


def _push_and_leave(data, count: int, steps: int) -> None:
    """A data worker's life in short: push, release the queue (as runtime.local does), exit."""
    for seq in range(count):
        data.push(trajectory(0, seq, steps=steps, end=float(seq)))
    data.release()


def test_a_pusher_that_exits_before_its_trajectories_are_read_never_blocks_the_puller(tmp_path):
    # 12 lego-sized trajectories (50 steps, about 22 kB each) are far more than a pipe holds
    # (64 kB): the pusher exits with its queue's feeder part-way through. When trajectories
    # went through the queue, that left half a message in the pipe and the puller's next read
    # blocked forever (a fast-paced run's model worker hung at its stop).
    import threading

    data = LocalDataServer(CTX, TrajectoryJournal(tmp_path / "data"))
    pusher = CTX.Process(target=_push_and_leave, args=(data, 12, 50))
    pusher.start()
    pusher.join(60)
    assert pusher.exitcode == 0
    got: list = []

    def pull() -> None:
        while len(got) < 12:
            got.extend(data.pull_all(wait_s=1.0))

    puller = threading.Thread(target=pull, daemon=True)
    puller.start()
    puller.join(30)
    assert not puller.is_alive(), f"the puller blocked after {len(got)} of 12 trajectories"
    assert [t.seq for t in got] == list(range(12))
    assert np.array_equal(got[5].obs, trajectory(0, 5, steps=50, end=5.0).obs)
    assert data.counts().pulled == 12


def test_a_noticed_trajectory_missing_from_the_journal_is_named_in_the_error(tmp_path):
    data = LocalDataServer(CTX, TrajectoryJournal(tmp_path / "data"))
    data.push(trajectory(0, 0))
    (tmp_path / "data" / "traj-w00-000000.npz").unlink()
    with pytest.raises(ServerError, match="traj-w00-000000.npz"):
        data.pull_all(wait_s=5.0)
    data.close()


def test_the_journal_round_trips_trajectories_in_collection_order(tmp_path):
    journal = TrajectoryJournal(tmp_path)
    journal.append(trajectory(1, 0, end=2.0))
    journal.append(trajectory(0, 0, end=1.0))
    journal.append(trajectory(0, 1, end=3.0))
    loaded = journal.load_all()
    assert [(t.worker, t.seq) for t in loaded] == [(0, 0), (1, 0), (0, 1)]
    original = trajectory(0, 1, end=3.0)
    assert np.array_equal(loaded[2].obs, original.obs)
    assert loaded[2].policy_version == 3 and loaded[2].success is False
    assert journal.next_seq(0) == 2 and journal.next_seq(1) == 1 and journal.next_seq(5) == 0
    assert not list(tmp_path.glob("*.tmp"))


def test_the_journal_refuses_to_overwrite_a_trajectory(tmp_path):
    journal = TrajectoryJournal(tmp_path)
    journal.append(trajectory(0, 0))
    with pytest.raises(ServerError, match="twice"):
        journal.append(trajectory(0, 0))


def test_an_unreadable_journal_file_is_named_in_the_error(tmp_path):
    journal = TrajectoryJournal(tmp_path)
    journal.append(trajectory(0, 0))
    (tmp_path / "traj-w00-000001.npz").write_bytes(b"not a zip file")
    with pytest.raises(ServerError, match="traj-w00-000001.npz"):
        journal.load_all()
