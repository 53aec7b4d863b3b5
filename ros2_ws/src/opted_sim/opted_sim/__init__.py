"""Render-free batched driving simulator: scenes (model, WOMD loader, procedural generator), vectorized simulation, metrics, camera renderer and MPC controller."""
from opted_sim import numba_cache

numba_cache.configure()
