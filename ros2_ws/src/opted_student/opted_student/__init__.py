"""Camera-based driving students and their behaviour-cloning pre-training."""
import opted_sim  # noqa: F401,E402  (first: numba caches per source version, opted_sim.numba_cache)
