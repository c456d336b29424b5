"""The one place where dolfinx 0.5 (Debian 12) and 0.11 (PyPI wheels) spellings differ.

Everything else in :mod:`stokes_cell` calls these wrappers and never branches on a version.
Calls whose spelling is the same on both routes (``dolfinx.fem.form``, ``dirichletbc``,
``locate_dofs_topological``, ``assemble_scalar``, ``Constant``, ``XDMFFile``,
``petsc.assemble_matrix/assemble_vector/apply_lifting/set_bc`` on single forms) are still
re-exported from here so that a future rename needs one edit only.

Import order: on the wheel route ``dolfinx_solver`` must be imported before ``dolfinx`` (it
orders the MPI libraries); that is done here, first.
"""

from __future__ import annotations

try:  # wheel route: must come before dolfinx
    import dolfinx_solver  # noqa: F401
except ImportError:  # Debian route has no such module
    pass

try:
    import dolfinx
    import dolfinx.fem
    import dolfinx.fem.petsc
    import dolfinx.io
    import dolfinx.mesh
    import ufl
    from mpi4py import MPI
    from petsc4py import PETSc
except ImportError as exc:  # pragma: no cover - depends on the machine
    raise ImportError(
        "stokes_cell needs DOLFINx, petsc4py, mpi4py and gmsh. Debian 12: "
        "`sudo apt-get install python3-dolfinx python3-gmsh python3-petsc4py python3-mpi4py` "
        "and a venv made with --system-site-packages (`make setup`); PyPI (Python >= 3.12): "
        "`pip install -e .[wheels]` (`make setup-wheels`). Original error: " + str(exc)
    ) from exc

import numpy as np

__all__ = [
    "MPI",
    "PETSc",
    "ScalarType",
    "DOLFINX_VERSION",
    "dolfinx",
    "ufl",
    "vector_space",
    "scalar_space",
    "model_to_mesh",
    "create_unit_cube",
    "prepare_facets",
    "form",
    "constant",
    "dirichletbc",
    "locate_dofs_topological",
    "assemble_matrix",
    "assemble_vector",
    "assemble_scalar",
    "apply_lifting",
    "set_bc",
    "ghost_update_reverse_add",
    "function_to_vec",
    "vec_to_function",
    "write_xdmf",
    "meshtags",
]

DOLFINX_VERSION: tuple[int, int] = tuple(int(x) for x in dolfinx.__version__.split(".")[:2])
ScalarType = PETSc.ScalarType
_HAS_FUNCTIONSPACE = hasattr(dolfinx.fem, "functionspace")  # 0.7 and later


# -- function spaces -------------------------------------------------------------------------
def vector_space(mesh, degree: int):
    """Continuous Lagrange space of dimension-``gdim`` vectors (blocked, bs = gdim)."""
    gdim = mesh.geometry.dim
    if _HAS_FUNCTIONSPACE:
        return dolfinx.fem.functionspace(mesh, ("Lagrange", degree, (gdim,)))
    return dolfinx.fem.VectorFunctionSpace(mesh, ("Lagrange", degree))


def scalar_space(mesh, degree: int):
    """Continuous scalar Lagrange space."""
    if _HAS_FUNCTIONSPACE:
        return dolfinx.fem.functionspace(mesh, ("Lagrange", degree))
    return dolfinx.fem.FunctionSpace(mesh, ("Lagrange", degree))


# -- meshes ----------------------------------------------------------------------------------
def model_to_mesh(model, comm, rank: int = 0, gdim: int = 3):
    """Distribute the gmsh model held on ``rank``; return ``(mesh, facet_tags)``."""
    if hasattr(dolfinx.io, "gmsh") and hasattr(dolfinx.io.gmsh, "model_to_mesh"):
        data = dolfinx.io.gmsh.model_to_mesh(model, comm, rank, gdim=gdim)  # 0.10+
        return data.mesh, data.facet_tags
    from dolfinx.io import gmshio  # 0.5 - 0.9

    out = gmshio.model_to_mesh(model, comm, rank, gdim=gdim)
    if hasattr(out, "mesh"):
        return out.mesh, out.facet_tags
    return out[0], out[2]


