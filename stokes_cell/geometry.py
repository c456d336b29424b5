"""Geometry and meshing of the channel cell and of the simple-cubic array cell (gmsh OCC).

Channel cell (the paper's throat cell)
    box ``0 <= x <= w``, ``0 <= y <= d``, ``0 <= z <= l_cell`` minus a sphere of diameter
    ``d (1 - eps)`` at its centre; the sphere leaves a gap ``eps d / 2`` to the bottom and top
    planes. Optional symmetry-reduced half ``0 <= x <= w/2`` (the plane ``x = w/2`` through the
    sphere centre is a mirror plane). ``sphere=False`` gives the empty channel (verification).

Simple-cubic array cell
    cube of side ``L`` minus a centred sphere of radius ``a``, solid fraction
    ``c = 4 pi a^3 / (3 L^3)``.

Meshes are built in *scaled* coordinates (lengths in units of ``d`` for the channel cell, of
``L`` for the array cell) so that the OpenCASCADE tolerances (1e-7) are far below the smallest
feature (the gap); the solver converts to SI (see :mod:`stokes_cell.permeability`).

Facet tags (integers in :data:`FACET_TAGS`): ``bottom`` (y = 0), ``top`` (y = top), ``sides``
(x faces, including the mirror plane of the half cell), ``inlet`` (z = 0), ``outlet``
(z = length), ``sphere``. :data:`FACE_AXIS` gives the normal axis of each plane face.

Mesh size: a single refinement parameter ``h`` (relative to ``d``, or to the sphere radius
for the array cell). Every local size is ``h`` times a fixed profile, so meshes built with
``h, h/r, h/r^2`` form a sequence with refinement ratio ``r`` (for Richardson extrapolation).
"""

from __future__ import annotations

import contextlib
import inspect
import math
import signal
import threading
from dataclasses import dataclass, field

from porenet.errors import InputError
from stokes_cell import checks

#: Default relative gap of a single solve: sphere diameter is d (1 - DEFAULT_GAP). The gap
#: study (docs/verification.md §3) shows kappa(eps) is first order in eps, so no single eps is
#: shipped: the sweep extrapolates every point to eps -> 0.
DEFAULT_GAP = 0.02
#: Default refinement parameter (far-field element size in units of d).
DEFAULT_H = 0.18
#: Default refinement parameter of the array cell (sizes in units of the sphere radius a).
DEFAULT_ARRAY_H = 0.3
#: Array cell: sphere-surface element size is ARRAY_SPHERE_SIZE * h * a.
ARRAY_SPHERE_SIZE = 0.5
#: Array cell: element size at the six points where the sphere comes closest to the cell faces
#: (and to its neighbours) is ARRAY_CONTACT_FACTOR * h * delta, delta = L/2 - a the gap to the
#: face (the channel cell's rule: contact size 2 eps h d = 4 h x its gap eps d/2), bounded by
#: the sphere-surface size.
ARRAY_CONTACT_FACTOR = 4.0
#: Array cell: far-field element size is ARRAY_FAR_SIZE * h * L (not tied to a, so that a
#: dilute array does not get a uniformly fine mesh)
ARRAY_FAR_SIZE = 0.6
#: Array cell: element sizes grow away from the sphere and the contact points with slope
#: ARRAY_GROWTH * h (proportional to h: every local size is h times one fixed profile, so the
#: meshes h0, h0/r, ... refine everywhere by r; slope 0.5 at h = 0.2)
ARRAY_GROWTH = 2.5

# Allowed ranges of the user parameters (beyond them the problem is meaningless, the mesh
# degenerates, or floating point overflows; docs/stokes_cell.md "Failure modes").
#: relative contact gap eps (below 0.002 the gap is not resolved by the contact-point size)
GAP_RANGE = (0.002, 0.2)
#: w/d (the curve needs <= 3; wider cells are dilute obstacles)
W_OVER_D_MAX = 50.0
#: l_cell / w
LENGTH_OVER_WIDTH_RANGE = (0.05, 20.0)
#: grain diameter d and array cube side L, m
SIZE_RANGE = (1e-9, 1.0)
#: viscosity, Pa s
MU_RANGE = (1e-6, 1e6)
#: |pressure drop| over the cell, Pa
DP_RANGE = (1e-9, 1e9)
#: array solid fraction: below 1e-6 the sphere is smaller than the CAD tolerance allows to
#: mesh well; above 0.5 the gap to the neighbour (< 1.5 % of a) is not resolved (pi/6 = touch)
SOLID_FRACTION_RANGE = (1e-6, 0.5)
#: refinement parameter h (relative size)
MESH_SIZE_MAX = 2.0

