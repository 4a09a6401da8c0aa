"""mamps: provably safe multi-agent RL by multi-agent model predictive shielding, in JAX."""

from mamps.cars import CarState, CarWorld
from mamps.system import MultiAgentSystem

__all__ = ["CarState", "CarWorld", "MultiAgentSystem"]
__version__ = "0.1.0"
