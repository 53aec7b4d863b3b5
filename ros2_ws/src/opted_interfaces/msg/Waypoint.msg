# One planned future position of base_link, expressed in the frame of the enclosing plan.

float64 t               # s after the plan's header.stamp
float64 x               # m, forward in base_link
float64 y               # m, left in base_link
