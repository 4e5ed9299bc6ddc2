"""How the obstacles move: the built-in random walk, and plugins (``obstacle_motion`` in the
scenario names one; registered as services/methods.py registers planner methods).

An obstacle motion is a class built once per run from the scenario with

    start() -> tuple[Obstacle, ...]                        the obstacles at step 0
    advance(obstacles, next_step) -> tuple[Obstacle, ...]  the obstacles one dt later

(``ObstacleMotion`` in services/types.py). The world applies it; the clairvoyant reference
(services/planner/offline.py) rolls the same class forward, so it stays clairvoyant under a
plugged-in motion. The online planners and the safety filter predict every obstacle at its
published velocity, held constant. Registered as built-in (``BUILT_INS``), by an entry
point of the group ``ENTRY_POINT_GROUP`` or as ``obstacle_motion = "package.module:Class"``;
an optional class attribute ``description`` (one line). Draw randomness from the run's
seed (services/streams.py), never from the clock, so that a seed's run is the same every
time.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

from services import methods, streams
from services.types import Obstacle

ENTRY_POINT_GROUP = "mmwave_cosim.motions"


class RandomWalkMotion:
    """constant nominal velocity plus a seeded Gaussian random walk (the paper's)

        p^o_{k+1} = p^o_k + v^o dt + w_k,   w_k ~ N(0, sigma_o^2 I) per obstacle
    (docs/model.md: process noise, so deviations from the nominal line accumulate)."""

    def __init__(self, scenario):
        self.scenario = scenario

    def start(self) -> tuple[Obstacle, ...]:
        return tuple(Obstacle(id=i, x_m=o.position[0], y_m=o.position[1], vx_mps=o.velocity[0],
                              vy_mps=o.velocity[1], radius_m=o.radius_m)
                     for i, o in enumerate(self.scenario.obstacles))

    def advance(self, obstacles: tuple[Obstacle, ...], next_step: int) -> tuple[Obstacle, ...]:
        return tuple(self._move(o, next_step) for o in obstacles)

    def _move(self, o: Obstacle, next_step: int) -> Obstacle:
        sc = self.scenario
        std = sc.obstacles[o.id].noise_std_m
        nx, ny = (streams.stream(sc.seed, next_step, streams.OBSTACLE_NOISE, o.id).normal(0.0, std, 2)
                  if std > 0.0 else (0.0, 0.0))
        return Obstacle(id=o.id, x_m=o.x_m + o.vx_mps * sc.dt_s + float(nx),
                        y_m=o.y_m + o.vy_mps * sc.dt_s + float(ny),
                        vx_mps=o.vx_mps, vy_mps=o.vy_mps, radius_m=o.radius_m)


class UnknownMotion(methods.UnknownPlugin):
    what = "obstacle motion"


@dataclass(frozen=True, kw_only=True)
class MotionInfo(methods.PluginInfo):
    unknown = UnknownMotion


BUILT_INS = (MotionInfo(name="random_walk", target="services.world.motion:RandomWalkMotion",
                        description="constant nominal velocity plus a seeded Gaussian random "
                                    "walk (the paper's)"),)


def _plugin_info(name: str, target: str, source: str, package: str, version: str) -> MotionInfo:
    return methods.load_checked(MotionInfo(name=name, target=target, source=source,
                                           package=package, version=version),
                                ("start", "advance"))[0]


@functools.cache
def motions() -> dict[str, MotionInfo]:
    """Every registered obstacle motion by name: the built-in, then the entry points'."""
    return methods.add_entry_points({m.name: m for m in BUILT_INS}, ENTRY_POINT_GROUP,
                                    _plugin_info, [m.name for m in BUILT_INS])


def motion(name: str) -> MotionInfo:
    return methods.resolve(name, motions(), _plugin_info, UnknownMotion, "obstacle motions")


def problem(name: str) -> str | None:
    """Why ``name`` is not a usable obstacle_motion, or None (the scenario's check)."""
    return methods.problem_of(motion, name)


def record(name: str) -> dict:
    """What a run records of its obstacle motion (summary 'obstacle_motion_source')."""
    return motion(name).as_dict()   # a usable one has no error
