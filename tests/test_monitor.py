"""The supervisor's monitor: evaluation of each step from what the world and robots publish, and the audit."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from deploy import scenario as scen
from deploy.monitor import CsvSink, Monitor, audit_window
from protocol import codec, keys
from protocol.messages import (GroundTruth, Resend, RobotStatus, TargetEstimates, TotalNormaliser, Unlink,
                               WaitReport)
from world.metrics import ospa


def _scenario(**mission):
    return scen.from_dict({"mission": {"map": "procedural:3", "robots": 2, "targets": 2, **mission}})


def status(step, links, sender=1, strategy=1, mass=0.0, attempt=0):
    return codec.encode(RobotStatus(step=step, sender=sender, pose_m=np.zeros(2), goal_m=np.zeros(2),
                                    strategy=strategy, beta_m=1.0, nusc_U=0.0, links=np.array(links, dtype=np.int32),
                                    neighbours=np.array(links, dtype=np.int32),
                                    next_links=np.array(links, dtype=np.int32), messages_sent=4, bytes_sent=40,
                                    phd_mass=mass, attempt=attempt))


def total(step):  # neighbour messages travel sealed (CRC-32)
    return codec.seal(codec.encode(TotalNormaliser(step=step, sender=1, eta=np.ones(1))))


def truth(step, targets, robots=(0, 1), attempt=0):
    return codec.encode(GroundTruth(step=step, time_s=float(step), target_ids=np.arange(len(targets)),
                                    target_positions_m=np.array(targets, dtype=float).reshape(-1, 2),
                                    robot_ids=np.array(robots, dtype=np.int32),
                                    robot_poses_m=np.zeros((len(robots), 2)), explored_fraction=0.5,
                                    attempt=attempt))


def estimates(step, sender, points, attempt=0):
    return codec.encode(TargetEstimates(step=step, sender=sender, positions_m=np.array(points, float).reshape(-1, 2),
                                        weights=np.ones(len(points)), attempt=attempt))


class _Rows:
    def __init__(self):
        self.rows = []

    def write(self, r, t, got):
        self.rows.append((r, sorted(got)))


def test_a_step_is_evaluated_once_every_robot_of_its_last_try_reported_in_any_order(tmp_path):
    rows, sink = _Rows(), CsvSink(tmp_path)
    mon = Monitor(_scenario(), sinks=[rows, sink])
    targets = [(1.0, 1.0), (5.0, 5.0)]
    mon.dispatch(keys.est_key("m", 1), estimates(0, 1, [(5.2, 5.0)]))
    mon.dispatch(keys.status_key("m", 1), status(0, [0], sender=1, strategy=3, mass=1.5))
    mon.dispatch(keys.truth_key("m"), truth(0, targets))
    mon.dispatch(keys.est_key("m", 0), estimates(0, 0, [(1.0, 1.5)]))
    mon.dispatch(keys.status_key("m", 0), status(0, [1], sender=0, strategy=1, mass=0.5))
    assert rows.rows == []  # step 0 could still be tried again: over only once step 1's truth came
    mon.dispatch(keys.truth_key("m"), truth(1, targets))
    assert len(rows.rows) == 1
    r, senders = rows.rows[0]
    expected = ospa(np.array(targets), np.array([(1.0, 1.5), (5.2, 5.0)]), 10.0, 1.0)
    assert senders == [0, 1] and r.ospa_m == pytest.approx(expected, rel=1e-12)
    assert (r.true_count, r.est_count, r.strategies, r.phd_mass) == (2, 2, {1: 1, 3: 1}, 2.0)
    # Step 1: robot 1 dies before it commands, so the world tries the step again without it; robot 0's
    # reports of the first try no longer count.
    mon.dispatch(keys.est_key("m", 0), estimates(1, 0, [(9.0, 9.0)]))
    mon.dispatch(keys.status_key("m", 0), status(1, [1], sender=0))
    mon.dispatch(keys.truth_key("m"), truth(1, targets, robots=(0,), attempt=1))
    mon.dispatch(keys.truth_key("m"), truth(2, targets, robots=(0,)))
    assert len(rows.rows) == 1  # robot 0's reports of the second try are still missing
    mon.dispatch(keys.est_key("m", 0), estimates(1, 0, [], attempt=1))
    mon.dispatch(keys.status_key("m", 0), status(1, [], sender=0, attempt=1))
    mon.dispatch(keys.est_key("m", 0), estimates(1, 0, [(9.0, 9.0)]))  # late, of the first try: ignored
    assert len(rows.rows) == 2 and rows.rows[1][1] == [0] and rows.rows[1][0].est_count == 0
    sink.close()
    metrics = list(csv.DictReader((tmp_path / "metrics.csv").read_text().splitlines()))
    assert [m["step"] for m in metrics] == ["0", "1"] and float(metrics[0]["ospa_m"]) == pytest.approx(expected)
    kinds = [row["kind"] for row in csv.DictReader((tmp_path / "targets.csv").read_text().splitlines())]
    assert kinds.count("truth") == 4 and kinds.count("estimate") == 2


def test_a_bad_report_is_counted_and_nothing_evaluated_is_lost():
    rows = _Rows()
    mon = Monitor(_scenario(), sinks=[rows])
    mon.dispatch(keys.truth_key("m"), b"\x93garbage")
    mon.dispatch(keys.est_key("m", 0), b"")
    assert mon.bad == 2 and rows.rows == [] and mon.summary()["bad_messages_seen"] == 2


def test_the_audit_does_not_count_an_unlink_or_a_resend_to_a_next_link_as_a_violation():
    mon = Monitor(_scenario(neighbour_audit="full"))
    mon.dispatch(keys.status_key("m", 1), codec.encode(RobotStatus(
        step=5, sender=1, pose_m=np.zeros(2), goal_m=np.zeros(2), strategy=1, beta_m=1.0, nusc_U=0.0,
        links=np.array([1], np.int32), neighbours=np.array([1], np.int32), next_links=np.array([1, 4], np.int32),
        messages_sent=4, bytes_sent=40)))
    mon.dispatch(keys.nbr_key("m", 2, 1, "unlink"), codec.seal(codec.encode(Unlink(step=5, sender=1))))
    # It waits for the Checkpoint of robot 4, a link of its next step.
    mon.dispatch(keys.nbr_key("m", 4, 1, "resend"), codec.seal(codec.encode(Resend(step=5, sender=1))))
    assert mon.violations == []
    mon.dispatch(keys.nbr_key("m", 2, 1, "total_normaliser"), total(5))
    assert len(mon.violations) == 1


def test_monitor_flags_a_neighbour_message_to_a_robot_that_is_not_a_link():
    mon = Monitor(_scenario(neighbour_audit="full"))
    mon.dispatch(keys.nbr_key("m1", 2, 1, "total_normaliser"), total(0))
    mon.dispatch(keys.nbr_key("m1", 5, 1, "total_normaliser"), total(0))  # 5 is no link at step 0
    mon.dispatch(keys.status_key("m1", 1), status(0, [2, 3]))
    mon.dispatch(keys.status_key("m1", 1), status(1, [2, 3, 5]))
    # Arriving after the status of its step (and of the next one): still judged by step 0's links.
    mon.dispatch(keys.nbr_key("m1", 5, 1, "total_normaliser"), total(0))
    mon.dispatch(keys.nbr_key("m1", 5, 1, "total_normaliser"), total(1))  # fine at step 1
    mon.dispatch(keys.nbr_key("m1", 3, 1, "total_normaliser"), codec.seal(b"\x93garbage"))  # no step: bad
    mon.dispatch(keys.nbr_key("m1", 3, 1, "total_normaliser"), total(5000))  # far ahead: bad, not kept
    out = mon.summary()
    assert out["neighbour_violations"] == 2
    assert all("step 0: robot 1 sent total_normaliser to 5" in v for v in out["neighbour_violation_examples"])
    assert out["neighbour_audit"]["messages_checked"] == 4 and out["neighbour_audit"]["steps_checked"] == 2
    assert out["bad_messages_seen"] == 2 and not mon.pending_nbr
    assert out["messages_per_robot"]["1"] == 4 and out["neighbour_audit"]["messages_seen_per_robot"]["1"] == 6
    assert [audit_window(k) for k in (0, 9, 10, 99, 100, 109, 110)] == [True, True, False, False, True, True, False]


def test_the_run_is_complete_only_once_every_step_is_evaluated_and_the_final_truth_came():
    # The supervisor stays (and the world with it) until then, however late the last reports come.
    mon = Monitor(_scenario(duration_s=2.0))  # steps 0 and 1, then the final truth of step 2
    for k in (0, 1):
        mon.dispatch(keys.truth_key("m"), truth(k, [(1.0, 1.0)]))
        for i in (0, 1):
            mon.dispatch(keys.est_key("m", i), estimates(k, i, [(1.0, 1.0)]))
        assert not mon.complete
        for i in (0, 1):
            mon.dispatch(keys.status_key("m", i), status(k, [1 - i], sender=i))
    assert mon.done_step == 0 and not mon.complete  # step 1 is over only with the final truth
    mon.dispatch(keys.truth_key("m"), truth(2, [(1.0, 1.0)]))
    assert mon.done_step == 1 and mon.complete


def test_reports_too_far_ahead_or_of_robots_nobody_runs_are_counted_and_not_kept():
    # What a monitor keeps is bounded: the run's robots, and steps within AHEAD_STEPS of the next to evaluate.
    from deploy.monitor import AHEAD_STEPS

    mon = Monitor(_scenario())  # robots 0 and 1
    far = AHEAD_STEPS + 1  # the next step to evaluate is 0
    mon.dispatch(keys.truth_key("m"), truth(far, [(1.0, 1.0)]))
    mon.dispatch(keys.truth_key("m"), truth(2**31 - 1, [(1.0, 1.0)]))
    mon.dispatch(keys.status_key("m", 0), status(far, [1], sender=0))
    mon.dispatch(keys.est_key("m", 0), estimates(far, 0, [(1.0, 1.0)]))
    mon.dispatch(keys.status_key("m", 2), status(0, [1], sender=2))  # robot 2 is nobody
    mon.dispatch(keys.est_key("m", 7), estimates(0, 7, [(1.0, 1.0)]))
    mon.dispatch(keys.wait_key("m", "robot", 9), codec.encode(WaitReport(step=0, role="robot", id=9, waiting_for="x")))
    mon.dispatch(keys.wait_key("m", "robot", 0), codec.encode(WaitReport(step=0, role="rogue", id=0, waiting_for="x")))
    assert mon.bad == 8 and not (mon.truths or mon.statuses or mon.estimates or mon.waits or mon.reported)
    # Within the window, and the run's own robots: kept.
    mon.dispatch(keys.truth_key("m"), truth(far - 1, [(1.0, 1.0)]))
    mon.dispatch(keys.status_key("m", 1), status(far - 1, [0], sender=1))
    mon.dispatch(keys.wait_key("m", "world", 0), codec.encode(WaitReport(step=0, role="world", id=0, waiting_for="x")))
    assert set(mon.truths) == {far - 1} and set(mon.statuses) == {far - 1} and set(mon.waits) == {("world", 0)}
    assert mon.bad == 8 and mon.summary()["bad_messages_seen"] == 8


def test_neighbour_messages_kept_for_the_audit_are_bounded(monkeypatch):
    import deploy.monitor as monitor

    monkeypatch.setattr(monitor, "PENDING_PER_SENDER_STEP", 5)
    mon = Monitor(_scenario(neighbour_audit="full"))
    mon.dispatch(keys.nbr_key("m", 0, 6, "total_normaliser"),  # from robot 6, which nobody runs
                 codec.seal(codec.encode(TotalNormaliser(step=0, sender=6, eta=np.ones(1)))))
    mon.dispatch(keys.nbr_key("m", 0, 1, "total_normaliser"),  # a try no step has (one per robot that dies)
                 codec.seal(codec.encode(TotalNormaliser(step=0, sender=1, eta=np.ones(1), attempt=3))))
    assert mon.bad == 2 and not mon.pending_nbr and 6 not in mon.messages
    for _ in range(8):  # robot 1's messages of step 0 wait for its status: at most 5 of them
        mon.dispatch(keys.nbr_key("m", 0, 1, "total_normaliser"), total(0))
    assert len(mon.pending_nbr[(1, 0, 0)]) == 5 and mon.bad == 5 and mon.messages[1] == 9
    mon.dispatch(keys.status_key("m", 1), status(0, [0]))
    assert not mon.pending_nbr and mon.audited_messages == 5 and not mon.violations
