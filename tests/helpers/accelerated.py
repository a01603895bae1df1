"""What an LNN's forward runs on, for the tests of the native backend's accelerator."""


def kernel_handle(model):
    """The native kernel's handle (extension, Config) the model's acceleration runs on, or None
    (no accelerator installed, or it does not apply: the model's own torch code)."""
    acc = getattr(model, "accelerator", None)
    return None if acc is None else acc.handle(model)
