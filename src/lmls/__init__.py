"""lmls: learning to manipulate by learning to see (Wang et al., ICCV 2023).

Demonstration videos with camera poses -> latent dynamics F(i, a) and a functional
distance d(i, g) = -cos(i, g) -> a goal-image controller that plans by shooting.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
