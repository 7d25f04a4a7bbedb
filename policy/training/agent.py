"""The learner's networks and their updates: BC (+ goal auxiliary) and TD3 with the goal
auxiliary losses on actor and critic (paper Eqs. 3 and 4)."""

from __future__ import annotations

import contextlib
import copy

import numpy as np
import torch
from torch import nn

from policy.gaddpg import GADDPGConfig, build_actor, build_critic, network_inputs
from policy.pointnet import sample_groups
from policy.training.config import OptimConfig
from policy.training.losses import (
    actor_loss,
    bc_loss,
    critic_loss,
    goal_aux_loss,
    goal_set_loss,
    target_policy_smoothing,
    td3_target,
)
from policy.training.stored_groups import groups_of, has_groups


def _optimizer(module: nn.Module, optim: OptimConfig) -> torch.optim.Adam:
    trunk = [p for n, p in module.named_parameters() if ".trunk." in f".{n}"]
    rest = [p for n, p in module.named_parameters() if ".trunk." not in f".{n}"]
    return torch.optim.Adam([{"params": trunk, "lr": optim.lr_trunk, "base_lr": optim.lr_trunk},
                             {"params": rest, "lr": optim.lr, "base_lr": optim.lr}])


@torch.no_grad()
def _polyak(target: nn.Module, source: nn.Module, tau: float) -> None:
    for t, s in zip(target.parameters(), source.parameters()):
        t.lerp_(s, tau)
    for t, s in zip(target.buffers(), source.buffers()):  # normalisation statistics
        t.copy_(s)


@contextlib.contextmanager
def _running_statistics_kept(module: nn.Module):
    """Train-mode passes of ``module`` normalise by their batch and leave its BatchNorm running
    statistics as they were (momentum 0 for the while, the batch count put back)."""
    norms = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    kept = [(m.momentum, m.num_batches_tracked.clone()) for m in norms]
    for m in norms:
        m.momentum = 0.0
    try:
        yield
    finally:
        for m, (momentum, count) in zip(norms, kept):
            m.momentum = momentum
            m.num_batches_tracked.copy_(count)


