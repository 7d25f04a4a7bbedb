"""GA-DDPG losses in torch, with exactly the conventions of ``core.transforms``.

* action ``a = [dx, dy, dz, rx, ry, rz]`` (metres, radians), rotation ``R = Rx @ Ry @ Rz``,
  applied as ``T_new = T_cur @ pose_from_action(a)`` (= ``transforms.pose_from_delta``);
* goal ``g = [qw, qx, qy, qz, tx, ty, tz]``: unit quaternion (w, x, y, z) then translation,
  the grasp pose relative to the current hand frame (= ``transforms.make_pose(t, q)``);
* point matching (paper Eq. 2): mean over the 6 gripper keypoints
  (``transforms.GRIPPER_KEYPOINTS``) of the L1 norm of the keypoint difference
  (= ``transforms.point_matching_distance``), then mean over the batch.

All functions are batched over any leading dims and work in the input's dtype/device.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from core.transforms import GRIPPER_KEYPOINTS

_KEYPOINTS = torch.as_tensor(GRIPPER_KEYPOINTS, dtype=torch.float64)


def gripper_keypoints(like: Tensor) -> Tensor:
    """The 6 gripper keypoints ``(6, 3)`` in ``like``'s dtype and device."""
    return _KEYPOINTS.to(dtype=like.dtype, device=like.device)


# ----------------------------------------------------------------------------- poses


def rotation_from_euler_xyz(r: Tensor) -> Tensor:
    """``(..., 3)`` angles ``(rx, ry, rz)`` -> ``(..., 3, 3)`` with ``R = Rx @ Ry @ Rz``."""
    cx, cy, cz = torch.cos(r).unbind(-1)
    sx, sy, sz = torch.sin(r).unbind(-1)
    # Rx @ Ry @ Rz written out (matches transforms.rotation_from_euler_xyz)
    row0 = torch.stack([cy * cz, -cy * sz, sy], dim=-1)
    row1 = torch.stack([cx * sz + sx * sy * cz, cx * cz - sx * sy * sz, -sx * cy], dim=-1)
    row2 = torch.stack([sx * sz - cx * sy * cz, sx * cz + cx * sy * sz, cx * cy], dim=-1)
    return torch.stack([row0, row1, row2], dim=-2)


