"""`python -m robot_io.sim.ur_controller`: what URControllerProcess runs in its child."""

from robot_io.sim.ur_controller.process import main

main()
