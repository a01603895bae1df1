"""A straightforward, paper-style implementation of one MBRL model batch and behaviour batch.

Written the way the paper's published code is (one network call per imagined step, a Python
loop for the lambda-return, ``torch.distributions.Normal``, two backward passes restricted
with ``inputs=``, ``torch.nn.utils.clip_grad_norm_``, one AdamW per network), on separate
copies of an :class:`~physmbrl.agents.mbrl.MBRLAgent`'s networks.  It exists for two
reasons only: the tests check that the agent's updates on either backend (its own plain-torch
steps with flat parameter buffers, fused AdamW and the matrix lambda-return; the native
backend's) equal these, and ``benchmarks/bench_mbrl.py`` times it beside the agent on the same
machine.  The torch backend does not make it redundant: it shares the agent's flat buffers,
optimiser and lambda-return, which this implementation checks independently.
"""

from __future__ import annotations

import copy

import torch
from torch.distributions import Normal


class ReferenceMBRL:
    def __init__(self, agent, lr=None, weight_decay=None):
        cfg = agent.cfg
        self.cfg = cfg
        self.dynamics = copy.deepcopy(agent.dynamics)
        self.reward_model = copy.deepcopy(agent.reward_model)
        self.actor = copy.deepcopy(agent.actor)
        self.critic = copy.deepcopy(agent.critic)
        self.critic_target = copy.deepcopy(agent.critic_target)
        # deepcopy keeps the views into the agent's flat buffers' *copies*; make them plain tensors
        for mod in (self.dynamics, self.reward_model, self.actor, self.critic, self.critic_target):
            for p in mod.parameters():
                p.data = p.data.clone()
                p.grad = None
        lr = cfg.lr if lr is None else lr
        wd = cfg.weight_decay if weight_decay is None else weight_decay
        mk = lambda m: torch.optim.AdamW(m.parameters(), lr=lr, weight_decay=wd, foreach=False)  # noqa: E731
        self.dyn_opt, self.rew_opt = mk(self.dynamics), mk(self.reward_model)
        self.actor_opt, self.critic_opt = mk(self.actor), mk(self.critic)
        self.updates = 0

    def model_step(self, o, a, r, o1):
        l1 = torch.nn.L1Loss()
        pred = self.dynamics(o, a)
        dyn_loss = l1(pred, o1)
        self.dyn_opt.zero_grad()
        dyn_loss.backward()
        torch.nn.utils.clip_grad_norm_(self.dynamics.parameters(), self.cfg.grad_clip)
        self.dyn_opt.step()
        rew_loss = l1(self.reward_model(o1), r)
        self.rew_opt.zero_grad()
        rew_loss.backward()
        torch.nn.utils.clip_grad_norm_(self.reward_model.parameters(), self.cfg.grad_clip)
        self.rew_opt.step()
        return dyn_loss.item(), rew_loss.item()

    def _sample(self, o, eps):
        out = self.actor.net(o)
        mu, log_sigma = out[:, : self.actor.action_dim], out[:, self.actor.action_dim:]
        log_sigma = torch.clamp(log_sigma, min=self.cfg.log_std_min, max=self.cfg.log_std_max)
        dist = Normal(mu, torch.exp(log_sigma))
        x = mu + torch.exp(log_sigma) * eps  # = dist.rsample() with this noise
        a = torch.tanh(x)
        log_prob = dist.log_prob(x).sum(1)
        log_prob -= torch.log(torch.clamp(1 - a.pow(2), min=1e-6)).sum(1)
        return a, log_prob

    def behaviour_losses(self, s0, eps):
        cfg = self.cfg
        O = s0
        values, values_target, R, log_probs = [], [], [], []
        for t in range(cfg.horizon):
            A, log_prob = self._sample(O, eps[t])
            log_probs.append(log_prob)
            O_1 = self.dynamics(O, A)
            R.append(self.reward_model(O_1))
            values.append(self.critic(O))
            values_target.append(self.critic_target(O))
            O = O_1
        values_target.append(self.critic_target(O))
        gae = torch.zeros_like(R[0])
        values_lambda = []
        for t in reversed(range(cfg.horizon)):
            delta = R[t] + cfg.gamma * values_target[t + 1] - values_target[t]
            gae = delta + cfg.gamma * cfg.lam * gae
            values_lambda.append(gae + values_target[t])
        values_lambda = torch.stack(values_lambda).flip(0)
        values = torch.stack(values)
        critic_loss = 0.5 * torch.pow(values - values_lambda.detach(), 2).sum(0).mean()
        actor_loss = -(values_lambda - cfg.entropy_weight * torch.stack(log_probs)).sum(0).mean()
        return critic_loss, actor_loss

    def behaviour_step(self, s0, eps):
        critic_loss, actor_loss = self.behaviour_losses(s0, eps)
        self.critic_opt.zero_grad()
        critic_loss.backward(inputs=list(self.critic.parameters()))
        cn = torch.nn.utils.clip_grad_norm_(self.critic.parameters(), self.cfg.grad_clip)
        self.actor_opt.zero_grad()
        actor_loss.backward(inputs=list(self.actor.parameters()))
        an = torch.nn.utils.clip_grad_norm_(self.actor.parameters(), self.cfg.grad_clip)
        if torch.isnan(cn).item() or torch.isnan(an).item():
            return critic_loss.item(), actor_loss.item(), False
        self.critic_opt.step()
        self.actor_opt.step()
        self.updates += 1
        if self.updates % self.cfg.target_update_every == 0:
            self.critic_target.load_state_dict(self.critic.state_dict())
        return critic_loss.item(), actor_loss.item(), True
