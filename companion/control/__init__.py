"""Pure control core: frames, force planner, sliding-mode channels, RBF estimator, loops.

No asyncio, no MAVLink, no files, no clocks: every function takes its time step and inputs and
returns its outputs, so the same code runs in `uam paper`, in the SITL and on the vehicle.
"""
