"""Tracking control: the MPC that turns waypoint plans into commands, the vehicle models it
predicts with (kinematic bicycle of `opted_sim.dynamics`, AlpaSim's dynamic bicycle), closed-loop
tracking and its benchmark (`scripts/opted bench mpc`)."""
import opted_common  # noqa: F401,E402  (first: numba caches per source version, opted_common.numba_cache)
