# Diagonal Gaussian over the control action (acceleration, steering angle) of a stochastic policy.

float64 acceleration_mean   # m/s^2
float64 steering_mean       # rad
float64 acceleration_std    # m/s^2, > 0
float64 steering_std        # rad, > 0
