"""Camera-based driving students and their behaviour-cloning pre-training."""
import opted_common  # noqa: F401,E402  (first: numba caches per source version, opted_common.numba_cache)
