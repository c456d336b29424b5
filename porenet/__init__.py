"""porenet: pore-network model of erosion-deposition patterns (Maionchi et al.).

Never imports dolfinx: the Stokes cell enters only through ``porenet/data/permeability_curve.json``.
All quantities are SI (metres, seconds, pascals, kilograms) unless a name says otherwise.
"""

from porenet.errors import InputError, SolverError

__version__ = "0.1.0"
__all__ = ["InputError", "SolverError", "__version__"]
