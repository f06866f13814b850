"""Every term of the seed's reward and termination, against hand-computed cases (numpy path).

The JAX env runs the very same function (`lanesim.rules.step` with xp=jnp); test_env checks
that the two namespaces agree.
"""

import math

import numpy as np
import pytest

from mjxlab_deploy.lanesim import rules
from mjxlab_deploy.lanesim.rules import LaneGeometry
from mjxlab_deploy.lanesim.track import FAR_BOX, Boxes


def straight_lane(n=40, length=100.0, width=400.0, with_intersection=False):
    """n boxes of `length` mm along +x, centred on y=0; optional intersection far away."""
    corners = np.array([[[i * length, -width / 2], [(i + 1) * length, -width / 2], [(i + 1) * length, width / 2], [i * length, width / 2]] for i in range(n)])
    inter = np.array([[5000, -200], [5400, -200], [5400, 200], [5000, 200]], float) if with_intersection else FAR_BOX
    return LaneGeometry.stack([Boxes(corners, inter, with_intersection)]).select(np, 0)


def run(geo, positions, yaws=None, steer=0.0, limit=90.0, spawn=0, max_steps=3000, rs=None, stall_limit_steps=0):
    """Step the rules along a list of (x, y) points; returns the list of (reward, done, info)."""
    rs = rs or rules.rule_state(np, spawn, positions[0][0], positions[0][1], geo.num_boxes)
    out = []
    for k, (x, y) in enumerate(positions[1:]):
        yaw = 0.0 if yaws is None else yaws[k]
        rs, r, d, info = rules.step(np, rs, geo, np.float32(x), np.float32(y), np.float32(yaw), np.float32(steer), np.float32(limit), max_steps,
                                      stall_limit_steps)
        out.append((float(r), bool(d), info))
    return out, rs


def test_shaping_is_0p6_on_the_centre_line_aligned():
    geo = straight_lane()
    (r, done, _), = run(geo, [(50, 0), (60, 0)])[0]
    assert not done
    # in box 0 (visited spawn box): only shaping, steering cost 0
    assert r == pytest.approx(0.60, abs=1e-6)


def test_shaping_lateral_and_heading_terms():
    geo = straight_lane()
    d, dpsi = 100.0, 15.0
    (r, _, _), = run(geo, [(50, d), (60, d)], yaws=[dpsi])[0]
    assert r == pytest.approx(0.60 * math.exp(-0.0035 * d) / (1 + (dpsi / 15.0) ** 2), rel=1e-5)
    # the seed's heading factor: 0.5 at 15 degrees of error
    (r_aligned, _, _), = run(geo, [(50, d), (60, d)])[0]
    assert r / r_aligned == pytest.approx(0.5, rel=1e-5)


def test_steering_cost_is_quadratic_in_the_normalised_command():
    geo = straight_lane()
    (r0, _, _), = run(geo, [(50, 0), (60, 0)], steer=0.0)[0]
    (r1, _, _), = run(geo, [(50, 0), (60, 0)], steer=45.0, limit=90.0)[0]
    assert r0 - r1 == pytest.approx(0.03 * 0.5**2, abs=1e-6)


def test_next_box_gives_5_and_every_20th_box_100_more():
    geo = straight_lane(n=40)
    # drive from box 0 through box 20: x = 50, 150, ..., 2050
    path = [(50 + 100 * k, 0) for k in range(21)]
    out, rs = run(geo, path)
    shaping = 0.60
    rewards = [r for r, _, _ in out]
    assert rewards[0] == pytest.approx(5 + shaping, abs=1e-5)  # entered box 1, visited = 2
    # visited count reaches 20 on entering box 19 (spawn box counts as visited)
    assert rewards[18] == pytest.approx(5 + 100 + shaping, abs=1e-5)
    assert rewards[19] == pytest.approx(5 + shaping, abs=1e-5)
    assert int(rs["n_visited"]) == 21


def test_out_of_order_box_costs_2_per_step_and_visited_boxes_cost_nothing():
    geo = straight_lane()
    out, _ = run(geo, [(50, 0), (350, 0), (360, 0)])  # skip boxes 1-2, land in unvisited box 3
    # -2 plus the shaping term (on the line through the target segment: d = 0, aligned: 0.6)
    assert [r for r, _, _ in out] == pytest.approx([-1.4, -1.4], abs=1e-6)
    back, _ = run(geo, [(150, 0), (250, 0), (150, 0)], spawn=1)
    # returning to the already visited box 1 costs nothing: shaping only (on the segment line, aligned)
    assert back[1][0] == pytest.approx(0.6, abs=1e-6)