def rotation_from_quat(q: Tensor, eps: float = 1e-12) -> Tensor:
    """``(..., 4)`` quaternion (w, x, y, z), normalised here -> ``(..., 3, 3)``."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(eps)
    w, x, y, z = q.unbind(-1)
    row0 = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], dim=-1)
    row1 = torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], dim=-1)
    row2 = torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], dim=-1)
    return torch.stack([row0, row1, row2], dim=-2)


def make_pose(translation: Tensor, rotation: Tensor) -> Tensor:
    """``(..., 3)`` and ``(..., 3, 3)`` -> homogeneous ``(..., 4, 4)``."""
    top = torch.cat([rotation, translation.unsqueeze(-1)], dim=-1)  # (..., 3, 4)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def pose_from_action(a: Tensor) -> Tensor:
    """6-d delta action ``(..., 6)`` -> ``(..., 4, 4)`` (= ``transforms.pose_from_delta``)."""
    return make_pose(a[..., :3], rotation_from_euler_xyz(a[..., 3:6]))


def pose_from_goal(g: Tensor) -> Tensor:
    """7-d goal ``(..., 7)`` = ``[qw, qx, qy, qz, tx, ty, tz]`` -> ``(..., 4, 4)``
    (= ``transforms.make_pose(t, q)``; the quaternion is normalised here)."""
    return make_pose(g[..., 4:7], rotation_from_quat(g[..., 0:4]))


def transform_keypoints(T: Tensor, keypoints: Optional[Tensor] = None) -> Tensor:
    """``(..., 4, 4)`` -> keypoints in the parent frame ``(..., K, 3)``."""
    kp = gripper_keypoints(T) if keypoints is None else keypoints.to(T)
    return kp @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


# ----------------------------------------------------------------------------- losses


def _reduce(per_sample: Tensor, mask: Optional[Tensor], reduction: str) -> Tensor:
    if mask is not None:
        m = mask.to(per_sample.dtype).reshape(per_sample.shape)
        per_sample = per_sample * m
        if reduction == "mean":
            return per_sample.sum() / m.sum().clamp_min(1.0)
    if reduction == "mean":
        return per_sample.mean()
    if reduction == "sum":
        return per_sample.sum()
    if reduction == "none":
        return per_sample
    raise ValueError(f"reduction must be mean, sum or none, got {reduction!r}")


def point_matching_loss(
    T1: Tensor,
    T2: Tensor,
    keypoints: Optional[Tensor] = None,
    mask: Optional[Tensor] = None,
    reduction: str = "mean",
) -> Tensor:
    """Paper Eq. 2: ``1/|X_g| sum_x |T1(x) - T2(x)|_1`` per pose pair, reduced over the batch.

    T1, T2: ``(..., 4, 4)``. ``mask`` (leading dims, bool/0-1) selects the samples that have
    a label; with ``reduction="mean"`` the result is the mean over selected samples (0 if
    none). ``reduction="none"`` returns the per-pair distance ``(...)``.
    """
    d = (transform_keypoints(T1, keypoints) - transform_keypoints(T2, keypoints)).abs().sum(-1).mean(-1)
    return _reduce(d, mask, reduction)


def _as_pose(x: Tensor, kind: str) -> Tensor:
    if x.shape[-2:] == (4, 4):
        return x
    if kind == "action" and x.shape[-1] == 6:
        return pose_from_action(x)
    if kind == "goal" and x.shape[-1] == 7:
        return pose_from_goal(x)
    raise ValueError(f"expected a (...,4,4) pose or a {kind} vector, got {tuple(x.shape)}")


def bc_loss(action_pred: Tensor, action_expert: Tensor, mask: Optional[Tensor] = None) -> Tensor:
    """L_BC: point matching between predicted ``(B, 6)`` and expert action (``(B, 6)`` delta
    or ``(B, 4, 4)`` relative pose ``T_{t+1} T_t^-1`` expressed as the delta)."""
    return point_matching_loss(pose_from_action(action_pred), _as_pose(action_expert, "action"), mask=mask)


def goal_aux_loss(goal_pred: Tensor, goal_target: Tensor, mask: Optional[Tensor] = None) -> Tensor:
    """L_AUX: point matching between the predicted goal ``(B, 7)`` and the label (``(B, 7)``
    goal vector or ``(B, 4, 4)`` pose). ``mask`` e.g. successful episodes for hindsight goals."""
    return point_matching_loss(pose_from_goal(goal_pred), _as_pose(goal_target, "goal"), mask=mask)


def goal_set_loss(goal_pred: Tensor, goal_set: Tensor, set_mask: Tensor) -> Tensor:
    """L_AUX against the nearest of a set of right answers: per sample the point-matching
    distance from the predicted goal ``(B, 7)`` to the nearest valid pose of ``goal_set``
    ``(B, K, 7)`` (``set_mask`` ``(B, K)``), mean over the samples with a valid pose. With one
    valid pose per sample it is ``goal_aux_loss``."""
    d = point_matching_loss(pose_from_goal(goal_pred).unsqueeze(-3), pose_from_goal(goal_set), reduction="none")
    valid = set_mask.to(torch.bool)
    nearest = d.masked_fill(~valid, torch.inf).min(-1).values
    labelled = valid.any(-1)
    return _reduce(torch.where(labelled, nearest, torch.zeros_like(nearest)), labelled, "mean")


# ----------------------------------------------------------------------------- TD3 / DDPG


def target_policy_smoothing(
    next_action: Tensor,
    bound_scale: Tensor,
    noise_std: float = 0.2,
    noise_clip: float = 0.5,
    noise: Optional[Tensor] = None,
    generator: Optional[torch.Generator] = None,
) -> Tensor:
    """TD3 target action ``clip(pi'(s') + clip(eps, -c, c), -bound, bound)``.

    ``noise_std`` and ``noise_clip`` are fractions of the per-dimension bound
    ``bound_scale`` ``(6,)`` (TD3's 0.2 / 0.5 for actions in [-1, 1]). Pass ``noise``
    (standard-normal samples, shape of ``next_action``) to make it deterministic.
    """
    scale = bound_scale.to(next_action)
    if noise is None:
        noise = torch.randn(next_action.shape, generator=generator, dtype=next_action.dtype, device=next_action.device)
    eps = (noise * noise_std).clamp(-noise_clip, noise_clip) * scale
    return torch.maximum(torch.minimum(next_action + eps, scale), -scale)


def td3_target(
    reward: Tensor, done: Tensor, target_q1: Tensor, target_q2: Tensor, gamma: float = 0.95
) -> Tensor:
    """Bellman target ``y = r + gamma * (1 - done) * min(Q1'(s', a'), Q2'(s', a'))``.

    All inputs broadcast to ``(B, 1)`` or ``(B,)``; the result is detached.
    """
    with torch.no_grad():
        q = torch.minimum(target_q1, target_q2)
        return reward + gamma * (1.0 - done.to(q.dtype)) * q


def critic_loss(
    q1: Tensor,
    q2: Tensor,
    target: Tensor,
    goal1: Optional[Tensor] = None,
    goal2: Optional[Tensor] = None,
    goal_target: Optional[Tensor] = None,
    goal_mask: Optional[Tensor] = None,
    smooth_l1: bool = False,
) -> Tensor:
    """Paper Eq. 3 for both twins: ``0.5 (Q - y)^2`` (or smooth L1, as the code) + L_AUX."""
    target = target.detach().reshape(q1.shape)
    if smooth_l1:
        td = torch.nn.functional.smooth_l1_loss(q1, target) + torch.nn.functional.smooth_l1_loss(q2, target)
    else:
        td = 0.5 * ((q1 - target) ** 2).mean() + 0.5 * ((q2 - target) ** 2).mean()
    if goal_target is not None:
        for g in (goal1, goal2):
            if g is not None:
                td = td + goal_aux_loss(g, goal_target, goal_mask)
    return td


def actor_loss(
    action_pred: Tensor,
    q_of_pred: Optional[Tensor] = None,
    action_expert: Optional[Tensor] = None,
    expert_mask: Optional[Tensor] = None,
    goal_pred: Optional[Tensor] = None,
    goal_target: Optional[Tensor] = None,
    goal_mask: Optional[Tensor] = None,
    bc_weight: float = 0.2,
    q_mask: Optional[Tensor] = None,
) -> Tensor:
    """Paper Eq. 4: ``lambda L_BC + (1 - lambda) (-Q(s, a_theta)) + L_AUX``.

    Without ``q_of_pred`` this is pure BC (+ aux) with weight 1 on BC (DAgger/BC stage).
    ``expert_mask`` marks samples with an expert label (BC is skipped for the others);
    ``q_mask`` the samples the Q term averages over (all when None, none: no Q term).
    """
    total = action_pred.new_zeros(())
    if q_of_pred is None:
        if action_expert is not None:
            total = total + bc_loss(action_pred, action_expert, expert_mask)
    else:
        if action_expert is not None:
            total = total + bc_weight * bc_loss(action_pred, action_expert, expert_mask)
        total = total + (1.0 - bc_weight) * -_reduce(q_of_pred.reshape(-1), q_mask, "mean")
    if goal_pred is not None and goal_target is not None:
        total = total + goal_aux_loss(goal_pred, goal_target, goal_mask)
    return total
