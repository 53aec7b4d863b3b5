"""Render-free batched driving simulator: scenes (model, WOMD loader, procedural generator),
vectorized simulation, metrics and the camera renderer."""
import opted_common  # noqa: F401  (first: numba caches per source version, opted_common.numba_cache)
