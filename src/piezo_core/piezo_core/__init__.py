"""ROS-free core of the piezo nanopositioning project.

Shared pieces several packages need: the Bouc-Wen hysteresis model, the simulated stage
physics, reference and excitation signals, tracking metrics, the model file and validation.
Nothing here imports rclpy.
"""
__version__ = "0.1.0"
