"""dissipation_errors: a DLNN's learned damping against the URDF's."""

import numpy as np
import pytest
import torch

from physmbrl.analysis.physics_check import dissipation_errors
from physmbrl.models.lnn.dissipative import DLNN
from physmbrl.physics.system import load_system


def test_the_true_damping_has_no_error_and_a_scaled_one_its_scale():
    s = load_system("acrobot_damped")
    d = torch.tensor(s.friction.damping, dtype=torch.float64)
    assert (d > 0).all()
    for scale, expect in ((1.0, 0.0), (1.3, 0.3), (0.5, 0.5)):
        m = DLNN(s, d_net=lambda q, c=scale: torch.diag_embed((c * d).sqrt().expand(q.shape[0], -1)))
        e = dissipation_errors(m, s, n=50)
        assert e["damping_error"] == pytest.approx(expect, abs=1e-12)
        assert e["dissipation_matrix_median"] == pytest.approx(expect, abs=1e-12)
        np.testing.assert_allclose(e["damping_learned"], scale * np.asarray(s.friction.damping), rtol=1e-12)


def test_one_joint_off_counts_as_the_largest_error():
    s = load_system("acrobot_damped")
    d = torch.tensor(s.friction.damping, dtype=torch.float64) * torch.tensor([1.0, 1.2], dtype=torch.float64)
    m = DLNN(s, d_net=lambda q: torch.diag_embed(d.sqrt().expand(q.shape[0], -1)))
    assert dissipation_errors(m, s, n=20)["damping_error"] == pytest.approx(0.2, abs=1e-12)


def test_refusals():
    from physmbrl.models.lnn import LNN
    with pytest.raises(ValueError, match="only the DLNN"):
        dissipation_errors(LNN(load_system("acrobot_damped")), load_system("acrobot_damped"))
    with pytest.raises(ValueError, match="no joint has viscous damping"):
        dissipation_errors(DLNN(load_system("acrobot")), load_system("acrobot"))
