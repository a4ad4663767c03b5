"""photoforce: photoelastic images of granular packings to contact forces,
grain stress tensors and Fourier-space stress correlations.

SI units inside the library (m, N, N/m); pixels only at the image edge.
Conventions: ``../shared/DESIGN.md`` §2, repeated in the README.
"""

__version__ = "0.1.0"
