"""World core and energy model against hand-computed values."""

import math

import pytest

from services.settings import RobotSettings
from services.types import Command
from services.world.core import WorldCore
from services.world.energy import motion_energy_J
from services import streams
from tests import helpers


def _scenario(**buffer):
    return helpers.scenario(
        (1.0, 2.0, 0.0), (9.0, 9.0),
        buffer={"initial_Mb": 400.0, "max_Mb": 700.0, "psi_Mbps": 500.0, **buffer},
        obstacles=[{"position": [5.0, 5.0], "velocity": [0.1, -0.2], "noise_std_m": 0.0},
                   {"position": [3.0, 3.0], "velocity": [0.0, 0.0], "noise_std_m": 0.05}])


def test_unicycle_step():
    world = WorldCore(_scenario())
    s0 = world.initial_state()
    assert s0.last_command == Command(0.0, 0.0, 500.0)  # R_prev = psi (docs/model.md)
    s1 = world.advance(s0, Command(1.0, 0.5, 0.0), 500.0)
    assert (s1.pose.x_m, s1.pose.y_m, s1.pose.theta_rad) == pytest.approx((1.1, 2.0, 0.05))
    s2 = world.advance(s1, Command(1.0, 0.0, 0.0), 500.0)
    assert s2.pose.x_m == pytest.approx(1.1 + 0.1 * math.cos(0.05))
    assert s2.pose.y_m == pytest.approx(2.0 + 0.1 * math.sin(0.05))
    assert s2.step == 2 and s2.t_s == pytest.approx(0.2)


def test_buffer_fills_and_counts_loss_on_overflow():
    world = WorldCore(_scenario())
    s = world.initial_state()
    # Send nothing: +50 Mb per step; 400 -> 700 after 6 steps, then 50 Mb lost per step.
    for _ in range(8):
        s = world.advance(s, Command(0.0, 0.0, 0.0), 0.0)
    assert s.buffer_Mb == pytest.approx(700.0)
    assert s.lost_Mb == pytest.approx(100.0)
    s = world.advance(s, Command(0.0, 0.0, 1200.0), 1200.0)
    assert s.buffer_Mb == pytest.approx(630.0)
    assert s.sent_Mb == pytest.approx(120.0)


def test_obstacles_move_linearly_with_seeded_noise():
    world = WorldCore(_scenario())
    s1 = world.advance(world.initial_state(), Command(0, 0, 0), 0)
    noiseless, noisy = s1.obstacles
    assert (noiseless.x_m, noiseless.y_m) == pytest.approx((5.01, 4.98))
    # The noise of step 1 is the draw of stream (seed, 1, OBSTACLE_NOISE, obstacle 1).
    dx, dy = streams.stream(1, 1, streams.OBSTACLE_NOISE, 1).normal(0.0, 0.05, 2)
    assert (noisy.x_m, noisy.y_m) == (3.0 + dx, 3.0 + dy) and abs(dx) + abs(dy) > 0
    again = WorldCore(_scenario()).advance(WorldCore(_scenario()).initial_state(), Command(1, 0, 0), 9)
    assert again.obstacles == s1.obstacles  # the robot's input never shifts a draw


def test_motion_energy_hand_computed():
    robot = RobotSettings(start=(0, 0, 0), goal=(1, 1))
    dt = 0.1
    # Step 0: v 0 -> 1 (a = 10): m v a = 90 W; rolling 2 mu m g |v| = 14.48 W
    # Step 1: v = 1 constant: rolling only; omega 0.5 with beta 5: I w b = 0.405 W,
    #         max(|v|, |b w|) = 1.
    # Step 2: v = 0 (decelerating: no regeneration), omega 0.5: rolling on b w = 0.0925.
    e = motion_energy_J([1.0, 1.0, 0.0], [0.0, 0.5, 0.5], robot, dt)
    rolling = 2 * 0.082 * 9 * 9.81
    expected = (90 + rolling) * dt + (0.162 * 0.5 * 5 + rolling) * dt + rolling * 0.185 * 0.5 * dt
    assert e == pytest.approx(expected)
    # 11 m straight at 1 m/s: ~160 J of rolling (docs/model.md) plus m v a dt = 9 J to start.
    assert motion_energy_J([1.0] * 110, [0.0] * 110, robot, dt) == pytest.approx(rolling * 11 + 9.0)


def test_inputs_beyond_the_robots_and_radios_limits_are_clamped_and_named():
    sc = helpers.scenario()
    core = WorldCore(sc)
    state = core.initial_state()          # at rest, R_prev = psi, buffer L0 = 400 Mb
    rb, dt = sc.robot, sc.dt_s
    # Genuine: within the bounds (to 1e-6) passes bit for bit.
    cmd = Command(rb.accel_max_mps2 * dt, 0.2, 500.0)
    assert core.limit(state, cmd, 450.0) == (cmd, 450.0, [])
    # Spoofed: 100 m/s from rest, 50 rad/s, 1e7 Mbps sent.
    limited, rate, clamped = core.limit(state, Command(100.0, -50.0, 1e7), 1e7)
    assert clamped == ["v", "omega", "rate_sent"]
    assert limited.v_mps == pytest.approx(rb.accel_max_mps2 * dt)
    assert limited.omega_radps == pytest.approx(max(-rb.omega_max_radps, -rb.alpha_max_radps2 * dt))
    assert rate == pytest.approx(min(sc.channel.rate_max_Mbps, (400.0 + 500.0 * dt) / dt))
    moved = core.advance(state, limited, rate)
    assert math.hypot(moved.pose.x_m - state.pose.x_m, moved.pose.y_m - state.pose.y_m) <= 0.1 * dt + 1e-12


def test_the_world_service_counts_its_clamps_with_the_rejections():
    from services import protocol as p
    from services.component import Scheduler
    from services.world.component import WorldComponent
    sc = helpers.scenario()
    scheduler = Scheduler(WorldComponent(sc))
    scheduler.offer(p.TICK, p.make(p.TICK, 0, 0.0, {}))
    scheduler.offer(p.SAFETY_COMMAND, p.make(p.SAFETY_COMMAND, 0, 0.0, {
        "v_mps": 100.0, "omega_radps": 0.0, "rate_Mbps": 500.0, "intervened": False,
        "feasible": True, "nominal_source": "planner", "min_barrier_m2": 1.0}))
    scheduler.offer(p.CHANNEL_TX, p.make(p.CHANNEL_TX, 0, 0.0, {
        "rate_cmd_Mbps": 500.0, "rate_sent_Mbps": 500.0, "tx_power_W": 0.0,
        "power_violation": False, "rate_max_power_Mbps": 1e3}))
    out = dict(scheduler.offer(p.TICK, p.make(p.TICK, 1, 0.1, {})))
    assert out[p.WORLD_STATE]["last_command"]["v_mps"] == pytest.approx(sc.robot.accel_max_mps2 * 0.1)
    stats = out[p.bus_stats("world")]
    assert stats["rejected_by_topic"] == [["safety/command v clamped", 1]]
    assert stats["rejected_total"] == 1
