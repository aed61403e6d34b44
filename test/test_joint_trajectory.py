"""The setpoint rules of joint_trajectory_controller, in process (hand-checked numbers)."""

import math

import pytest

from piezo_control.core.joint_trajectory import (AT_GOAL, MOVING, NONE, WAITING, JointTrajectory,
                                                 KnotBlocks, Point, Reference, Refused,
                                                 knots_of)
from piezo_control.core.trajectory import Trajectory

S = 1_000_000_000      # one second in ns


def ref_with(start_ns, points, now_ns=0, current=None):
    r = Reference()
    r.accept(JointTrajectory(start_ns, points), now_ns, current)
    return r


def close(got, want, tol=1e-12):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g == pytest.approx(w, abs=tol), (got, want)


def test_nothing_before_a_trajectory():
    assert Reference().sample(0) == (0.0, 0.0, 0.0, NONE)
    assert Reference().empty


def test_linear_between_positions_only():
    # 0 -> 2 over 1 s starting at t = 1 s: x = 2 (t - 1), v = 2
    r = ref_with(S, [(0, 0.0), (S, 2.0)])
    assert r.sample(S // 2) == (0.0, 0.0, 0.0, WAITING)      # the first point, held
    close(r.sample(S + S // 4)[:3], (0.5, 2.0, 0.0))
    assert r.sample(S + S // 4)[3] == MOVING
    assert r.sample(2 * S) == (2.0, 0.0, 0.0, AT_GOAL)
    assert r.sample(9 * S) == (2.0, 0.0, 0.0, AT_GOAL)       # held after the last point


def test_cubic_with_velocities():
    # rest to rest 0 -> 1 in 1 s: x = 3 s^2 - 2 s^3; at s = 1/4: 0.15625, v 1.125, a 3
    r = ref_with(S, [(0, 0.0, 0.0), (S, 1.0, 0.0)])
    close(r.sample(S + S // 4)[:3], (0.15625, 1.125, 3.0))
    close(r.sample(S + S // 2)[:3], (0.5, 1.5, 0.0))


def test_quintic_with_accelerations():
    # rest to rest 0 -> 1 in 1 s: x = 10 s^3 - 15 s^4 + 6 s^5
    r = ref_with(S, [(0, 0.0, 0.0, 0.0), (S, 1.0, 0.0, 0.0)])
    close(r.sample(S + S // 4)[:3], (0.103515625, 1.0546875, 5.625))
    close(r.sample(S + S // 2)[:3], (0.5, 1.875, 0.0))


def test_a_point_without_velocity_makes_its_segments_linear():
    r = ref_with(S, [(0, 0.0, 0.0), (S, 1.0), (2 * S, 1.0, 0.0)])
    close(r.sample(S + S // 2)[:3], (0.5, 1.0, 0.0))       # linear (one end lacks v)
    close(r.sample(S // 2 + 0)[:3], (0.0, 0.0, 0.0))       # before the start: held


def test_the_papers_knots_reproduce_the_paper_trajectory():
    traj = Trajectory.paper()
    knots = knots_of(traj)
    assert [p.t_ns for p in knots] == [0, 100_000_000, 151_000_000, 351_000_000, 402_000_000,
                                       602_000_000]
    r = ref_with(0, knots)
    worst = [0.0, 0.0, 0.0]
    for k in range(0, 1506 + 100):
        t_ns = k * 400_000
        want = traj.sample(t_ns * 1e-9)
        got = r.sample(t_ns)
        for i in range(3):
            worst[i] = max(worst[i], abs(got[i] - want[i]))
    assert worst[0] <= 1e-12           # m
    assert worst[1] <= 1e-9            # m/s (peak 1.1e-3)
    assert worst[2] <= 1e-6            # m/s^2 (peak 0.07)


def test_knots_of_several_cycles_join_without_a_double_point():
    traj = Trajectory.from_waypoints([0.0, 1e-6, 0.0], [0.01, 0.01], [0.0, 0.005, 0.0],
                                     cycles=3)
    knots = knots_of(traj)
    times = [p.t_ns for p in knots]
    assert times == sorted(set(times))
    assert len(knots) == 1 + 3 * 3
    r = ref_with(0, knots)
    for k in range(0, int(traj.duration * 1e5) + 5):
        t_ns = k * 10_000
        close(r.sample(t_ns)[:3], traj.sample(t_ns * 1e-9), tol=1e-12)


def test_knot_blocks_send_whole_cycles_one_block_ahead():
    # 4 knots a cycle (0, 10, 15, 25 ms), 3 new ones per cycle after the first: at most 7 points
    # a block is (7 - 1) // 3 = 2 cycles; 5 cycles are blocks starting at 0, 50 and 100 ms
    traj = Trajectory.from_waypoints([0.0, 1e-6, 0.0], [0.01, 0.01], [0.0, 0.005, 0.0],
                                     cycles=5)
    b = KnotBlocks(traj, max_points=7)
    assert b.per_block == 2
    ms = 1_000_000
    start, pts = b.first()
    assert start == 0 and [p.t_ns for p in pts] == [0, 10 * ms, 15 * ms, 25 * ms, 35 * ms,
                                                    40 * ms, 50 * ms]
    nxt = b.due(0)               # block 0 has started: the next one goes out now
    assert [s_ for s_, _ in nxt] == [50 * ms] and len(nxt[0][1]) == 7
    assert nxt[0][1][0].t_ns == 0 and nxt[0][1][-1].t_ns == 50 * ms
    assert b.due(50 * ms - 1) == []
    last = b.due(50 * ms)
    assert [s_ for s_, _ in last] == [100 * ms]
    assert [p.t_ns for p in last[0][1]] == [0, 10 * ms, 15 * ms, 25 * ms]
    assert b.done and b.due(10 * S) == [] and b.late == 0
    # the blocks joined are the knots of the run (each block repeats the point it starts at)
    joined = {start + p.t_ns: p for start_, blk in [(0, pts)] + nxt + last
              for p in blk for start in [start_]}
    assert [(t, p.x) for t, p in sorted(joined.items())] == [(p.t_ns, p.x)
                                                             for p in knots_of(traj)]


def test_knot_blocks_of_cycles_shorter_than_a_poll_fall_behind_with_bounded_work():
    # 2 ns cycles, 10^9 of them: every block is due at once; a call sends at most `limit`
    traj = Trajectory.from_waypoints([0.0, 1e-6, 0.0], [1e-9, 1e-9], [0.0, 0.0, 0.0],
                                     cycles=10**9)
    b = KnotBlocks(traj, max_points=1000, limit=2)
    assert b.per_block == 499          # 3 knots a cycle, 2 new: (1000 - 1) // 2
    b.first()
    assert len(b.due(0)) == 1 and b.late == 0        # the next block starts at 998 ns
    assert len(b.due(20_000_000)) == 2 and b.late == 2
    assert not b.done and b.next_cycle == 4 * 499


def test_stamp_zero_starts_at_the_first_sample():
    # a single point 0.5 s from "now": a move over 0.5 s from the state in force (here the
    # current position given), not a step
    r = Reference()
    r.accept(JointTrajectory(0, [(S // 2, 1.0)]), 7 * S, current=(0.0, 0.0, 0.0))
    assert r.sample(10 * S)[:3] == (0.0, 2.0, 0.0)          # starts at this sample
    close(r.sample(10 * S + S // 4)[:3], (0.5, 2.0, 0.0))
    assert r.sample(10 * S + S // 2) == (1.0, 0.0, 0.0, AT_GOAL)


def test_stamp_zero_after_a_stamped_trajectory_is_taken():
    r = ref_with(S, [(0, 0.0), (S, 1.0)])
    assert r.sample(3 * S)[3] == AT_GOAL
    r.accept(JointTrajectory(0, [(S, 3.0)]), 4 * S)
    close(r.sample(4 * S)[:3], (1.0, 2.0, 0.0))             # 1 -> 3 over 1 s, from now
    close(r.sample(4 * S + S // 2)[:3], (2.0, 2.0, 0.0))


def test_a_future_stamp_holds_the_reference_in_force_until_then():
    r = ref_with(S, [(0, 0.0), (S, 1.0)])                    # at goal (1.0) from 2 s
    r.accept(JointTrajectory(3 * S, [(S, 2.0)]), 2 * S)     # from 3 s: 1 -> 2 over 1 s
    assert r.sample(2 * S + S // 2) == (1.0, 0.0, 0.0, AT_GOAL)
    close(r.sample(3 * S + S // 2)[:3], (1.5, 1.0, 0.0))


def test_replacement_keeps_the_current_one_up_to_the_new_start():
    r = ref_with(S, [(0, 0.0), (2 * S, 2.0)])                # 0 -> 2 over [1, 3] s, v = 1
    close(r.sample(S + S // 2)[:3], (0.5, 1.0, 0.0))
    # a new trajectory from 2 s: the old one runs to 2 s (x = 1), then 1 -> 5 over 1 s
    r.accept(JointTrajectory(2 * S, [(S, 5.0)]), S + S // 2)
    close(r.sample(S + 3 * S // 4)[:3], (0.75, 1.0, 0.0))
    close(r.sample(2 * S + S // 4)[:3], (2.0, 4.0, 0.0))
    assert r.sample(3 * S) == (5.0, 0.0, 0.0, AT_GOAL)


def test_the_first_segment_starts_from_the_state_in_force():
    # cubic from the old reference's (x, v) = (1, 1) at 2 s to (3, 0) at 3 s
    r = ref_with(S, [(0, 0.0, 1.0), (2 * S, 2.0, 1.0)])      # x = t - 1, v = 1
    r.accept(JointTrajectory(2 * S, [(S, 3.0, 0.0)]), 2 * S)
    close(r.sample(2 * S)[:3], (1.0, 1.0, 8.0))
    # x(s) = 1 + s + (3*2 - 2*1 - 0) s^2 + (-2*2 + 1 + 0) s^3 = 1 + s + 4 s^2 - 3 s^3
    close(r.sample(2 * S + S // 2)[:3], (1 + 0.5 + 1.0 - 0.375, 1 + 4.0 - 2.25, 8.0 - 9.0))


def test_points_in_the_past_are_dropped():
    r = ref_with(S, [(0, 0.0), (S, 1.0)])
    # stamped 1 s, points at 1, 2, 3 s, taken at 2.5 s: only the one at 3 s is left, reached
    # from the reference in force at 2.5 s (1.0)
    r.accept(JointTrajectory(S, [(0, 7.0), (S, 9.0), (2 * S, 11.0)]), 2 * S + S // 2)
    close(r.sample(2 * S + 3 * S // 4)[:3], (6.0, 20.0, 0.0))
    assert r.sample(3 * S)[:3] == (11.0, 0.0, 0.0)


def test_a_trajectory_wholly_in_the_past_is_refused_and_nothing_changes():
    r = ref_with(S, [(0, 0.0), (S, 1.0)])
    before = [r.sample(t) for t in (S, 3 * S // 2, 2 * S)]
    with pytest.raises(Refused) as exc:
        r.accept(JointTrajectory(S, [(0, 7.0), (S, 9.0)]), 5 * S)
    assert exc.value.reason == "trajectory ends in the past"
    assert [r.sample(t) for t in (S, 3 * S // 2, 2 * S)] == before


def test_a_single_point_at_its_own_stamp_is_exact_there():
    # the dense stream of stamped points (one per sample): each is exact at its stamp
    r = Reference()
    for k in range(5):
        t = 1000 + k * 400
        r.accept(JointTrajectory(t, [(0, float(k), 0.5 * k, 0.25 * k)]), t)
        assert r.sample(1000 + k * 400) == (float(k), 0.5 * k, 0.25 * k, AT_GOAL)


@pytest.mark.parametrize("points,reason", [
    ([], "no points"),
    ([(S, 1.0), (S, 2.0)], "points not in time order"),
    ([(2 * S, 1.0), (S, 2.0)], "points not in time order"),
    ([(0, math.nan)], "non-finite setpoint"),
    ([(0, 1.0, math.inf)], "non-finite setpoint"),
    ([(0, 1.0, 0.0, -math.inf)], "non-finite setpoint"),
    ([(-1, 1.0)], "negative time_from_start"),
])
def test_bad_trajectories_are_refused_with_a_reason(points, reason):
    with pytest.raises(Refused) as exc:
        JointTrajectory(S, points)
    assert exc.value.reason == reason


def test_a_segment_that_overflows_is_refused():
    r = ref_with(S, [(0, 0.0)])
    with pytest.raises(Refused) as exc:
        r.accept(JointTrajectory(S, [(0, 0.0, 0.0, 0.0), (1, 1e300, 0.0, 0.0)]), 0)
    assert exc.value.reason == "segment overflows"
    assert r.sample(2 * S) == (0.0, 0.0, 0.0, AT_GOAL)


def test_times_out_of_order_and_back_are_answered():
    r = ref_with(0, knots_of(Trajectory.paper()))
    a = r.sample(120_000_000)
    r.sample(500_000_000)
    assert r.sample(120_000_000) == a
    assert Point(1, 2.0) == (1, 2.0, None, None)
