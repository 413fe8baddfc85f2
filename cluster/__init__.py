"""Running qnav's work on a Ray cluster (docs/cluster.md): the one piece of Ray plumbing that ``qnav bench
tables``, ``qnav eval`` and ``qnav sweep`` share. Ray is imported only when a command runs with ``--ray``."""

from qnav.cluster.ray_pool import (
    ENV_VAR,
    MAX_RETRIES,
    ClusterError,
    Pool,
    ShippedFile,
    add_ray_arguments,
    ray_address,
    ray_session,
)

__all__ = ["ENV_VAR", "MAX_RETRIES", "ClusterError", "Pool", "ShippedFile", "add_ray_arguments", "ray_address",
           "ray_session"]