FACET_TAGS: dict[str, int] = {
    "bottom": 1,
    "top": 2,
    "sides": 3,
    "inlet": 4,
    "outlet": 5,
    "sphere": 6,
}
#: Normal axis (0 = x, 1 = y, 2 = z) of each axis-aligned face.
FACE_AXIS: dict[str, int] = {"bottom": 1, "top": 1, "sides": 0, "inlet": 2, "outlet": 2}

# Size profile of the channel cell, in units of h*d: far field 1; sphere surface SPHERE_SIZE;
# at the two contact points CONTACT_SIZE (the gap is resolved by a few elements at the default
# h and eps), growing linearly with distance with slopes SPHERE_GROWTH / CONTACT_GROWTH.
SPHERE_SIZE = 0.4
SPHERE_GROWTH = 0.5
CONTACT_GROWTH = 0.6


def contact_size(gap: float) -> float:
    """Element size at the contact points in units of h*d (scales with the gap height)."""
    return min(SPHERE_SIZE, max(2.0 * gap, 0.02))


@dataclass(frozen=True)
class CellParams:
    """Channel cell. SI units: ``d`` in m, ``mu`` in Pa s, ``dp`` (pressure drop over the
    cell length, inlet minus outlet) in Pa.

    ``w_over_d`` in (1, 50]; ``gap`` = eps in [0.002, 0.2]; ``length_over_width`` =
    l_cell / w in [0.05, 20] (ranges: the ``*_RANGE`` constants of this module);
    ``symmetry`` solves the half cell x in [0, w/2]; ``sphere=False`` is the empty channel.
    """

    w_over_d: float = 1.5
    gap: float = DEFAULT_GAP
    length_over_width: float = 1.0
    d: float = 30e-6
    mu: float = 1e-3
    dp: float = 1.0
    symmetry: bool = False
    sphere: bool = True

    def validate(self) -> CellParams:
        checks.real("w_over_d", self.w_over_d, 1.0, W_OVER_D_MAX, low_open=True)
        checks.real("gap", self.gap, *GAP_RANGE)
        checks.real("length_over_width", self.length_over_width, *LENGTH_OVER_WIDTH_RANGE)
        checks.real("d", self.d, *SIZE_RANGE, unit="m")
        checks.real("mu", self.mu, *MU_RANGE, unit="Pa s")
        checks.nonzero("dp", self.dp, *DP_RANGE, unit="Pa")
        checks.flag("symmetry", self.symmetry)
        checks.flag("sphere", self.sphere)
        return self

    def box_volume(self) -> float:
        """Volume of the computed box in units of d^3 (half of it for the half cell)."""
        w = self.w_over_d
        return (w / 2 if self.symmetry else w) * 1.0 * self.length_over_width * w

    def estimated_dofs(self, mesh: MeshParams) -> float:
        """Rough lower estimate of the DOFs of this cell's mesh (for the memory check)."""
        h = mesh.h if mesh.h is not None else DEFAULT_H
        return checks.estimate_dofs(self.box_volume(), h, mesh.degree)

    @property
    def width(self) -> float:
        """Full cell width w in m."""
        return self.w_over_d * self.d

    @property
    def length(self) -> float:
        """Cell length l_cell in m."""
        return self.length_over_width * self.width


