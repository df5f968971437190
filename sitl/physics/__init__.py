"""SITL physics: rigid body, rotors, arm, contact, environment and sensors behind one `World`.

world = World(load_preset("x680"), WorldScenario(), seed=1)
world.step(motor_pwm_us, servo_angle_cmd_rad)   # one fixed physics step (preset.physics_step_s)
world.state(); world.attitude_sample(); world.position_sample(); world.load_cell_sample()
"""

from sitl.physics.presets import Preset, load_preset
from sitl.physics.world import World, WorldScenario

__all__ = ["Preset", "World", "WorldScenario", "load_preset"]
