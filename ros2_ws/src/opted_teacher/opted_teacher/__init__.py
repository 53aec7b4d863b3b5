"""Privileged driving teacher: attention policy, PPO training and the Lambda labelling function."""
import opted_sim  # noqa: F401,E402  (first: numba caches per source version, opted_sim.numba_cache)