@dataclass(frozen=True)
class ArrayParams:
    """Simple-cubic array cell: solid fraction ``c`` (:data:`SOLID_FRACTION_RANGE`), cube side
    ``L`` (m), viscosity ``mu`` (Pa s), pressure drop ``dp`` over one cell (Pa).

    ``symmetry``: solve one octant ``[0, L/2]^3`` of the cell (the planes x = L/2, y = L/2
    are mirror planes and z = L/2 carries the mean pressure, docs/stokes_cell.md).
    """

    solid_fraction: float = 0.01
    L: float = 1e-4
    mu: float = 1e-3
    dp: float = 1.0
    symmetry: bool = False

    def validate(self) -> ArrayParams:
        checks.real("solid_fraction", self.solid_fraction, *SOLID_FRACTION_RANGE)
        checks.real("L", self.L, *SIZE_RANGE, unit="m")
        checks.real("mu", self.mu, *MU_RANGE, unit="Pa s")
        checks.nonzero("dp", self.dp, *DP_RANGE, unit="Pa")
        checks.flag("symmetry", self.symmetry)
        return self

    @property
    def gap(self) -> float:
        """Gap delta = L/2 - a between the sphere and a cell face (half the gap between
        neighbouring spheres), m."""
        return 0.5 * self.L - self.radius

    def estimated_dofs(self, mesh: MeshParams) -> float:
        """Rough lower estimate of the DOFs of this cell's mesh (for the memory check)."""
        h = mesh.h if mesh.h is not None else DEFAULT_ARRAY_H
        a = self.radius / self.L
        hs = ARRAY_SPHERE_SIZE * h * a
        far = max(hs, ARRAY_FAR_SIZE * h)
        vol = 0.125 if self.symmetry else 1.0
        # far field plus a layer of sphere-surface elements (4 pi a^2 / hs^2 triangles)
        surface = 4.0 * math.pi * a * a * vol / hs**2 * checks.DOFS_PER_SIZE3
        return checks.estimate_dofs(vol, far, mesh.degree) + surface * (mesh.degree / 2.0) ** 3

    @property
    def radius(self) -> float:
        """Sphere radius a = L (3c / (4 pi))^(1/3) in m."""
        return self.L * (3.0 * self.solid_fraction / (4.0 * math.pi)) ** (1.0 / 3.0)


@dataclass(frozen=True)
class MeshParams:
    """Mesh resolution: the single refinement parameter ``h`` (relative size, > 0) and the
    Taylor–Hood velocity degree (2: P2/P1, 3: P3/P2). ``h=None`` picks the default of the
    geometry (:data:`DEFAULT_H` or :data:`DEFAULT_ARRAY_H`)."""

    h: float | None = None
    degree: int = 2

    def validate(self) -> MeshParams:
        if self.h is not None:
            checks.real("mesh_size", self.h, 0.0, MESH_SIZE_MAX, low_open=True)
        checks.integer("degree", self.degree, 2, 3)
        return self


@dataclass
class CellMesh:
    """A distributed mesh with facet tags. Coordinates are scaled by ``scale`` (m)."""

    mesh: object
    facet_tags: object
    scale: float
    width: float  # extent of the computed domain in x, scaled units
    height: float
    length: float
    tags: dict[str, int] = field(default_factory=lambda: dict(FACET_TAGS))
    present: tuple[str, ...] = ()
    h: float = 0.0
    mesh_time: float = 0.0

    @property
    def num_cells(self) -> int:
        tdim = self.mesh.topology.dim
        return self.mesh.topology.index_map(tdim).size_global


def _classify_faces(gmsh, vol_dimtags, ext: tuple[float, float, float]) -> dict[str, list[int]]:
    """Name the boundary surfaces of the volume by their bounding boxes."""
    occ = gmsh.model.occ
    faces: dict[str, list[int]] = {k: [] for k in FACET_TAGS}
    tol = 1e-5
    for _, s in gmsh.model.getBoundary(vol_dimtags, oriented=False, combined=True):
        x0, y0, z0, x1, y1, z1 = occ.getBoundingBox(2, abs(s))
        if y1 - y0 < tol:
            faces["bottom" if abs(y0) < 1e-3 else "top"].append(abs(s))
        elif x1 - x0 < tol:
            faces["sides"].append(abs(s))
        elif z1 - z0 < tol:
            faces["inlet" if abs(z0) < 1e-3 else "outlet"].append(abs(s))
        else:
            faces["sphere"].append(abs(s))
    return faces


def _size_field(gmsh, exprs: list[str]) -> None:
    """Background size = min over MathEval expressions; no other size source."""
    f = gmsh.model.mesh.field
    ids = []
    for e in exprs:
        i = f.add("MathEval")
        f.setString(i, "F", e)
        ids.append(i)
    m = f.add("Min")
    f.setNumbers(m, "FieldsList", ids)
    f.setAsBackgroundMesh(m)
    for opt in (
        "Mesh.MeshSizeExtendFromBoundary",
        "Mesh.MeshSizeFromPoints",
        "Mesh.MeshSizeFromCurvature",
    ):
        gmsh.option.setNumber(opt, 0)