def test_outside_every_box_costs_1_and_terminates_after_15_steps():
    geo = straight_lane()
    path = [(50, 0)] + [(50 + k * 10, 1000) for k in range(1, 16)]
    out, _ = run(geo, path)
    assert all(r == pytest.approx(-1.0) for r, _, _ in out)
    assert [d for _, d, _ in out] == [False] * 14 + [True]
    assert out[-1][2]["departed"]


def test_stuck_for_8_steps_costs_3_25_and_terminates():
    geo = straight_lane()
    out, _ = run(geo, [(50, 0)] + [(50 + k, 0) for k in range(1, 11)])  # 1 mm per step
    dones = [d for _, d, _ in out]
    # as in the seed, the first step only records the position; 8 small moves after it are stuck
    assert dones.index(True) == 8
    assert out[8][0] == pytest.approx(-3.25)
    assert out[8][2]["stuck"]


def test_no_progress_penalty_every_20_steps():
    geo = straight_lane()
    path = [(20, 0)] + [(20 + (k % 2) * 5, 0) for k in range(1, 45)]  # wiggle inside box 0, never stuck
    out, _ = run(geo, path)
    penalties = [k for k, (r, _, _) in enumerate(out) if r < 0]
    assert penalties == [20, 40]
    assert out[20][0] == pytest.approx(0.6 - 1.0, abs=1e-6)


def test_lap_completes_with_1000_and_done():
    geo = straight_lane(n=5)
    out, _ = run(geo, [(50, 0), (150, 0), (250, 0), (350, 0), (450, 0)])
    r, done, info = out[-1]
    assert done and info["lap_complete"] and info["progress"] == pytest.approx(1.0)
    # +5 for box 4, +1000 for the lap, shaping against the wrap-around segment box 4 -> box 0 (180 deg off)
    assert r == pytest.approx(5 + 1000 + 0.6 / (1 + (180 / 15) ** 2), abs=1e-3)


def test_step_cap_ends_the_episode():
    geo = straight_lane()
    path = [(50, 0)] + [(50 + 3.5 * k, 0) for k in range(1, 6)]
    out, _ = run(geo, path, max_steps=5)
    assert [d for _, d, _ in out] == [False] * 4 + [True]
    assert out[-1][2]["truncated"]


def test_intersection_is_unsigned():
    geo = straight_lane(n=40, with_intersection=True)
    rs = rules.rule_state(np, 10, 1050, 0, geo.num_boxes)
    out, rs2 = run(geo, [(1050, 0), (5100, 0), (5110, 0)], rs=rs)
    for r, done, info in out:
        assert not done and info["in_intersection"] and not info["outside"]
        assert r == pytest.approx(0.6, abs=1e-6)  # neither +5 nor -2 nor -1: shaping only
    assert int(rs2["n_visited"]) == int(rs["n_visited"]) and int(rs2["next_idx"]) == int(rs["next_idx"])


def test_stall_rule_is_off_by_default_and_ends_a_loop_round_visited_boxes():
    geo = straight_lane()
    # forward from box 0 to box 5 (entered at step 45, x = 510), then back and forth over visited boxes 2-5:
    # no -2, never stuck, never outside, so under the seed's rules only the step cap ends that
    ahead = [(50 + 10 * k, 0) for k in range(50)]
    loop = [(550 - 10 * (k % 30) if (k // 30) % 2 == 0 else 250 + 10 * (k % 30), 0) for k in range(120)]
    seed_rules, _ = run(geo, ahead + loop)
    assert not any(d for _, d, _ in seed_rules)
    assert min(r for r, _, _ in seed_rules[50:]) > -1.0  # nothing worse than the no-progress -1
    stalled, _ = run(geo, ahead + loop, stall_limit_steps=50)
    dones = [d for _, d, _ in stalled]
    assert dones.index(True) == 45 + 50
    info = stalled[95][2]
    assert info["stalled"] and not (info["truncated"] or info["departed"] or info["stuck"])
    # a new box restarts the count: 4 mm per step is a new 100 mm box every 25 steps
    out, _ = run(geo, [(50 + 4 * k, 0) for k in range(300)], stall_limit_steps=30)
    assert not any(d for _, d, _ in out)
