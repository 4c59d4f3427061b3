"""Traffic backends: `highway` (highway-env, always available) and `sumo` (the `sumo` extra)."""

from __future__ import annotations

from sim.backends.base import TrafficBackend

BACKENDS = ("highway", "sumo")


def make_backend(name: str) -> TrafficBackend:
    """The backend called `name`; a clear error for an unknown or uninstalled one."""
    if name == "highway":
        from sim.backends.highway import HighwayEnvBackend

        return HighwayEnvBackend()
    if name == "sumo":
        try:
            from sim.backends.sumo import SumoBackend
        except ImportError as exc:
            raise RuntimeError(
                "backend 'sumo' needs the sumo extra: pip install 'sparc-sim[sumo]' (libsumo, eclipse-sumo)"
            ) from exc
        return SumoBackend()
    raise ValueError(f"unknown backend {name!r}; allowed: {', '.join(BACKENDS)}")
