"""Privileged driving teacher: attention policy, PPO training and the Lambda labelling function."""
import opted_common  # noqa: F401,E402  (first: numba caches per source version, opted_common.numba_cache)
