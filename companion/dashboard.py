"""The companion's dashboard is :mod:`infra.dashboard` (one blueprint for live flights and for ``logtools view``
replays; DESIGN.md's rule that nothing imports ``companion`` puts it on the logtools side)."""

from infra.dashboard import CHANNELS, SAMPLE_KEYS, Dashboard, DashboardError, build_blueprint, entity_path

__all__ = ["CHANNELS", "SAMPLE_KEYS", "Dashboard", "DashboardError", "build_blueprint", "entity_path"]