@contextlib.contextmanager
def python_keeps_ctrl_c():
    """gmsh takes Ctrl-C over and does not always give it back: 4.8 (Debian 12) sets SIGINT
    to its default action when imported (``finalize`` puts back the handler of import time,
    and ranks other than 0 never finalize), 4.15 (the wheels) when initialised, without
    putting it back. A Ctrl-C then killed the process at once (in the wheel route, a test's
    own SIGINT killed the test process). The handler from before is restored after meshing,
    on every rank (main thread only; a handler installed by C code cannot be restored)."""
    main = threading.current_thread() is threading.main_thread()
    before = signal.getsignal(signal.SIGINT) if main else None
    try:
        yield
    finally:
        if before is not None:
            signal.signal(signal.SIGINT, before)


def _initialize_gmsh(gmsh) -> None:
    """``gmsh.initialize`` without its own Ctrl-C handling where gmsh has the option (≥ 4.9):
    a Ctrl-C while meshing then raises KeyboardInterrupt when gmsh returns."""
    if "interruptible" in inspect.signature(gmsh.initialize).parameters:
        gmsh.initialize(interruptible=False)
    else:
        gmsh.initialize()


def _build(comm, builder, scale, ext, h) -> CellMesh:
    """Run ``builder`` on rank 0 (it adds the OCC model and the size field), mesh, distribute."""
    with python_keeps_ctrl_c():
        return _build_mesh(comm, builder, scale, ext, h)


def _build_mesh(comm, builder, scale, ext, h) -> CellMesh:
    import time

    import gmsh

    from stokes_cell import _dolfinx as dx

    t0 = time.perf_counter()
    present: list[str] = []
    if comm.rank == 0:
        _initialize_gmsh(gmsh)
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("cell")
        try:
            vol_dimtags = builder(gmsh)
            gmsh.model.occ.synchronize()
            faces = _classify_faces(gmsh, vol_dimtags, ext)
            gmsh.model.addPhysicalGroup(3, [t for _, t in vol_dimtags], 1)
            for name, tags in faces.items():
                if tags:
                    gmsh.model.addPhysicalGroup(2, tags, FACET_TAGS[name])
                    gmsh.model.setPhysicalName(2, FACET_TAGS[name], name)
                    present.append(name)
            gmsh.option.setNumber("Mesh.Algorithm3D", 1)  # Delaunay
            gmsh.model.mesh.generate(3)
            gmsh.model.mesh.optimize("")
        except BaseException:  # Ctrl-C included: gmsh is not left initialised
            gmsh.finalize()
            raise
    present = comm.bcast(present, root=0)
    try:
        mesh, ft = dx.model_to_mesh(gmsh.model if comm.rank == 0 else None, comm, 0, gdim=3)
    finally:
        if comm.rank == 0:
            gmsh.finalize()
    dx.prepare_facets(mesh)
    return CellMesh(
        mesh=mesh,
        facet_tags=ft,
        scale=scale,
        width=ext[0],
        height=ext[1],
        length=ext[2],
        present=tuple(present),
        h=h,
        mesh_time=time.perf_counter() - t0,
    )


def create_cell_mesh(cell: CellParams, mesh: MeshParams | None = None, comm=None) -> CellMesh:
    """Mesh the channel cell (coordinates in units of d). See the module docstring."""
    from stokes_cell._dolfinx import MPI

    cell.validate()
    mesh = (mesh or MeshParams()).validate()
    comm = comm or MPI.COMM_WORLD
    h = mesh.h if mesh.h is not None else DEFAULT_H
    w = cell.w_over_d
    lz = cell.length_over_width * w
    wx = w / 2 if cell.symmetry else w
    xc, yc, zc = w / 2, 0.5, lz / 2
    R = 0.5 * (1.0 - cell.gap)

    def builder(gmsh):
        occ = gmsh.model.occ
        box = occ.addBox(0.0, 0.0, 0.0, wx, 1.0, lz)
        exprs = [f"{h:.12g}"]
        if not cell.sphere:
            occ.synchronize()
            _size_field(gmsh, exprs)
            return [(3, box)]
        sph = occ.addSphere(xc, yc, zc, R)
        out, _ = occ.cut([(3, box)], [(3, sph)])
        occ.synchronize()
        hs, hc = SPHERE_SIZE * h, contact_size(cell.gap) * h
        rs = f"Sqrt((x-{xc:.12g})^2+(y-{yc:.12g})^2+(z-{zc:.12g})^2)"
        exprs.append(f"{hs:.12g}+{SPHERE_GROWTH:.12g}*Fabs({rs}-{R:.12g})")
        for yp in (0.0, 1.0):
            rc = f"Sqrt((x-{xc:.12g})^2+(y-{yp:.12g})^2+(z-{zc:.12g})^2)"
            exprs.append(f"{hc:.12g}+{CONTACT_GROWTH:.12g}*{rc}")
        _size_field(gmsh, exprs)
        return out

    return _build(comm, builder, cell.d, (wx, 1.0, lz), h)


