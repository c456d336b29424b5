"""Stokes problem: per-face boundary conditions and the Taylor–Hood forms.

Strong form, on the cell Omega with viscosity mu (Pa s)::

    -mu Laplace(u) + grad p = f,   div u = 0   in Omega.

Weak form (gradient form of the viscous term; for the axis-aligned faces used here its natural
boundary condition coincides with the symmetric-gradient one, see docs/stokes_cell.md): find
u in V (P2 vectors, or P3), p in Q (P1, or P2) with

    mu (grad u, grad v) - (p, div v) - (q, div u)
        = (f, v) - sum_{pressure faces F} p_F <v . n>_F + sum_{Neumann faces} <g, v>

for all (v, q). The system is symmetric and indefinite (MINRES applies).

Boundary conditions per named face (:class:`FaceBC`):

``no_slip``
    u = 0.
``free_slip`` / ``symmetry``
    u . n = 0 imposed strongly on the normal component (faces are axis-aligned, so this is a
    single velocity component), zero shear as the natural condition. On the plane faces of the
    cells, a symmetry plane and a free-slip wall are the same condition.
``pressure``
    traction -p_F n (natural), zero tangential velocity imposed strongly. With u_t = 0 on the
    face, div u = 0 gives d(u_n)/dn = 0 there, so the normal stress is exactly -p_F.
``dirichlet``
    u = g (a callable ``g(x) -> (3, N)`` array), for manufactured solutions.
``neumann``
    mu grad(u) n - p n = g (a UFL vector), for manufactured solutions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from porenet.errors import InputError
from stokes_cell import _dolfinx as dx
from stokes_cell.geometry import FACE_AXIS, CellMesh

ufl = dx.ufl

BC_KINDS = ("no_slip", "free_slip", "symmetry", "pressure", "dirichlet", "neumann")


@dataclass(frozen=True)
class FaceBC:
    """Boundary condition of one named face. ``value``: pressure in Pa for ``pressure``;
    callable for ``dirichlet``; UFL vector expression for ``neumann``."""

    kind: str
    value: object = 0.0

    def __post_init__(self):
        if self.kind not in BC_KINDS:
            raise InputError(f"boundary kind = {self.kind!r} is out of range: allowed {BC_KINDS}")


def no_slip() -> FaceBC:
    return FaceBC("no_slip")


def free_slip() -> FaceBC:
    return FaceBC("free_slip")


def symmetry() -> FaceBC:
    return FaceBC("symmetry")


def pressure(p: float) -> FaceBC:
    return FaceBC("pressure", float(p))


def channel_bcs(dp: float) -> dict[str, FaceBC]:
    """The paper's cell: no-slip bottom and sphere, free-slip top, symmetric lateral faces,
    pressure dp at the inlet (z = 0) and 0 at the outlet."""
    return {
        "bottom": no_slip(),
        "top": free_slip(),
        "sides": symmetry(),
        "inlet": pressure(dp),
        "outlet": pressure(0.0),
        "sphere": no_slip(),
    }


def array_bcs(dp: float) -> dict[str, FaceBC]:
    """Simple-cubic array: every lateral face a symmetry plane, pressure drop in z."""
    return {
        "bottom": symmetry(),
        "top": symmetry(),
        "sides": symmetry(),
        "inlet": pressure(dp),
        "outlet": pressure(0.0),
        "sphere": no_slip(),
    }


@dataclass
class StokesProblem:
    """Compiled Taylor–Hood block forms and boundary conditions on a :class:`CellMesh`."""

    cm: CellMesh
    V: object
    Q: object
    u: object
    p: object
    a: list  # 2x2 compiled forms (a[1][1] is None)
    L: list  # 2 compiled linear forms
    a_p11: object  # compiled (1/mu) p q dx
    bcs_u: list
    mu: float
    pressure_constants: dict[str, object] = field(default_factory=dict)
    ds: object = None

    @property
    def dofs(self) -> int:
        iv, iq = self.V.dofmap.index_map, self.Q.dofmap.index_map
        return iv.size_global * self.V.dofmap.index_map_bs + iq.size_global

    def set_pressure(self, face: str, value: float) -> None:
        """Change the pressure of a ``pressure`` face (no recompilation)."""
        self.pressure_constants[face].value = dx.ScalarType(value)


def build_problem(
    cm: CellMesh,
    spec: dict[str, FaceBC],
    mu: float,
    degree: int = 2,
    body_force=None,
) -> StokesProblem:
    """Taylor–Hood (P``degree``/P``degree-1``) forms and BCs for the faces named in ``spec``.

    Every face present in the mesh must have a condition; ``mu`` in Pa s.
    """
    mesh = cm.mesh
    missing = [f for f in cm.present if f not in spec]
    if missing:
        raise InputError(f"faces {missing} have no boundary condition: allowed kinds {BC_KINDS}")
    V = dx.vector_space(mesh, degree)
    Q = dx.scalar_space(mesh, degree - 1)
    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    p, q = ufl.TrialFunction(Q), ufl.TestFunction(Q)
    mu_c = dx.constant(mesh, mu)
    ds = ufl.Measure("ds", domain=mesh, subdomain_data=cm.facet_tags)
    n = ufl.FacetNormal(mesh)
    tags = cm.tags

    a00 = mu_c * ufl.inner(ufl.grad(u), ufl.grad(v)) * ufl.dx
    a01 = -ufl.inner(p, ufl.div(v)) * ufl.dx
    a10 = -ufl.inner(ufl.div(u), q) * ufl.dx
    zero_vec = dx.constant(mesh, np.zeros(3))
    f = body_force if body_force is not None else zero_vec
    L0 = ufl.inner(f, v) * ufl.dx
    L1 = ufl.inner(dx.constant(mesh, 0.0), q) * ufl.dx

    fdim = mesh.topology.dim - 1
    bcs = []
    pconst: dict[str, object] = {}
    for face, bc in spec.items():
        if face not in cm.present:
            continue
        facets = cm.facet_tags.find(tags[face])
        kind = bc.kind
        if kind in ("free_slip", "symmetry", "pressure") and face not in FACE_AXIS:
            raise InputError(
                f"boundary kind = {kind!r} on face {face!r} is out of range: allowed only on "
                f"axis-aligned faces {tuple(FACE_AXIS)}"
            )
        if kind == "no_slip":
            dofs = dx.locate_dofs_topological(V, fdim, facets)
            bcs.append(dx.dirichletbc(np.zeros(3, dtype=dx.ScalarType), dofs, V))
        elif kind in ("free_slip", "symmetry"):
            comps = [FACE_AXIS[face]]
            for c in comps:
                Vc = V.sub(c)
                dofs = dx.locate_dofs_topological(Vc, fdim, facets)
                bcs.append(dx.dirichletbc(dx.ScalarType(0.0), dofs, Vc))
        elif kind == "pressure":
            for c in (0, 1, 2):
                if c == FACE_AXIS[face]:
                    continue
                Vc = V.sub(c)
                dofs = dx.locate_dofs_topological(Vc, fdim, facets)
                bcs.append(dx.dirichletbc(dx.ScalarType(0.0), dofs, Vc))
            pc = dx.constant(mesh, float(bc.value))
            pconst[face] = pc
            L0 = L0 - pc * ufl.inner(n, v) * ds(tags[face])
        elif kind == "dirichlet":
            g = dx.dolfinx.fem.Function(V)
            g.interpolate(bc.value)
            dofs = dx.locate_dofs_topological(V, fdim, facets)
            bcs.append(dx.dirichletbc(g, dofs))
        elif kind == "neumann":
            L0 = L0 + ufl.inner(bc.value, v) * ds(tags[face])

    a_p11 = dx.form((1.0 / mu_c) * ufl.inner(p, q) * ufl.dx)
    return StokesProblem(
        cm=cm,
        V=V,
        Q=Q,
        u=dx.dolfinx.fem.Function(V),
        p=dx.dolfinx.fem.Function(Q),
        a=[[dx.form(a00), dx.form(a01)], [dx.form(a10), None]],
        L=[dx.form(L0), dx.form(L1)],
        a_p11=a_p11,
        bcs_u=bcs,
        mu=mu,
        pressure_constants=pconst,
        ds=ds,
    )


def drop_zeros(A):
    """Copy of an assembled AIJ matrix without its stored exact zeros (diagonal kept).

    dolfinx allocates full 3x3 blocks for a blocked vector space, but the gradient form
    mu (grad u, grad v) does not couple velocity components: two thirds of the stored entries
    are exact zeros. Dropping them changes no value of the operator and makes its product and
    the AMG hierarchy about three times cheaper.
    """
    PETSc = dx.PETSc
    indptr, indices, data = A.getValuesCSR()
    r0, r1 = A.getOwnershipRange()
    rows = np.repeat(np.arange(r0, r1, dtype=indices.dtype), np.diff(indptr))
    keep = (data != 0.0) | (indices == rows)
    csum = np.concatenate([[0], np.cumsum(keep, dtype=np.int64)])
    new_ptr = csum[indptr].astype(indptr.dtype)
    B = PETSc.Mat().createAIJ(
        size=A.getSizes(),
        bsize=A.getBlockSize(),
        csr=(new_ptr, indices[keep], data[keep]),
        comm=A.getComm(),
    )
    B.assemble()
    return B


def assemble_operator(pb: StokesProblem):
    """Block operator ``[[A, B^T], [B, 0]]`` as a PETSc MatNest and the block-diagonal
    preconditioner matrix ``[[A, 0], [0, M_p / mu]]`` (sharing the block A)."""
    PETSc = dx.PETSc
    A00_full = dx.assemble_matrix(pb.a[0][0], pb.bcs_u)
    A00 = drop_zeros(A00_full)
    A00_full.destroy()
    A01 = dx.assemble_matrix(pb.a[0][1], pb.bcs_u)
    A10 = dx.assemble_matrix(pb.a[1][0], pb.bcs_u)
    Mp = dx.assemble_matrix(pb.a_p11, [])
    A = PETSc.Mat().createNest([[A00, A01], [A10, None]], comm=pb.cm.mesh.comm)
    P = PETSc.Mat().createNest([[A00, None], [None, Mp]], comm=pb.cm.mesh.comm)
    A.assemble()
    P.assemble()
    return A, P


def assemble_rhs(pb: StokesProblem):
    """Right-hand side as a PETSc VecNest with Dirichlet lifting and values applied."""
    PETSc = dx.PETSc
    b0 = dx.assemble_vector(pb.L[0])
    dx.apply_lifting(b0, pb.a[0], [pb.bcs_u, []])
    dx.ghost_update_reverse_add(b0)
    dx.set_bc(b0, pb.bcs_u)
    b1 = dx.assemble_vector(pb.L[1])
    dx.apply_lifting(b1, [pb.a[1][0]], [pb.bcs_u])
    dx.ghost_update_reverse_add(b1)
    return PETSc.Vec().createNest([b0, b1], comm=pb.cm.mesh.comm)


def translation_near_nullspace(pb: StokesProblem, A00):
    """Near-null space of the velocity block: the three rigid translations.

    With the gradient form the velocity block is three decoupled scalar Laplacians, whose
    near-null space is exactly the constants per component (rotations are not low-energy
    modes of mu (grad u, grad v), unlike for elasticity / the symmetric-gradient form).
    """
    PETSc = dx.PETSc
    vecs = []
    for c in range(3):
        vec = A00.createVecRight()
        arr = vec.getArray(readonly=False)
        arr[:] = 0.0
        arr[c::3] = 1.0
        vec.normalize()
        vecs.append(vec)
    return PETSc.NullSpace().create(vectors=vecs, comm=pb.cm.mesh.comm)


def manufactured_solution(m):
    """A smooth divergence-free velocity and a pressure on the unit cube, written once for
    either ``numpy`` (arrays ``x[0..2]``) or ``ufl`` (``SpatialCoordinate``) as ``m``."""

    def u(x):
        pi = m.pi
        return (
            m.sin(pi * x[1]) * m.cos(pi * x[2]),
            m.sin(pi * x[2]) * m.cos(pi * x[0]),
            m.sin(pi * x[0]) * m.cos(pi * x[1]),
        )

    def p(x):
        return m.cos(2 * m.pi * x[0]) * m.sin(2 * m.pi * x[1]) * x[2]

    return u, p


def manufactured_problem(cm: CellMesh, mu: float = 1.0, degree: int = 2):
    """Stokes problem for :func:`manufactured_solution` on the unit cube: velocity Dirichlet
    data on all faces but the top (y = 1), where the exact traction is imposed (so the
    pressure is unique). Returns ``(problem, u_exact_ufl, p_exact_ufl)``."""
    mesh = cm.mesh
    x = ufl.SpatialCoordinate(mesh)
    ue_f, pe_f = manufactured_solution(ufl)
    ue = ufl.as_vector(ue_f(x))
    pe = pe_f(x)
    f = -mu * ufl.div(ufl.grad(ue)) + ufl.grad(pe)
    n = ufl.FacetNormal(mesh)
    g = mu * ufl.dot(ufl.grad(ue), n) - pe * n
    un_f, _ = manufactured_solution(np)

    def g_np(xx):
        return np.vstack([np.asarray(c, dtype=float) for c in un_f(xx)])

    spec = {face: FaceBC("dirichlet", g_np) for face in ("bottom", "sides", "inlet", "outlet")}
    spec["top"] = FaceBC("neumann", g)
    pb = build_problem(cm, spec, mu, degree=degree, body_force=f)
    return pb, ue, pe


def errors(pb: StokesProblem, ue, pe, qdeg: int = 8) -> dict[str, float]:
    """L2 and H1-seminorm errors of the velocity and the L2 error of the pressure."""
    comm = pb.cm.mesh.comm
    dxq = ufl.dx(metadata={"quadrature_degree": qdeg})
    eu = pb.u - ue
    ep = pb.p - pe

    def norm(expr):
        return float(np.sqrt(dx.assemble_scalar(dx.form(expr * dxq), comm)))

    return {
        "u_L2": norm(ufl.inner(eu, eu)),
        "u_H1": norm(ufl.inner(ufl.grad(eu), ufl.grad(eu))),
        "p_L2": norm(ufl.inner(ep, ep)),
    }
