"""Helpers shared by the tests of the agent's native learning chunks (model and behaviour)."""


def assert_states_close(a, b, rtol):
    """Two lists of tensors (parameters, gradients, optimiser state) agree to rtol of each one's scale."""
    assert len(a) == len(b)
    for x, y in zip(a, b):
        scale = max(1.0, float(y.abs().max()))
        assert float((x - y).abs().max()) <= rtol * scale, (float((x - y).abs().max()), scale)


def count_chunks(agent, factory):
    """Wrap the agent's native-chunk factory (``"native_model_learning"`` or
    ``"native_behaviour_learning"``) so that every chunk it runs appends its batch count to the
    returned list; the chunks still run the real kernel."""
    calls, real = [], getattr(agent, factory)

    def spy():
        run = real()
        return None if run is None else (lambda *t: calls.append(len(t[0])) or run(*t))
    setattr(agent, factory, spy)
    return calls
