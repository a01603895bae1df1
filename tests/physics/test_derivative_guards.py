"""Against the derivative mutants that survived the physics tests
(benchmarks/results/mutation/derivatives.md): the stage chain rule on a tableau whose rows have
more than one entry (the shipped RK4 and RK2 have one per row, so ``+=`` -> ``=`` went
unseen), integer inputs, and the shape errors' messages."""

import numpy as np
import pytest
from scipy.linalg import expm

from physmbrl.physics.derivatives import dynamics_jacobians, step_jacobians
from physmbrl.errors import ShapeError
from physmbrl.physics.integrators import rk_step_jacobians
from physmbrl.physics.system import load_system

# Kutta's third-order method: the last row has two non-zero entries.
KUTTA3_A = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [-1.0, 2.0, 0.0]])
KUTTA3_B = np.array([1.0, 4.0, 1.0]) / 6.0


def test_tableau_jacobians_with_several_entries_per_row_are_the_taylor_polynomials():
    """On ds/dt = M s + N a any 3-stage, third-order method is s' = P3(hM) s + h Q3(hM) N a
    with P3 = I + X + X^2/2 + X^3/6 and Q3 = I + X/2 + X^2/6: both Jacobians in closed form."""
    rng = np.random.default_rng(0)
    d, m, h = 4, 2, 0.1
    M, N = rng.normal(size=(d, d)), rng.normal(size=(d, m))
    S = rng.normal(size=(3, d))
    a = rng.normal(size=(3, m))

    def stage(si):
        return si @ M.T + a @ N.T, np.broadcast_to(M, (len(si), d, d)), np.broadcast_to(N, (len(si), d, m))

    s1, dS, dA = rk_step_jacobians(stage, S, m, h, KUTTA3_A, KUTTA3_B)
    X, eye = h * M, np.eye(d)
    P3 = eye + X + X @ X / 2 + X @ X @ X / 6
    Q3 = eye + X / 2 + X @ X / 6
    np.testing.assert_allclose(dS, np.broadcast_to(P3, (3, d, d)), rtol=0, atol=1e-13)
    np.testing.assert_allclose(dA, np.broadcast_to(h * Q3 @ N, (3, d, m)), rtol=0, atol=1e-13)
    np.testing.assert_allclose(s1, S @ P3.T + a @ (h * Q3 @ N).T, rtol=0, atol=1e-13)
    # and it is a third-order method: one step is exp(hM) up to O(h^4)
    assert np.abs(P3 - expm(X)).max() < 1e-4


def test_integer_inputs_give_the_float_results():
    sys = load_system("acrobot")
    for fn in (dynamics_jacobians, step_jacobians):
        a = fn(sys, np.array([3, 0, 1, 0]), np.array([1]))
        b = fn(sys, np.array([3.0, 0.0, 1.0, 0.0]), np.array([1.0]))
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("s_shape, a_shape, message", [
    ((3,), (1,), "acrobot: state s must have shape (2n,) or (B, 2n) with 2n = 4 (q then v), got (3,)"),
    ((5, 3), (5, 1), "acrobot: state s must have shape (2n,) or (B, 2n) with 2n = 4 (q then v), got (5, 3)"),
    ((4,), (2,), "acrobot: action a must have shape (1,) or (B, 1) matching s, got (2,)"),
    ((5, 4), (4, 1), "acrobot: action a must have shape (1,) or (B, 1) matching s, got (4, 1)"),
])
def test_shape_errors_name_the_expected_and_given_shapes(s_shape, a_shape, message):
    sys = load_system("acrobot")
    for fn in (dynamics_jacobians, step_jacobians):
        with pytest.raises(ShapeError) as err:
            fn(sys, np.zeros(s_shape), np.zeros(a_shape))
        assert str(err.value) == message
