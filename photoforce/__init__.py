"""photoforce: photoelastic images of granular packings to contact forces,
grain stress tensors and Fourier-space stress correlations.

SI units inside the library (m, N, N/m); pixels only at the image edge.
Conventions: ``../shared/DESIGN.md`` §2, repeated in the README.

The names a notebook needs are importable from here (loaded on first use, so
that ``import photoforce`` stays light)::

    import photoforce as pf
    scene = pf.load_scene("sample_data/scene.toml")
    result = pf.reduce_frame("sample_data/biax_0001.png", scene)
"""

from importlib import import_module

__version__ = "0.1.0"

_EXPORTS = {
    "load_scene": "photoforce.config",
    "Scene": "photoforce.config",
    "SizeClass": "photoforce.config",
    "reduce_frame": "photoforce.api",
    "load_frame": "photoforce.api",
    "fit_images": "photoforce.api",
    "FrameResult": "photoforce.api",
    "FitImages": "photoforce.api",
    "detect_frame": "photoforce.detect",
    "detect_disks": "photoforce.detect",
    "detect_walls": "photoforce.detect",
    "find_contacts": "photoforce.contacts",
    "solve_frame": "photoforce.solve",
    "solve_options": "photoforce.solve",
    "measured_stress": "photoforce.stress",
    "stress_inputs": "photoforce.stress",
    "grain_stress": "photoforce.stress",
    "frame_stress": "photoforce.stress",
    "run_folder": "photoforce.pipeline",
    "make_executor": "photoforce.executor",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'photoforce' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
