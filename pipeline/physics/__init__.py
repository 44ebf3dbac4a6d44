"""Physics: pure functions on arrays in SI units, no configuration objects and
no I/O (joint laws and their compiled twins, structure, statics, cutting,
lobes, SLOP synthesis, the time-domain integrators, impact, comparison)."""


class ParameterError(ValueError):
    """A physical parameter outside what the model allows; ``key`` names it the
    way the model's own configuration does (the caller adds the group)."""

    def __init__(self, key: str, message: str):
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}")


class SolverError(RuntimeError):
    """A numerical method found no answer (no static equilibrium, a continuation
    that stalled); the caller names the parameters of the model."""
