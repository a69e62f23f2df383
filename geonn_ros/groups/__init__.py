"""Matrix Lie groups over batched numpy arrays (leading axes are batch axes).

Tangent order for SE(3) is ``xi = [omega; v]`` (angular first), left-trivialized.
"""
from .base import GenericMatrixLieGroup, MatrixLieGroup, left_jacobian_numeric
from .se3 import SE3
from .so3 import SO3

__all__ = ['MatrixLieGroup', 'GenericMatrixLieGroup', 'left_jacobian_numeric', 'SO3', 'SE3']
