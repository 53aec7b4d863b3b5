"""ROS helpers shared by every node: parameters generated from config dataclasses (`params`), the
node lifecycle (`lifecycle`), network settings (`network`), stamp pairing and the QoS profiles
(`sync`), and the vehicle-state messages (`vehicle_topics`)."""
