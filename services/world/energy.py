"""Energy model of the paper (Sec. V-A; docs/model.md "Energy").

Motion (Pioneer 3-DX), with a_k = (v_k - v_{k-1})/dt and beta_k = (omega_k - omega_{k-1})/dt:

    E_motor = sum_k ( m max(v_k a_k, 0) + I max(omega_k beta_k, 0)
                      + 2 mu m g max(|v_k|, |b omega_k|) ) dt

Communication: E_comm = sum_k P_T,k dt with the realised channel (fading included).
The robot starts at rest: v_{-1} = omega_{-1} = 0.
"""

from __future__ import annotations

from typing import Sequence

from services.settings import RobotSettings


def motion_power_W(v: float, omega: float, v_prev: float, omega_prev: float,
                   robot: RobotSettings, dt: float) -> float:
    a = (v - v_prev) / dt
    beta = (omega - omega_prev) / dt
    m, inertia = robot.mass_kg, robot.inertia_kgm2
    rolling = 2.0 * robot.friction_mu * m * robot.gravity_mps2
    return (m * max(v * a, 0.0) + inertia * max(omega * beta, 0.0)
            + rolling * max(abs(v), abs(robot.half_axle_m * omega)))


def motion_energy_J(v: Sequence[float], omega: Sequence[float], robot: RobotSettings,
                    dt: float) -> float:
    total, v_prev, omega_prev = 0.0, 0.0, 0.0
    for vk, wk in zip(v, omega, strict=True):
        total += motion_power_W(vk, wk, v_prev, omega_prev, robot, dt) * dt
        v_prev, omega_prev = vk, wk
    return total


def comm_energy_J(tx_power_W: Sequence[float], dt: float) -> float:
    return sum(tx_power_W) * dt
