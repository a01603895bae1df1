"""Exceptions that carry a one-line, user-facing message.

The CLI prints ``str(err)`` of any :class:`PhysmbrlError` on stderr and exits non-zero,
so every message must name the problem (file, joint, shape, step) on its own.
"""


class PhysmbrlError(Exception):
    """Base class of the errors physmbrl reports to users."""


class URDFError(PhysmbrlError):
    """The URDF file is missing, unreadable or malformed."""


class UnsupportedJointError(URDFError):
    """The URDF contains a joint physmbrl cannot simulate (floating, spherical, planar...)."""


class SimulationError(PhysmbrlError):
    """The simulated state became non-finite or diverged."""


class ShapeError(PhysmbrlError, ValueError):
    """An array argument (action, state, q0) has the wrong shape."""


class CompilerNotFoundError(PhysmbrlError):
    """Compiled code was required (e.g. the CasADi step) but no C compiler was found."""


class CompilationError(PhysmbrlError):
    """The C compiler failed on generated code; the message carries its diagnostics."""


class PhysicsError(URDFError, ValueError):
    """The physics of the system cannot be trusted: a link's ``<inertial>`` is unparsable or
    non-physical, a moving link carries no mass (a singular mass matrix), or gravity or the
    time step is not a finite number.  The message names the link, joint or attribute and
    the offending value."""
