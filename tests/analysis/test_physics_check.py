"""physics_errors: zero for the true physics, the size of a known perturbation otherwise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from physmbrl.analysis.physics_check import configurations, physics_errors
from conftest import load


class TrueModel(torch.nn.Module):
    """The exact M(q) and dV/dq of a system, optionally scaled: a model with known errors."""

    def __init__(self, system, m_scale=1.0, g_scale=1.0):
        super().__init__()
        self.system, self.m_scale, self.g_scale = system, m_scale, g_scale
        self.w = torch.nn.Parameter(torch.zeros(1, dtype=torch.float64))

    def mass_matrix(self, q):
        return torch.as_tensor(np.stack([self.system.mass_matrix(x) for x in q.numpy()])) * self.m_scale

    def potential_grad(self, q):
        return torch.as_tensor(np.stack([self.system.gravity_vector(x) for x in q.numpy()])) * self.g_scale


@pytest.mark.parametrize("name", ["acrobot", "cart3pole"])
def test_exact_physics_scores_zero_and_scaling_scores_its_size(name):
    s = load(name)
    e = physics_errors(TrueModel(s), s, n=200)
    assert e["mass_matrix_median"] < 1e-12 and e["potential_grad_p90"] < 1e-12
    e = physics_errors(TrueModel(s, m_scale=1.03, g_scale=0.9), s, n=200)
    assert e["mass_matrix_median"] == pytest.approx(0.03) and e["mass_matrix_p90"] == pytest.approx(0.03)
    # ||0.1 g|| / rms ||g||: its median over the sample, computed independently
    q = configurations(s, 200)
    norms = np.array([np.linalg.norm(s.gravity_vector(x)) for x in q])
    assert e["potential_grad_median"] == pytest.approx(0.1 * np.median(norms) / np.sqrt(np.mean(norms ** 2)))


def test_configurations_cover_the_space():
    s = load("cart3pole")
    q = configurations(s, 5000)
    assert np.abs(q[:, s.prismatic_idx]).max() <= 2.0 and q[:, s.prismatic_idx].std() > 1.0
    assert q[:, s.revolute_idx].min() < -3.0 and q[:, s.revolute_idx].max() > 3.0


def test_an_untrained_lnn_is_far_and_a_dnn_is_refused():
    from physmbrl.models import make_dynamics_model
    s = load("acrobot")
    lnn = make_dynamics_model("lnn", s, hidden=(16, 16), dtype=torch.float64)
    e = physics_errors(lnn, s, n=100)
    assert e["mass_matrix_median"] > 0.1
    with pytest.raises(ValueError, match="only Lagrangian models"):
        physics_errors(make_dynamics_model("dnn", s, hidden=(16, 16), dtype=torch.float64), s, n=10)