class Agent:
    def __init__(self, policy: GADDPGConfig, optim: OptimConfig, device: torch.device):
        self.policy, self.optim, self.device = policy, optim, device
        self.actor = build_actor(policy).to(device)
        self.critic = build_critic(policy).to(device)
        self.actor_target = copy.deepcopy(self.actor).eval()
        self.actor_average = copy.deepcopy(self.actor).eval() if optim.actor_average > 0 else None
        self.critic_target = copy.deepcopy(self.critic).eval()
        self.actor_opt = _optimizer(self.actor, optim)
        self.critic_opt = _optimizer(self.critic, optim)
        self.updates = 0  # of the actor's schedule: every BC and TD3 update
        self.critic_updates = 0  # TD3 updates
        self.scale = policy.network.bounds.scale(device=device)
        # (network, its point trunks): pairs, not a dict by id, so that a deep copy keeps them
        self._trunks = [(net, [m for name, m in net.named_modules() if name.rsplit(".", 1)[-1] == "trunk"])
                        for net in (self.actor, self.critic)]

    @property
    def acting_actor(self) -> nn.Module:
        """The actor that rolls out and is saved: the weight average when there is one."""
        return self.actor_average if self.actor_average is not None else self.actor

    def _actor_step(self, loss: torch.Tensor) -> None:
        self._step(self.actor_opt, loss)
        if self.actor_average is not None:
            _polyak(self.actor_average, self.actor, 1.0 - self.optim.actor_average)

    @torch.no_grad()
    def refresh_statistics(self, batches: list[dict[str, np.ndarray]]) -> None:
        """Recompute the acting actor's BatchNorm statistics on ``batches``, an equal-weight
        average (as SWA's ``update_bn``). Training leaves running averages with momentum 0.1,
        about its last ten batches, and an eval-mode actor acts by them: a weight average has
        none that fit its weights at all. Draws nothing from torch's random stream (sampling
        and grouping are deterministic); updates in train mode read batch statistics only, so
        training goes on as it would."""
        actor = self.acting_actor
        norms = [m for m in actor.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        if not batches or not norms:
            return
        momenta = [m.momentum for m in norms]
        for m in norms:
            m.reset_running_stats()
            m.momentum = None  # a cumulative average over the batches
        actor.train()
        for batch in batches:
            self._act(actor, self.tensors(batch, with_next=False))
        for m, momentum in zip(norms, momenta):
            m.momentum = momentum
        actor.eval()

    # ------------------------------------------------------------------ plumbing

    def _autocast(self):
        if not self.optim.bf16:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    def tensors(self, batch: dict[str, np.ndarray], with_next: bool) -> dict[str, torch.Tensor]:
        f = self.policy.features
        out = {}
        for prefix in ("", "next_") if with_next else ("",):
            points, channels, remaining = network_inputs(
                batch[prefix + "points"], batch[prefix + "labels"], batch[prefix + "remaining"], f, self.device)
            out[prefix + "points"], out[prefix + "channels"], out[prefix + "remaining"] = points, channels, remaining
            # sampling and grouping depend on the points only: once per state (a replay buffer's
            # batch carries them) or once per batch for every network
            out[prefix + "groups"] = (groups_of(batch, prefix, self.device) if has_groups(batch, prefix)
                                      else sample_groups(points, self.policy.network.trunk))
        for k in ("action", "expert_action", "goal", "goal_candidates", "reward"):
            out[k] = torch.as_tensor(batch[k], dtype=torch.float32, device=self.device)
        for k in ("has_expert", "has_goal", "goal_candidates_mask", "done", "success", "demonstration"):
            if k in batch:  # the last two: a replay batch's and a mixed batch's flags (made-up batches may lack them)
                out[k] = torch.as_tensor(batch[k], dtype=torch.bool, device=self.device)
        return out

    def _set_lr(self) -> float:
        """Step decay of each network's rates by its own updates so far: the actor's count from
        the first BC update, the critic's from the first TD3 update (it learns from then on)."""
        factors = []
        for opt, updates in ((self.actor_opt, self.updates), (self.critic_opt, self.critic_updates)):
            factors.append(self.optim.lr_decay ** (updates // self.optim.lr_decay_every))
            for group in opt.param_groups:
                group["lr"] = group["base_lr"] * factors[-1]
        return self.optim.lr * factors[0]

    def _goal_loss(self, goal: torch.Tensor, b) -> torch.Tensor:
        """A goal head's auxiliary loss against the configured label (OptimConfig.goal_loss)."""
        if self.optim.goal_loss == "set":
            has_goal = b["has_goal"].unsqueeze(-1)
            return goal_set_loss(goal, torch.cat([b["goal"].unsqueeze(-2), b["goal_candidates"]], -2),
                                 torch.cat([has_goal, b["goal_candidates_mask"] & has_goal], -1))
        return goal_aux_loss(goal, b["goal"], b["has_goal"])

    def _act(self, net: nn.Module, b, prefix: str = ""):
        with self._autocast():
            action, goal = net(b[prefix + "points"], b[prefix + "channels"], b[prefix + "remaining"],
                               groups=b[prefix + "groups"])
        return action.float(), goal.float()

    def _encode(self, net: nn.Module, b, action: torch.Tensor, prefix: str = "") -> torch.Tensor:
        with self._autocast():
            return net.encode(b[prefix + "points"], b[prefix + "channels"], action, groups=b[prefix + "groups"])

    def _heads(self, net: nn.Module, encoded: torch.Tensor, action: torch.Tensor, b, prefix: str = ""):
        with self._autocast():
            out = net.heads(encoded, action, b[prefix + "remaining"])
        return [x.float() for x in out]

    @staticmethod
    def _step(opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    # ------------------------------------------------------------------ updates

    def bc_update(self, batch: dict[str, np.ndarray]) -> dict[str, float]:
        """Behaviour cloning on expert labels, plus the actor's goal auxiliary loss if enabled."""
        lr = self._set_lr()
        b = self.tensors(batch, with_next=False)
        self._train_mode(freeze_trunks=False, critic=False)
        action, goal = self._act(self.actor, b)
        bc = bc_loss(action, b["expert_action"], b["has_expert"])
        aux = self._goal_loss(goal, b)
        self._actor_step(bc + aux if self.optim.goal_aux else bc)
        self.updates += 1
        return {"bc_loss": bc.item(), "goal_loss": aux.item(), "lr": lr}

    @torch.no_grad()
    def heldout_bc_loss(self, steps: dict[str, np.ndarray], chunk: int = 128) -> float | None:
        """The acting actor's BC loss (eval mode, no update) on expert-labelled ``steps`` it has not
        trained on: set against the training batches' loss it tells fitting the buffers from
        acting well in new states. None when no step has a label. Draws nothing from torch's
        random stream (eval mode, deterministic sampling), so training runs the same with it."""
        labelled = np.flatnonzero(steps["has_expert"])
        if not len(labelled):
            return None
        actor = self.acting_actor.eval()
        total = 0.0
        for start in range(0, len(labelled), chunk):
            idx = labelled[start:start + chunk]
            b = self.tensors({k: v[idx] for k, v in steps.items()}, with_next=False)
            action, _ = self._act(actor, b)
            total += bc_loss(action, b["expert_action"]).item() * len(idx)
        return total / len(labelled)

    @torch.no_grad()
    def sync_targets(self) -> None:
        """Targets become copies of the networks (TD3 starts from the actor that BC and DAgger
        trained, not from the initial one its target would otherwise still hold)."""
        for target, source in ((self.actor_target, self.actor), (self.critic_target, self.critic)):
            target.load_state_dict(source.state_dict())

    def _train_mode(self, freeze_trunks: bool, critic: bool = True) -> None:
        """The actor (and the critic unless not ``critic``) in training mode; with
        ``freeze_trunks`` their point trunks keep their weights and normalisation statistics
        (hindsight fine-tuning tunes the heads). BC leaves the critic out: it never runs it, and
        setting a network's modes costs time on every update."""
        for net, trunks in self._trunks[: 2 if critic else 1]:
            net.train()
            for trunk in trunks:
                if freeze_trunks:
                    trunk.eval()
                trunk.requires_grad_(not freeze_trunks)

    def td3_update(self, batch: dict[str, np.ndarray], use_q: bool = True, freeze_trunks: bool = False,
                   report_q: bool = False) -> dict[str, float]:
        """One critic update; every ``policy_delay`` updates an actor update (``-Q`` only when
        ``use_q``: while the critic warms up the actor keeps to BC) and the target updates. With
        ``report_q`` an actor update also reports Q1 of the expert's and of the actor's actions."""
        o = self.optim
        lr = self._set_lr()
        b = self.tensors(batch, with_next=True)
        self._train_mode(freeze_trunks)
        with torch.no_grad():
            next_action, _ = self._act(self.actor_target, b, "next_")
            next_action = target_policy_smoothing(next_action, self.scale, o.target_noise, o.target_noise_clip)
            encoded_next = self._encode(self.critic_target, b, next_action, "next_")
            tq1, tq2, _ = self._heads(self.critic_target, encoded_next, next_action, b, "next_")
            y = td3_target(b["reward"].unsqueeze(-1), b["done"].unsqueeze(-1), tq1, tq2, o.gamma)
        encoded = self._encode(self.critic, b, b["action"])
        q1, q2, critic_goal = self._heads(self.critic, encoded, b["action"], b)
        lc = critic_loss(q1, q2, y, smooth_l1=o.smooth_l1)
        if o.goal_aux:
            lc = lc + self._goal_loss(critic_goal, b)
        self._step(self.critic_opt, lc)
        metrics = {"critic_loss": lc.item(), "q": q1.mean().item(), "target_q": y.mean().item(), "lr": lr,
                   "critic_lr": self.critic_opt.param_groups[1]["lr"],  # the heads' (groups: trunk, rest)
                   **self._critic_errors(q1, y, critic_goal, b)}
        if self.updates % o.policy_delay == 0:
            action, goal = self._act(self.actor, b)
            q = None
            if use_q:
                # a state-only trunk's feature of s serves the actor's action as well: it is the one
                # the critic's loss just used, from the trunk's weights before this update's step
                encoded_s = (encoded.detach() if self.critic.state_only_trunk
                             else self._encode(self.critic, b, action))
                with self._autocast():
                    q = self.critic.head_q1(encoded_s, action, b["remaining"]).float()
            goal_loss = self._goal_loss(goal, b)
            # as the released code: no Q term on the steps of the expert's successful demonstrations,
            # which behaviour cloning already fits
            q_mask = ~(b["demonstration"] & b["success"]) if "demonstration" in b and "success" in b else None
            la = actor_loss(action, q, b["expert_action"], b["has_expert"], bc_weight=o.bc_weight, q_mask=q_mask)
            if o.goal_aux:
                la = la + goal_loss
            if q is not None:
                metrics.update(self._action_term_grad_norms(action, q, b, q_mask))
            if report_q:
                metrics.update(self._expert_q_gap(encoded.detach() if self.critic.state_only_trunk else None,
                                                  action.detach(), b))
            self._actor_step(la)
            self.critic_opt.zero_grad(set_to_none=True)  # -Q reached the critic's weights: drop it
            with torch.no_grad():
                metrics.update(actor_loss=la.item(),
                               bc_loss=bc_loss(action, b["expert_action"], b["has_expert"]).item(),
                               goal_loss=goal_loss.item())
            _polyak(self.actor_target, self.actor, o.tau)
            for part in ("trunk", "twin1", "goal_head"):
                _polyak(getattr(self.critic_target, part), getattr(self.critic, part), o.tau)
        self.updates += 1
        self.critic_updates += 1
        if self.critic_updates % o.twin2_copy_every == 0:
            _polyak(self.critic_target.twin2, self.critic.twin2, 1.0)
        return metrics

    @staticmethod
    @torch.no_grad()
    def _critic_errors(q1: torch.Tensor, y: torch.Tensor, goal: torch.Tensor, b) -> dict[str, float]:
        """Q1's mean absolute TD error, and the critic goal head's translation error on the
        samples with a goal label (metres)."""
        errors = {"td_error": (q1 - y).abs().mean().item()}
        if b["has_goal"].any():
            errors["critic_goal_error_m"] = (goal[b["has_goal"], 4:] - b["goal"][b["has_goal"], 4:]).norm(dim=-1).mean().item()
        return errors

    @torch.no_grad()
    def _expert_q_gap(self, encoded: torch.Tensor | None, action: torch.Tensor, b) -> dict[str, float]:
        """Q1 of the expert's action against Q1 of the actor's, on the samples with an expert
        label: a critic that has learned something prefers the expert's. ``encoded``: the
        critic trunk's feature of the states when it serves every action (else each action
        takes a trunk pass, on the batch's statistics, leaving the running ones as they were)."""
        labelled = b["has_expert"]
        if not labelled.any():
            return {}
        q = {}
        for name, a in (("q_expert", b["expert_action"]), ("q_actor", action)):
            if encoded is None:
                with _running_statistics_kept(self.critic):
                    q[name] = self.critic.q1(b["points"], b["channels"], a, b["remaining"], groups=b["groups"])
            else:
                q[name] = self.critic.head_q1(encoded, a, b["remaining"])
        return {name: value[labelled].mean().item() for name, value in q.items()}

    def _action_term_grad_norms(self, action: torch.Tensor, q: torch.Tensor, b, q_mask) -> dict[str, float]:
        """Gradient norms with respect to the actor's actions of Eq. 4's two action terms, lambda
        L_BC and (1 - lambda)(-Q). Adam scales the summed gradient, so lambda alone does not say
        which term steers the actor: these say which pulls the actions harder. Taken at the
        actions, not the weights, they cost no backward pass through the actor's trunk."""
        terms = {"actor_bc_grad_norm": self.optim.bc_weight * bc_loss(action, b["expert_action"], b["has_expert"]),
                 "actor_q_grad_norm": actor_loss(action, q, bc_weight=self.optim.bc_weight, q_mask=q_mask)}
        return {name: float(torch.autograd.grad(term, action, retain_graph=True)[0].norm())
                for name, term in terms.items()}

    # ------------------------------------------------------------------ state

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "actor_target": self.actor_target.state_dict(), "critic_target": self.critic_target.state_dict(),
                "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                "updates": self.updates, "critic_updates": self.critic_updates,
                **({"actor_average": self.actor_average.state_dict()} if self.actor_average is not None else {})}

    def load_state_dict(self, state: dict) -> None:
        for name in ("actor", "critic", "actor_target", "critic_target", "actor_opt", "critic_opt"):
            getattr(self, name).load_state_dict(state[name])
        self.updates = int(state["updates"])
        self.critic_updates = int(state.get("critic_updates", 0))  # a checkpoint from before the count: none yet
        if self.actor_average is not None:  # a run without the average so far starts it from its actor
            self.actor_average.load_state_dict(state.get("actor_average", state["actor"]))
