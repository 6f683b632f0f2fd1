"""Names, orders and labels of samplers and controllers in tables and figures."""

from __future__ import annotations

__all__ = ["SAMPLER_ORDER", "SAMPLER_LABEL", "CONTROLLER_ORDER", "CONTROLLER_LABEL", "PAIRS_OF_INTEREST", "LIDAR_LABEL", "ROUTE_LABEL"]

SAMPLER_ORDER = ("cfu", "targets", "targets-max", "targets-states", "targets-ref", "c-uniform", "mppi", "log-mppi")
SAMPLER_LABEL = {
    "cfu": "CFU",
    "targets": "Targets",
    "targets-max": "Targets (max flow)",
    "targets-states": "Targets (state checks only)",
    "targets-ref": "Targets (reference: max flow, state checks)",
    "c-uniform": "C-Uniform",
    "mppi": "MPPI",
    "log-mppi": "Log-MPPI",
}
CONTROLLER_ORDER = ("cfu-mppi", "cfu-logmppi", "cu-mppi", "cu-logmppi", "mppi", "log-mppi")
CONTROLLER_LABEL = {"cfu-mppi": "CFU-MPPI", "cfu-logmppi": "CFU-LogMPPI", "cu-mppi": "CU-MPPI", "cu-logmppi": "CU-LogMPPI", "mppi": "MPPI", "log-mppi": "Log-MPPI"}
#: The comparisons that settle whether CFU earns its cost (every other pair is computed too).
PAIRS_OF_INTEREST = (("cfu-mppi", "cu-mppi"), ("cfu-mppi", "mppi"), ("cfu-mppi", "log-mppi"))
LIDAR_LABEL = {"reference": "reference LiDAR (180 beams, 3 m)", "navigation": "navigation LiDAR (720 beams, 4 m)"}
ROUTE_LABEL = {"none": "goal only (no global route, as the paper)", "plan": "following a global route (GlobalPlanner)"}
