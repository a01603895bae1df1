"""M(q) and V(q) of the cartpole and the acrobot in closed form (textbook Lagrangian
mechanics, torch), the paper's uniform rods: independent of Pinocchio and of the learned models."""

from __future__ import annotations

import torch

G = 9.8
m, l, r = 0.1, 1.0, 0.5  # uniform rod (README.md, Systems)
I = m * l**2 / 12.0
MC = 1.0


def cartpole_M_V(q):
    th = q[..., 1]
    c = torch.cos(th)
    M = torch.stack([torch.stack([torch.full_like(c, MC + m), m * r * c], -1),
                     torch.stack([m * r * c, torch.full_like(c, I + m * r**2)], -1)], -2)
    V = m * G * r * c  # pole centre at height r cos(theta), the cart at height 0
    return M, V


def acrobot_M_V(q):
    q1, q2 = q[..., 0], q[..., 1]
    c2 = torch.cos(q2)
    M11 = 2 * I + m * r**2 + m * (l**2 + r**2 + 2 * l * r * c2)
    M12 = I + m * (r**2 + l * r * c2)
    M22 = torch.full_like(c2, I + m * r**2)
    M = torch.stack([torch.stack([M11, M12], -1), torch.stack([M12, M22], -1)], -2)
    V = m * G * r * torch.cos(q1) + m * G * (l * torch.cos(q1) + r * torch.cos(q1 + q2))
    return M, V


CLOSED_FORM = {"cartpole": cartpole_M_V, "acrobot": acrobot_M_V}
