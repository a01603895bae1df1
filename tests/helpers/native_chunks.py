"""Helpers shared by the tests of the native backend's learning chunks (model and behaviour)."""


def assert_states_close(a, b, rtol):
    """Two lists of tensors (parameters, gradients, optimiser state) agree to rtol of each one's scale."""
    assert len(a) == len(b)
    for x, y in zip(a, b):
        scale = max(1.0, float(y.abs().max()))
        assert float((x - y).abs().max()) <= rtol * scale, (float((x - y).abs().max()), scale)


def count_chunks(agent, factory):
    """Wrap the native backend's chunk-kernel factory (``"model_kernel"`` or
    ``"behaviour_kernel"``) so that every chunk it runs appends its batch count to the returned
    list; the chunks still run the real kernel."""
    calls, real = [], getattr(agent, factory)

    def spy():
        run = real()
        return None if run is None else (lambda *t: calls.append(len(t[0])) or run(*t))
    setattr(agent, factory, spy)
    return calls
