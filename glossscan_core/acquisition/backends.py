"""The registry of acquisition backends: a backend by name from its saved configuration."""
from ..errors import ScanPlanError
from .base import Backend

BACKENDS = ("simulated", "sane")


def make_backend(config: dict) -> Backend:
    """A backend from its :meth:`Backend.config` dict ({"backend": name, ...options})."""
    options = {k: v for k, v in config.items() if k != "backend"}
    name = config.get("backend", "simulated")
    if name == "simulated":
        from .simulated import SimulatedBackend
        return SimulatedBackend(**options)
    if name == "sane":
        from .sane import SaneBackend
        return SaneBackend(**options)
    raise ScanPlanError(f"unknown acquisition backend {name!r}; choose one of {', '.join(BACKENDS)}")
