"""Speed and separation monitoring after ISO/TS 15066 (terms and defaults: docs/safety.md).

Protective separation distance, constant speeds:

    S_p = v_h (T_r + T_s) + v_r T_r + B + C + Z_d + Z_r

``v_h`` follows ISO 13855 when the human's speed is not measured: compute S_p with
2.0 m/s; if that is at most 0.5 m, use it; otherwise recompute with 1.6 m/s and use at
least 0.5 m. A measured speed replaces both. ``B`` defaults to ``v_r T_s / 2`` (a constant
deceleration from ``v_r`` to rest during ``T_s``) and can be fixed in the config.

Speed scaling against the minimum distance ``d`` between robot and hand points:
- ``d >= S_p + ramp_m``: 1 (full profile speed);
- ``S_p <= d < S_p + ramp_m``: linear from ``min_scale`` at S_p up to 1;
- ``d < S_p``: slow to the speed ``v`` whose own S_p is ``d`` (no faster than ``min_scale``, so
  the speed never rises as the hand gets nearer); 0, a protective stop, once even standing
  still is too near (``d`` at most S_p at ``v_r`` = 0). In the final approach to the object
  ``final_approach_scale`` is allowed instead, down to ``contact_distance_m`` (predicted contact);
- ``d < contact_distance_m`` or ``d`` non-finite (NaN): 0, protective stop.
No hand points (``d`` = +inf) means nothing to separate from: 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class SeparationConfig:
    """Every term of the formula and of the speed ramp, with its default's reason.

    - ``v_h_mps`` 1.6 / ``v_h_near_mps`` 2.0 below ``near_distance_m`` 0.5: ISO 13855 defaults.
    - ``reaction_time_s`` (T_r) 0.10: camera frame (33 ms) + perception + policy + safety +
      one control cycle; matches the perception watchdog's order (150 ms stale).
    - ``stopping_time_s`` (T_s) 0.15: jerk-limited stop from HRI speed (<= 0.5 m/s) within
      the Panda's Cartesian limits takes well under this; keep slack for the real controller.
    - ``braking_distance_m`` (B) None -> v_r T_s / 2.
    - ``intrusion_distance_m`` (C) 0.03: fingers the depth camera misses (thin, occluded).
    - ``sensor_uncertainty_m`` (Z_d) 0.02: depth noise and segmentation error at ~1 m.
    - ``robot_uncertainty_m`` (Z_r) 0.01: robot surface points come from coarse geometry.
    - ``ramp_m`` 0.15, ``min_scale`` 0.5: slow down over 15 cm before S_p to half speed. In
      a handover the gripper must come within a few cm of the hand: a longer, deeper ramp
      (30 cm, 20 %) slowed every approach from its start and doubled the time to handover.
    - ``final_approach_scale`` 0.5, ``contact_distance_m`` 0.02: the on-purpose approach to
      the held object at half the profile's joint speed (no faster than ``min_scale``, so the
      speed never rises as the hand gets nearer), under the profile's Cartesian cap; stop
      when within 2 cm of any hand point.
    """

    v_h_mps: float = 1.6
    v_h_near_mps: float = 2.0
    near_distance_m: float = 0.5
    reaction_time_s: float = 0.10
    stopping_time_s: float = 0.15
    braking_distance_m: float | None = None
    intrusion_distance_m: float = 0.03
    sensor_uncertainty_m: float = 0.02
    robot_uncertainty_m: float = 0.01
    ramp_m: float = 0.15
    min_scale: float = 0.5
    final_approach_scale: float = 0.5
    contact_distance_m: float = 0.02

    def __post_init__(self):
        for name, value in vars(self).items():
            if value is not None and (not math.isfinite(value) or value < 0):
                raise ValueError(f"{name} must be finite and >= 0")
        if not (0 <= self.final_approach_scale <= 1 and 0 <= self.min_scale <= 1):
            raise ValueError("scales must lie in [0, 1]")


DEFAULT_SEPARATION = SeparationConfig()


def _sp(v_h: float, v_r: float, c: SeparationConfig) -> float:
    b = v_r * c.stopping_time_s / 2 if c.braking_distance_m is None else c.braking_distance_m
    return (v_h * (c.reaction_time_s + c.stopping_time_s) + v_r * c.reaction_time_s + b
            + c.intrusion_distance_m + c.sensor_uncertainty_m + c.robot_uncertainty_m)


def _metres_per_robot_speed(c: SeparationConfig) -> float:
    """dS_p / dv_r: the reaction time, and half the stopping time while B follows v_r."""
    return c.reaction_time_s + (c.stopping_time_s / 2 if c.braking_distance_m is None else 0.0)


def protective_distance(v_robot_toward_human: float, cfg: SeparationConfig = DEFAULT_SEPARATION,
                        human_speed_mps: float | None = None) -> float:
    """S_p in metres. ``v_robot_toward_human`` below 0 (moving away) counts as 0."""
    v_r = max(0.0, float(v_robot_toward_human))
    if not math.isfinite(v_r):
        return math.inf
    if human_speed_mps is not None:
        return _sp(max(0.0, float(human_speed_mps)), v_r, cfg)
    near = _sp(cfg.v_h_near_mps, v_r, cfg)
    if near <= cfg.near_distance_m:
        return near
    return max(_sp(cfg.v_h_mps, v_r, cfg), cfg.near_distance_m)


@dataclass(frozen=True)
class SeparationDecision:
    scale: float
    protective_stop: bool
    protective_distance_m: float
    # None, "slow", "slow_to_separation", "final_approach", "protective_stop", "contact", "no_distance"
    reason: str | None


def separation_decision(min_distance_m: float, v_robot: float,
                        cfg: SeparationConfig = DEFAULT_SEPARATION,
                        final_approach: bool = False,
                        human_speed_mps: float | None = None) -> SeparationDecision:
    d = float(min_distance_m)
    s_p = protective_distance(v_robot, cfg, human_speed_mps)
    if math.isnan(d):
        return SeparationDecision(0.0, True, s_p, "no_distance")
    if d < cfg.contact_distance_m:
        return SeparationDecision(0.0, True, s_p, "contact")
    if d < s_p:
        if final_approach:
            return SeparationDecision(cfg.final_approach_scale, False, s_p, "final_approach")
        v_r = max(0.0, float(v_robot))
        at_rest = protective_distance(0.0, cfg, human_speed_mps)
        if d <= at_rest:  # (so v_r > 0 below)
            return SeparationDecision(0.0, True, s_p, "protective_stop")
        v_allowed = (d - at_rest) / _metres_per_robot_speed(cfg)
        return SeparationDecision(min(cfg.min_scale, v_allowed / v_r), False, s_p, "slow_to_separation")
    if cfg.ramp_m <= 0 or d >= s_p + cfg.ramp_m:
        return SeparationDecision(1.0, False, s_p, None)
    frac = (d - s_p) / cfg.ramp_m
    return SeparationDecision(cfg.min_scale + (1.0 - cfg.min_scale) * frac, False, s_p, "slow")


def speed_scale(min_distance_m: float, v_robot: float, cfg: SeparationConfig = DEFAULT_SEPARATION,
                final_approach: bool = False, human_speed_mps: float | None = None) -> float:
    """Speed scale in [0, 1]; 0 is a protective stop (see the module docstring)."""
    return separation_decision(min_distance_m, v_robot, cfg, final_approach, human_speed_mps).scale


def min_distance(robot_points, hand_points) -> float:
    """Smallest Euclidean distance between two (N, 3) point sets; +inf if either is empty,
    NaN if any point is non-finite (which the ramp treats as a protective stop)."""
    r = np.asarray(robot_points, dtype=np.float64).reshape(-1, 3)
    h = np.asarray(hand_points, dtype=np.float64).reshape(-1, 3)
    if len(r) == 0 or len(h) == 0:
        return math.inf
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(h))):
        return math.nan
    small, big = (r, h) if len(r) <= len(h) else (h, r)
    dist, _ = cKDTree(big).query(small, k=1)
    return float(np.min(dist))


def approach_speed(robot_point, robot_velocity, hand_point) -> float:
    """Component of the robot point's velocity toward the hand point (m/s, >= 0)."""
    p = np.asarray(robot_point, float)
    v = np.asarray(robot_velocity, float)
    u = np.asarray(hand_point, float) - p
    n = np.linalg.norm(u)
    if n == 0:
        return float(np.linalg.norm(v))
    return max(0.0, float(v @ u / n))