def create_unit_cube(comm, n: int):
    """Tetrahedral mesh of [0, 1]^3 with ``n`` intervals per edge."""
    return dolfinx.mesh.create_box(
        comm,
        [np.zeros(3), np.ones(3)],
        [n, n, n],
        dolfinx.mesh.CellType.tetrahedron,
    )


def prepare_facets(mesh) -> None:
    """Create the facet-cell connectivity needed to locate DOFs on facets."""
    tdim = mesh.topology.dim
    mesh.topology.create_connectivity(tdim - 1, tdim)


def meshtags(mesh, dim: int, indices, values):
    """Mesh tags with sorted entity indices (both routes require sorted indices)."""
    indices = np.asarray(indices, dtype=np.int32)
    values = np.asarray(values, dtype=np.int32)
    order = np.argsort(indices)
    return dolfinx.mesh.meshtags(mesh, dim, indices[order], values[order])


# -- forms, constants, boundary conditions ----------------------------------------------------
def form(f):
    """Compile a UFL form (JIT cache in the default FFCx location, outside the repository)."""
    return dolfinx.fem.form(f)


def constant(mesh, value):
    """A ``dolfinx.fem.Constant`` of the PETSc scalar type."""
    return dolfinx.fem.Constant(mesh, np.asarray(value, dtype=ScalarType))


def locate_dofs_topological(V, dim: int, entities):
    return dolfinx.fem.locate_dofs_topological(V, dim, np.asarray(entities, dtype=np.int32))


def dirichletbc(value, dofs, V=None):
    if V is None:
        return dolfinx.fem.dirichletbc(value, dofs)
    return dolfinx.fem.dirichletbc(value, dofs, V)


# -- assembly --------------------------------------------------------------------------------
def assemble_matrix(a, bcs=()):
    """Assembled PETSc matrix of one compiled bilinear form (unit diagonal on BC rows of
    square blocks, zero rows/columns of off-diagonal blocks)."""
    A = dolfinx.fem.petsc.assemble_matrix(a, bcs=list(bcs))
    A.assemble()  # 0.5 returns the matrix not finalised
    return A


def assemble_vector(L):
    """Ghosted PETSc vector of one compiled linear form (ghosts not yet accumulated)."""
    return dolfinx.fem.petsc.assemble_vector(L)


def apply_lifting(b, a_row, bcs_by_column):
    """``b -= sum_j A_j g_j`` for the Dirichlet data ``g_j`` of column block ``j``."""
    dolfinx.fem.petsc.apply_lifting(b, list(a_row), [list(x) for x in bcs_by_column])


def set_bc(b, bcs):
    dolfinx.fem.petsc.set_bc(b, list(bcs))


def ghost_update_reverse_add(b) -> None:
    """Accumulate ghost contributions of an assembled vector on their owners."""
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)


def assemble_scalar(f, comm) -> float:
    """Global value of a compiled scalar form (sum over ranks)."""
    return comm.allreduce(dolfinx.fem.assemble_scalar(f), op=MPI.SUM)


# -- functions <-> PETSc vectors ---------------------------------------------------------------
def _n_owned(u) -> int:
    V = u.function_space
    return V.dofmap.index_map.size_local * V.dofmap.index_map_bs


def function_to_vec(u, vec) -> None:
    """Copy the owned DOF values of ``u`` into a PETSc vector of the same layout."""
    n = _n_owned(u)
    vec.getArray(readonly=False)[:] = u.x.array[:n]


def vec_to_function(vec, u) -> None:
    """Copy a PETSc vector (owned layout of ``u``) into ``u`` and update its ghosts."""
    n = _n_owned(u)
    u.x.array[:n] = vec.getArray(readonly=True)
    u.x.scatter_forward()


# -- output ----------------------------------------------------------------------------------
def write_xdmf(path: str, mesh, functions, comm) -> None:
    """Write the mesh and first-order (geometry-degree) functions to one XDMF/HDF5 file.

    Both routes support XDMF; higher-degree fields must be interpolated to degree 1 first
    (see :func:`stokes_cell.permeability.write_fields`).
    """
    with dolfinx.io.XDMFFile(comm, path, "w") as xdmf:
        xdmf.write_mesh(mesh)
        for f in functions:
            xdmf.write_function(f, 0.0)
