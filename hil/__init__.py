"""Control side of the HIL toolkit: differentiators, backstepping controller, CAN frames, rt loop."""
__version__ = "0.1.0"