def create_array_mesh(array: ArrayParams, mesh: MeshParams | None = None, comm=None) -> CellMesh:
    """Mesh the simple-cubic array cell (coordinates in units of L).

    Size field (units of L), every term proportional to h: far field
    ``max(hs, ARRAY_FAR_SIZE h)``; on the sphere ``hs = ARRAY_SPHERE_SIZE h a``; at the six
    points where the sphere comes closest to the cell faces
    ``hc = min(hs, ARRAY_CONTACT_FACTOR h delta)`` (delta = 1/2 - a, the gap to the face);
    both grow with the distance with slope ``ARRAY_GROWTH h``. With
    ``array.symmetry`` the octant ``[0, 1/2]^3`` with the sphere centred at its corner
    (1/2, 1/2, 1/2) is meshed.
    """
    from stokes_cell._dolfinx import MPI

    array.validate()
    mesh = (mesh or MeshParams()).validate()
    comm = comm or MPI.COMM_WORLD
    h = mesh.h if mesh.h is not None else DEFAULT_ARRAY_H
    a = array.radius / array.L
    c0 = 0.5
    side = 0.5 if array.symmetry else 1.0
    delta = 0.5 - a

    def builder(gmsh):
        occ = gmsh.model.occ
        box = occ.addBox(0.0, 0.0, 0.0, side, side, side)
        sph = occ.addSphere(c0, c0, c0, a)
        out, _ = occ.cut([(3, box)], [(3, sph)])
        occ.synchronize()
        hs = ARRAY_SPHERE_SIZE * h * a
        hc = min(hs, ARRAY_CONTACT_FACTOR * h * delta)
        far = max(hs, ARRAY_FAR_SIZE * h)
        g = ARRAY_GROWTH * h  # the whole profile scales with h (a true refinement sequence)
        rs = f"Sqrt((x-{c0})^2+(y-{c0})^2+(z-{c0})^2)"
        exprs = [f"{far:.12g}", f"{hs:.12g}+{g:.12g}*Fabs({rs}-{a:.12g})"]
        if hc < hs:  # near contact: refine the gaps to the six neighbours
            for axis in range(3):
                for v in (0.0, 1.0):
                    p = [c0, c0, c0]
                    p[axis] = v
                    rc = f"Sqrt((x-{p[0]})^2+(y-{p[1]})^2+(z-{p[2]})^2)"
                    exprs.append(f"{hc:.12g}+{g:.12g}*{rc}")
        _size_field(gmsh, exprs)
        return out

    return _build(comm, builder, array.L, (side, side, side), h)


def create_box_mesh(n: int, comm=None) -> CellMesh:
    """Unit cube (scaled units = m) with n intervals per edge and the standard face tags
    (verification by manufactured solutions)."""
    import numpy as np

    from stokes_cell import _dolfinx as dx

    comm = comm or dx.MPI.COMM_WORLD
    if n < 1:
        raise InputError(f"n = {n!r} is out of range: allowed [1, inf)")
    m = dx.create_unit_cube(comm, n)
    fdim = m.topology.dim - 1
    idx, val = [], []
    planes = [
        ("bottom", 1, 0.0),
        ("top", 1, 1.0),
        ("sides", 0, 0.0),
        ("sides", 0, 1.0),
        ("inlet", 2, 0.0),
        ("outlet", 2, 1.0),
    ]
    seen: set[int] = set()
    for name, ax, v in planes:
        ents = dx.dolfinx.mesh.locate_entities_boundary(
            m, fdim, lambda x, ax=ax, v=v: np.isclose(x[ax], v)
        )
        for e in ents:
            if int(e) not in seen:
                seen.add(int(e))
                idx.append(int(e))
                val.append(FACET_TAGS[name])
    ft = dx.meshtags(m, fdim, idx, val)
    dx.prepare_facets(m)
    return CellMesh(
        mesh=m,
        facet_tags=ft,
        scale=1.0,
        width=1.0,
        height=1.0,
        length=1.0,
        present=("bottom", "top", "sides", "inlet", "outlet"),
        h=1.0 / n,
    )
