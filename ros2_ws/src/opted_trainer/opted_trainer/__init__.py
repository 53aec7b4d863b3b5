"""OPTED closed-loop fine-tuning: FIFO buffer, losses, baselines, experiments, bag capture and replay, and the graph launcher."""
import opted_common  # noqa: F401,E402  (first: numba caches per source version, opted_common.numba_cache)
