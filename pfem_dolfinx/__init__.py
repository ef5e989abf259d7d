"""pfem-dolfinx: the Particle Finite Element Method (Oñate et al. 2008) on FEniCSx.

The pieces, in the order of one PFEM step:

* :mod:`pfem_dolfinx.particles` -- the particle cloud, the state that lives between steps;
* :mod:`pfem_dolfinx.geometry` -- clouds that fill boxes, polygons and gmsh shapes;
* :mod:`pfem_dolfinx.mesher` -- Delaunay, alpha shape, boundaries, free surface;
* :mod:`pfem_dolfinx.volume` -- volume recovery: the free surface moved back to the volume;
* :mod:`pfem_dolfinx.fem_mesh` -- the dolfinx mesh and the particle<->dof maps;
* :mod:`pfem_dolfinx.fluid` -- the FIC forms and the fractional step (Section 3.4);
* :mod:`pfem_dolfinx.walls` -- wall normals in use: escaped particles, slip walls;
* :mod:`pfem_dolfinx.simulation` -- the time loop, diagnostics, checkpoints;
* :mod:`pfem_dolfinx.cloud_health` -- merging, removal at walls, insertion (end of a step);
* :mod:`pfem_dolfinx.io` -- ParaView files and PNG pictures;
* :mod:`pfem_dolfinx.interrupt` -- Ctrl-C, SIGTERM and SIGUSR1 stop a run at the end of a step;
* :mod:`pfem_dolfinx.compat` -- every dolfinx version difference.
"""

from .particles import Kind, ParticleCloud
from .mesher import AlphaShape, RemeshSettings, alpha_shape, delaunay
from .fem_mesh import FemMesh, create_fem_mesh
from . import geometry, walls

__version__ = "0.1.0"

__all__ = [
    "Kind", "ParticleCloud", "AlphaShape", "RemeshSettings", "alpha_shape", "delaunay",
    "FemMesh", "create_fem_mesh", "geometry", "walls", "__version__",
]
