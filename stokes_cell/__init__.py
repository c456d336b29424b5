"""stokes_cell: Taylor–Hood Stokes solver for the channel cell of Maionchi et al. (DOLFINx).

The only package of the project that imports dolfinx, ufl, basix or gmsh. Every call whose
spelling differs between dolfinx 0.5 (Debian 12) and 0.11 (PyPI wheels) lives in
``stokes_cell._dolfinx``. SI units throughout.
"""

__version__ = "0.1.0"
