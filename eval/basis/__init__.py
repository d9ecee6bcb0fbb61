"""A PCA 3DMM shape basis from same-topology meshes (the HIFI3D++ procedure), and its measures.

REALY's HIFI3D++ is PCA over 1,957 retopologized meshes of 20,481 vertices, keeping 526 components
for 99.9 % cumulative explained variance. Here any folder of meshes in one topology (the S_L that
``realy-build wrap`` writes) gives such a basis:

1. every mesh must have the first mesh's vertex count and faces;
2. generalized Procrustes alignment (similarity or rigid; optional): each mesh is aligned to the
   running mean until the mean stops changing, the mean kept in the frame and size of the plain
   average of the inputs;
3. PCA of the stacked coordinates (x, y, z interleaved per vertex, as HIFI3D's ``mu_shape``): the
   eigen-decomposition of the m x m Gram matrix of the centred data (m meshes << 3n coordinates),
   whose eigenvectors give the principal directions; eigenvalues are variances (divided by m - 1),
   descending; each component's largest-magnitude coordinate is positive (a deterministic sign).

A shape of the model is ``mean + sum_i c_i * components[i]`` with orthonormal components, and
``c_i ~ N(0, eigenvalues[i])`` (``std = sqrt(eigenvalues)``).

Fitting (:func:`fit`) projects a mesh of the same topology with Tikhonov regularisation:
``c = argmin |d - B^T c|^2 + reg * sum_i c_i^2 / eigenvalues_i`` for ``d = x - mean``, i.e.
``c_i = (b_i . d) * eigenvalues_i / (eigenvalues_i + reg)``; ``reg = 0`` is the orthogonal
projection.

The standard measures of a 3DMM (Styner et al. 2003, "Evaluation of 3D correspondence methods
for model building"): compactness (cumulative explained variance against components),
generalisation (mean per-vertex distance of held-out meshes to their reconstruction, k-fold or
leave-one-out, against components), specificity (mean per-vertex distance of random model samples
to their nearest training mesh, against components). Distances are mean per-vertex Euclidean
distances in the meshes' units times ``mm_per_unit``.
"""

from .figures import Renderer, plot_measures, plot_variations, variation_camera
from .files import OWNER, load_npz, output_path, save_mat, save_npz, write_all, write_variation_meshes
from .measures import generalisation, measures, specificity
from .model import Basis, Fit, build_basis, fit, generalized_procrustes, pca_from_centred
from .stack import MESH_SUFFIXES, list_meshes, load_stack

__all__ = ["Basis", "Fit", "build_basis", "fit", "generalized_procrustes", "pca_from_centred", "measures",
           "generalisation", "specificity", "load_stack", "list_meshes", "save_npz", "save_mat", "load_npz",
           "write_all", "write_variation_meshes", "plot_variations", "plot_measures", "variation_camera",
           "Renderer", "MESH_SUFFIXES", "OWNER", "output_path"]
