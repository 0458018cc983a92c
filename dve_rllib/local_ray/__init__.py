"""A loopback-only local Ray head with token authentication (:mod:`dve_rllib.local_ray.head`)."""
