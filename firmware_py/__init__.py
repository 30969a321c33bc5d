"""firmware_py: fixed-rate robot control executive with on-line NN compensation."""
__version__ = "0.1.0"
