"""The intelligent driver model (IDM) with nuPlan's IDM-agent constants: one law for every IDM in simeval.

Used by the `lane-idm` baseline (predictors/lane.py) and by the reactive agents of nuScenes replay
(`simeval/NuScenesReplay-v0` with agents="idm"). Constants: nuPlan `idm_agents_observation.yaml`; law:
nuplan/planning/simulation/observation/idm/idm_policy.py (forward Euler at 0.1 s, speed >= 0).
"""
from __future__ import annotations

import math

IDM_MIN_GAP_M = 1.0  # [m] min_gap_to_lead_agent
IDM_HEADWAY_S = 1.5  # [s] headway_time
IDM_ACCEL_MAX_MPS2 = 1.0  # [m/s^2] accel_max
IDM_DECEL_MAX_MPS2 = 2.0  # [m/s^2] decel_max
IDM_EXPONENT = 4.0  # delta
IDM_DT_S = 0.1  # [s] integration step (nuPlan's simulation step)


def idm_acceleration_mps2(speed_mps: float, desired_mps: float, gap_m: float = math.inf,
                          lead_speed_mps: float = 0.0) -> float:
    """[m/s^2] IDM acceleration at `speed_mps` towards `desired_mps` behind a leader `gap_m` ahead (bumper to
    bumper; inf: free road) moving at `lead_speed_mps` along the same path; clipped to [-decel_max, accel_max]."""
    v = speed_mps
    free = 1.0 - (v / max(desired_mps, 1e-3)) ** IDM_EXPONENT
    interaction = 0.0
    if math.isfinite(gap_m):
        s_star = IDM_MIN_GAP_M + v * IDM_HEADWAY_S + v * (v - lead_speed_mps) / (2 * math.sqrt(IDM_ACCEL_MAX_MPS2 * IDM_DECEL_MAX_MPS2))
        interaction = (max(s_star, 0.0) / max(gap_m, IDM_MIN_GAP_M)) ** 2
    return float(min(max(IDM_ACCEL_MAX_MPS2 * (free - interaction), -IDM_DECEL_MAX_MPS2), IDM_ACCEL_MAX_MPS2))
