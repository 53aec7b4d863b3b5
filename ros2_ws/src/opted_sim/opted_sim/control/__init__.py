"""Tracking control: the MPC that turns waypoint plans into commands, the vehicle models it
predicts with (kinematic bicycle of `opted_sim.dynamics`, AlpaSim's dynamic bicycle), closed-loop
tracking and its benchmark (`scripts/opted bench mpc`)."""
