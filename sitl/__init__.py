"""MAVLink-speaking plant simulator of the UAM (quadrotor, arm, contact, wind, flight-controller
emulation). Its physics and autopilot emulation arrive with `uam sitl`; the package exists now so
the distribution's layout is fixed from the start."""
